"""Pontryagin boundary-value problem of the open-loop Nash equilibrium.

Car i's Hamiltonian is H_i = λ_iᵀh(x, u) + f_i(x, u; θ) with h = (v1, u1, v2, u2) and
f_i = −u_i² − b·C(x; θ). Its maximiser is u_i* = clip(λ_i[v_i]/2, u_min, u_max), and the
co-state obeys λ̇_i = −∂H_i/∂x = −Aᵀλ_i + b∇C, λ_i(T) = ∇c_i(x(T)).

Only the car's *own* co-state entries (λ_i[d_i], λ_i[v_i]) enter the controls; the cross
entries (λ_i[d_j], λ_i[v_j]) and the values V_i are passive — driven by the solution but not
feeding back. So the BVP solved here has 8 components (rows of ``y``)::

    0:4  x = (d1, v1, d2, v2)        ẋ = h(x, u*),                x(0) = x0
    4:6  p1 = (λ1[d1], λ1[v1])       ṗ1 = (b ∂C/∂d1, −λ1[d1]),    p1(T) = (α, −2(v1(T) − v_ref))
    6:8  p2 = (λ2[d2], λ2[v2])       ṗ2 = (b ∂C/∂d2, −λ2[d2]),    p2(T) = (α, −2(v2(T) − v_ref))

and :func:`passive_parts` recovers the cross co-states and V_i(t) = c_i(x(T)) + ∫_t^T f_i
by accurate quadrature along the converged solution. Solving 8 instead of 14 coupled
components makes each Newton step several times cheaper (the collocation LU dominates).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.integrate import cumulative_simpson

from ..dynamics import D1, D2, V1, V2
from ..params import DEFAULT_PARAMS, GameParams
from ..rewards import collision_gradient, collision_hessian, collision_term, terminal_reward

__all__ = ["N_BVP", "NashBVP", "controls_from_costates", "full_solution"]

N_BVP = 8
"""Number of BVP components: x (4), car 1's own co-states (2), car 2's own co-states (2)."""

P1D, P1V, P2D, P2V = 4, 5, 6, 7
"""Rows of λ1[d1], λ1[v1], λ2[d2], λ2[v2] in the BVP state."""


def controls_from_costates(lam_v: NDArray, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """u_i* = clip(λ_i[v_i]/2, u_min, u_max) (any shape) [m/s²]."""
    return np.clip(0.5 * np.asarray(lam_v, dtype=np.float64), params.u_min, params.u_max)


@dataclass(frozen=True)
class NashBVP:
    """Right-hand side, boundary conditions and their analytic Jacobians for ``solve_bvp``.

    Parameters
    ----------
    x0 : array (4,)
        Initial joint state (d1, v1, d2, v2) [m, m/s].
    theta : (θ1, θ2)
        Aggressiveness of both cars.
    params : GameParams
        Game constants.
    """

    x0: NDArray[np.float64]
    theta: tuple[float, float]
    params: GameParams = DEFAULT_PARAMS

    def controls(self, y: NDArray) -> NDArray[np.float64]:
        """Equilibrium controls of BVP states ``y`` (8, m), shape (m, 2) [m/s²]."""
        return controls_from_costates(np.stack([y[P1V], y[P2V]], axis=-1), self.params)

    def fun(self, t: NDArray, y: NDArray) -> NDArray[np.float64]:
        """dy/dt, shape (8, m)."""
        u = self.controls(y)
        b = self.params.collision_weight
        gc = collision_gradient(y[0:4].T, np.asarray(self.theta, dtype=np.float64), self.params)
        dy = np.empty_like(y)
        dy[D1] = y[V1]
        dy[V1] = u[:, 0]
        dy[D2] = y[V2]
        dy[V2] = u[:, 1]
        dy[P1D] = b * gc[:, D1]
        dy[P1V] = -y[P1D]
        dy[P2D] = b * gc[:, D2]
        dy[P2V] = -y[P2D]
        return dy

    def fun_jac(self, t: NDArray, y: NDArray) -> NDArray[np.float64]:
        """∂(dy/dt)/∂y, shape (8, 8, m); the clip's derivative is 0 outside the bounds."""
        p = self.params
        b = p.collision_weight
        hc = collision_hessian(y[0:4].T, np.asarray(self.theta, dtype=np.float64), p)  # (m, 4, 4)
        jac = np.zeros((N_BVP, N_BVP, y.shape[1]))
        jac[D1, V1] = 1.0
        jac[D2, V2] = 1.0
        for row, lv in ((V1, P1V), (V2, P2V)):
            half = 0.5 * y[lv]
            jac[row, lv] = np.where((half > p.u_min) & (half < p.u_max), 0.5, 0.0)
        jac[P1D, D1] = b * hc[:, D1, D1]
        jac[P1D, D2] = b * hc[:, D1, D2]
        jac[P2D, D1] = b * hc[:, D2, D1]
        jac[P2D, D2] = b * hc[:, D2, D2]
        jac[P1V, P1D] = -1.0
        jac[P2V, P2D] = -1.0
        return jac

    def bc(self, ya: NDArray, yb: NDArray) -> NDArray[np.float64]:
        """Boundary residuals (8,): x(0) − x0 and p_i(T) − (α, −2(v_i(T) − v_ref))."""
        p = self.params
        a, vr = p.progress_weight, p.v_ref
        return np.concatenate(
            [
                ya[0:4] - self.x0,
                [yb[P1D] - a, yb[P1V] + 2.0 * (yb[V1] - vr), yb[P2D] - a, yb[P2V] + 2.0 * (yb[V2] - vr)],
            ]
        )

    def bc_jac(self, ya: NDArray, yb: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(∂bc/∂ya, ∂bc/∂yb), each (8, 8)."""
        dya = np.zeros((N_BVP, N_BVP))
        dya[0:4, 0:4] = np.eye(4)
        dyb = np.zeros((N_BVP, N_BVP))
        dyb[4:8, 4:8] = np.eye(4)
        dyb[P1V, V1] = 2.0
        dyb[P2V, V2] = 2.0
        return dya, dyb


def full_solution(prob: NashBVP, t: NDArray, y: NDArray) -> dict[str, NDArray[np.float64]]:
    """Full co-states and values along a solution sampled densely on ``t`` (n,).

    The cross co-states follow λ̇_i[d_j] = b ∂C/∂d_j, λ̇_i[v_j] = −λ_i[d_j] with zero terminal
    values, and V̇_i = −f_i with V_i(T) = c_i(x(T)); both are integrated backwards from T by
    cumulative Simpson on ``t`` (use a grid that resolves the 1/(γv) ≈ 5 ms zone crossings).

    Returns
    -------
    dict with "x" (n, 4), "costate" (n, 2, 4) (row i = λ_i), "value" (n, 2), "control" (n, 2).
    """
    p = prob.params
    th = np.asarray(prob.theta, dtype=np.float64)
    x = y[0:4].T
    u = prob.controls(y)
    b = p.collision_weight

    def from_end(f: NDArray) -> NDArray:
        """∫_t^T f ds for every grid time."""
        integral = cumulative_simpson(f, x=t, initial=0.0)
        return integral[-1] - integral

    gc = collision_gradient(x, th, p)
    costate = np.zeros((t.shape[0], 2, 4))
    costate[:, 0, D1] = y[P1D]
    costate[:, 0, V1] = y[P1V]
    costate[:, 1, D2] = y[P2D]
    costate[:, 1, V2] = y[P2V]
    for i, j_d, j_v in ((0, D2, V2), (1, D1, V1)):
        lam_d = -from_end(b * gc[:, j_d])  # λ(T) = 0, λ̇ = b ∂C/∂d_j
        costate[:, i, j_d] = lam_d
        costate[:, i, j_v] = from_end(lam_d)  # λ̇ = −λ_d
    c = terminal_reward(x[-1], p)
    running = u * u + b * collision_term(x, th, p)[:, None]  # −f_i
    value = c[None, :] - np.stack([from_end(running[:, 0]), from_end(running[:, 1])], axis=-1)
    return {"x": x.copy(), "costate": costate, "value": value, "control": u}
