"""The interface between value approximators and the agents that use them.

Anything that evaluates equilibrium values for the θ pairs can drive the agents:
the shipped value networks (:mod:`agents.value_net`), or a test double with a
closed form. The agents only ever call :meth:`ValueSet.values`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from intersection_env.params import GameParams

__all__ = ["ValueSet"]


@runtime_checkable
class ValueSet(Protocol):
    """Values V̂(x, t; θ) of both cars for several θ pairs, evaluated in one call.

    Attributes
    ----------
    theta_pairs : tuple of str
        Names of the θ pairs (from ``THETA_PAIRS``), in the order of axis 0 of :meth:`values`.
    params : GameParams
        The game constants the values were computed under.
    """

    theta_pairs: tuple[str, ...]
    params: GameParams

    def values(self, x: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
        """Equilibrium values of both cars.

        Parameters
        ----------
        x : array (P, N, 4)
            Joint states (d1, v1, d2, v2) [m, m/s]; axis 0 follows ``theta_pairs``.
        t : array (P, N)
            Times in [0, T) [s].

        Returns
        -------
        array (P, N, 2)
            (V̂1, V̂2) under θ pair p at (x[p, n], t[p, n]).
        """
        ...
