"""Agents: value networks, action values, beliefs and empathetic / non-empathetic policies."""
