"""Seeded random networks and states for the tests of the θ-conditioned networks."""

import numpy as np
import torch


def random_biases(net, seed: int):
    """``net`` (any network with ``biases``) with biases uniform in [−0.5, 0.5] from ``seed``, in float64."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for b in net.biases:
            b.uniform_(-0.5, 0.5, generator=g)
    return net.double()


def random_states(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n states (n, 4) [m, m/s] over the region the cars drive and times (n,) [s] in [0, 3), from ``seed``."""
    rng = np.random.default_rng(seed)
    x = np.c_[rng.uniform(5, 45, n), rng.uniform(5, 30, n), rng.uniform(5, 45, n), rng.uniform(5, 30, n)]
    return x, rng.uniform(0, 3, n)
