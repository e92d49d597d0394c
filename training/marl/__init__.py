"""Multi-agent PPO on the vector env and the yardstick that scores learned policies against the equilibria."""
