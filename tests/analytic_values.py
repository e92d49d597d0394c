"""A closed-form, θ-dependent test double of :class:`agents.protocols.ValueSet`.

V̂_i(x, t; θ) = c_i(x̄(T)) − b·∫_t^T C(x̄(s); θ) ds, with x̄ the coasting prediction
(constant speeds from (x, t)) and the integral taken by the midpoint rule on
``n_nodes`` nodes. It equals c_i exactly at t = T, depends on both θ through the shared
collision term, and is elementwise in the batch (the result for a state never depends on
what else is in the batch), so batched and one-at-a-time evaluation agree bit for bit.
"""

from __future__ import annotations

import numpy as np

from intersection_env.dynamics import make_state, state_view
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from intersection_env.rewards import collision_term, terminal_reward


class AnalyticValueSet:
    """Coasting-prediction values for the θ pairs ``theta_pairs`` (default all four)."""

    def __init__(
        self,
        theta_pairs: tuple[str, ...] = THETA_PAIRS,
        params: GameParams = DEFAULT_PARAMS,
        n_nodes: int = 12,
    ) -> None:
        self.theta_pairs = tuple(theta_pairs)
        self.params = params
        self.n_nodes = n_nodes
        self.calls = 0
        self._theta = np.array([theta_pair(p) for p in self.theta_pairs])

    def value(self, x: np.ndarray, t: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """V̂ for one θ (2,) at states x (..., 4) and times t (...); shape (..., 2)."""
        p = self.params
        d1, v1, d2, v2 = state_view(x)
        remaining = p.horizon - t
        coast_T = make_state(d1 + v1 * remaining, v1, d2 + v2 * remaining, v2)
        frac = (np.arange(self.n_nodes) + 0.5) / self.n_nodes
        s = remaining[..., None] * frac  # (..., n_nodes) time ahead of t
        xs = make_state(
            d1[..., None] + v1[..., None] * s, v1[..., None], d2[..., None] + v2[..., None] * s, v2[..., None]
        )
        c = collision_term(xs, theta, p)  # (..., n_nodes)
        total = c[..., 0].copy()
        for k in range(1, self.n_nodes):  # fixed summation order: no dependence on the batch layout
            total += c[..., k]
        penalty = p.collision_weight * remaining * total / self.n_nodes
        return terminal_reward(coast_T, p) - penalty[..., None]

    def values(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        assert x.ndim == 3 and x.shape[0] == len(self.theta_pairs) and x.shape[-1] == 4, x.shape
        assert t.shape == x.shape[:2], (t.shape, x.shape)
        self.calls += 1
        return np.stack([self.value(x[k], t[k], self._theta[k]) for k in range(len(self.theta_pairs))])


class AnalyticCostateSet:
    """Own-speed co-states of :class:`AnalyticValueSet`: ∂V̂ᵢ/∂vᵢ by a central difference (step ``h`` m/s).

    θ-dependent through the collision term and elementwise in the batch, like the values it differentiates.
    """

    def __init__(self, theta_pairs: tuple[str, ...] = THETA_PAIRS, params: GameParams = DEFAULT_PARAMS, h=1e-4):
        self.values_of = AnalyticValueSet(theta_pairs, params)
        self.theta_pairs = self.values_of.theta_pairs
        self.params = params
        self.h = h
        self.calls = 0

    def costates(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        assert x.ndim == 3 and x.shape[0] == len(self.theta_pairs) and x.shape[-1] == 4, x.shape
        self.calls += 1
        out = np.empty((*x.shape[:2], 2))
        for k, theta in enumerate(self.values_of._theta):
            for i, col in ((0, 1), (1, 3)):
                up, down = x[k].copy(), x[k].copy()
                up[..., col] += self.h
                down[..., col] -= self.h
                vu = self.values_of.value(up, t[k], theta)[..., i]
                vd = self.values_of.value(down, t[k], theta)[..., i]
                out[k, :, i] = (vu - vd) / (2 * self.h)
        return out
