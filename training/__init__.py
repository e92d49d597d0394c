"""Offline pipelines: Nash data generation, value-network training, evaluation, plots and the CLI."""
