"""Best-response certificate of a candidate open-loop Nash equilibrium.

A candidate (u1(t), u2(t)) is an open-loop Nash equilibrium when neither car can raise
its own reward by changing its own control trajectory while the other keeps its own.
Car i's best response is a single-agent optimal-control problem: the other car's
trajectory is fixed (the dynamics are decoupled), only the shared collision term couples.

Discretisation (direct transcription, the same for candidate and best response):

- N steps of length δ = T/N (default N = 1200, δ = 2.5 ms); control u_k held over step k
  (exact zero-order hold, so the effort integral is exactly δ·Σu_k² and the positions are
  exact for the piecewise-constant control);
- the candidate's control is sampled at the step midpoints;
- the collision integral ∫C dt by the trapezoid rule on the N + 1 grid states.

Car i's objective J_i(u) = −δ·Σ_k u_k² − b·Σ_k w_k C(x_k) + c_i(x_N) is maximised over
u ∈ [u_min, u_max]^N by L-BFGS-B with its exact gradient: d_k depends linearly on u_j
(∂d_k/∂u_j = δ²(k − j − ½) for k > j), so the reverse pass is two reverse cumulative sums.
The best response is searched from several starts (the candidate's own control, full brake,
full throttle, constant speed), because a better response may lie in another basin — e.g.
against a "both go" candidate, yielding is better and is only found from a braking start.

The gain of car i is max_u J_i − J_i(candidate), both on this grid. Tolerance (why this
number): for a true equilibrium the candidate is optimal for the continuous problem, and the
grid problem differs from it only by the quadrature/ZOH error of J, so the gain is bounded by
that error (in practice it is far smaller: its gradient is what matters). We measure the
error of the candidate's own objective as e_i = |J_i^N − J_i^{2N}| (the same control on a
grid twice as fine; independent of the values the BVP claims) and accept gains up to
``tol_i = rel_factor·e_i + abs_slack``. ``abs_slack`` = 0.05 covers the optimiser's stopping
error; a wrong basin (e.g. "both go" against yielding) gains 10²–10³. The BVP's V_i(0) is
compared with J_i^N as a consistency diagnostic (``value_mismatch``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from ..dynamics import D1, D2, V1, V2, car_trajectory
from ..params import DEFAULT_PARAMS, GameParams
from ..rewards import car_terminal_reward, zone_factor

__all__ = ["CertificateResult", "CertificateSettings", "best_response", "certify", "grid_objective"]


@dataclass(frozen=True)
class CertificateSettings:
    """Settings of the best-response certificate."""

    n_steps: int = 1200
    """Fine-grid steps N over the horizon (δ = T/N)."""
    starts: tuple[str, ...] = ("candidate", "brake", "throttle", "coast")
    """Starts of the best-response search: the candidate's control, u_min, u_max, 0."""
    maxiter: int = 3000
    """L-BFGS-B iteration limit per start."""
    rel_factor: float = 2.0
    """Tolerance multiple of the measured discretisation error e_i."""
    abs_slack: float = 0.05
    """Absolute part of the tolerance [reward]; far below the smallest wrong-basin gain (≥ 10)."""
    error_estimate: str = "grid_refinement"
    """How e_i is measured: |J_i^N − J_i^{2N}| of the candidate's control (the only rule)."""

    def to_dict(self) -> dict:
        """Plain dict (for manifests)."""
        d = asdict(self)
        d["starts"] = list(self.starts)
        return d


@dataclass
class CertificateResult:
    """Outcome of :func:`certify`.

    Attributes
    ----------
    certified : bool
        Both gains ≤ their tolerances.
    gains : array (2,)
        Best-response objective minus candidate objective of each car, on the fine grid.
    tolerance : array (2,)
        Accepted gain of each car.
    candidate_objective, best_objective : array (2,)
        J_i of the candidate and of the best response found.
    discretisation_error : array (2,)
        |J_i^N − J_i^{2N}| of the candidate's control.
    value_mismatch : array (2,)
        |J_i^N(candidate) − V_i(0)|: the grid objective against the claimed values.
    best_start : list of str
        Which start gave each car's best response.
    """

    certified: bool
    gains: NDArray[np.float64]
    tolerance: NDArray[np.float64]
    candidate_objective: NDArray[np.float64]
    best_objective: NDArray[np.float64]
    discretisation_error: NDArray[np.float64]
    value_mismatch: NDArray[np.float64]
    best_start: list[str] = field(default_factory=list)


class _OwnControlProblem:
    """Car ``car``'s fine-grid objective with the other car's trajectory fixed.

    C(x; θ) = g(d1; θ1)·g(d2; θ2) (``rewards.zone_factor``, the factorisation that defines
    ``rewards.collision_term``), so the other car's factor is computed once and every
    evaluation costs one zone factor of the car's own positions.
    """

    def __init__(self, car: int, x0: NDArray, other_d: NDArray, theta: tuple[float, float], params: GameParams):
        if car not in (0, 1):
            raise ValueError(f"car must be 0 (car 1) or 1 (car 2); got {car!r}")
        self.car = car
        self.params = params
        self.n = other_d.shape[0] - 1
        self.dt = params.horizon / self.n
        di, vi = (D1, V1) if car == 0 else (D2, V2)
        self.d0, self.v0 = float(x0[di]), float(x0[vi])
        self.theta_own = float(theta[car])
        w = np.full(self.n + 1, self.dt)
        w[0] = w[-1] = 0.5 * self.dt  # trapezoid weights of ∫C dt
        g_other = zone_factor(other_d, float(theta[1 - car]), params)[0]
        self.weight = params.collision_weight * w * g_other  # b·w_k·g_j(d_j,k)
        self.k = np.arange(self.n + 1, dtype=np.float64)
        self.j_half = np.arange(self.n) + 0.5

    def __call__(self, u: NDArray, with_grad: bool = True) -> tuple[float, NDArray | None]:
        p, dt = self.params, self.dt
        d, v = car_trajectory(self.d0, self.v0, u, dt)
        g, dg, _ = zone_factor(d, self.theta_own, p)
        obj = -dt * float(u @ u) - float(self.weight @ g) + float(car_terminal_reward(d[-1], v[-1], p))
        if not with_grad:
            return obj, None
        e_v = v[-1] - p.v_ref  # ∂c/∂d = α, ∂c/∂v = −2(v − v_ref) (rewards.terminal_reward_gradient)
        gd = -self.weight * dg
        gd[-1] += p.progress_weight
        # reverse pass: ∂d_k/∂u_j = δ²(k − j − ½) for k > j, ∂v_N/∂u_j = δ
        s0 = np.cumsum(gd[::-1])[::-1]
        s1 = np.cumsum((self.k * gd)[::-1])[::-1]
        grad = dt * dt * (s1[1:] - self.j_half * s0[1:]) - 2.0 * dt * u - 2.0 * e_v * dt
        return obj, grad


def grid_objective(
    car: int,
    u: NDArray,
    x0: NDArray,
    other_d: NDArray,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    with_grad: bool = True,
) -> tuple[float, NDArray | None]:
    """Car ``car``'s fine-grid objective J and its gradient in its own control.

    Parameters
    ----------
    car : 0 or 1
        Which car (0 = car 1).
    u : array (N,)
        The car's piecewise-constant accelerations [m/s²].
    x0 : array (4,)
        Initial joint state.
    other_d : array (N + 1,)
        The other car's positions on the grid [m] (held fixed).
    theta : (θ1, θ2)
    params : GameParams

    Returns
    -------
    J : float
        −δΣu² − b·trapz(C) + c_i(x_N).
    grad : array (N,) or None
        ∂J/∂u.
    """
    return _OwnControlProblem(car, np.asarray(x0, dtype=np.float64), other_d, theta, params)(
        np.asarray(u, dtype=np.float64), with_grad
    )


def best_response(
    car: int,
    starts: dict[str, NDArray],
    x0: NDArray,
    other_d: NDArray,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    maxiter: int = 3000,
) -> tuple[float, NDArray, str]:
    """Car ``car``'s best response to a fixed other-car position trajectory (L-BFGS-B, several starts).

    Parameters
    ----------
    car : 0 or 1
    starts : dict name -> array (N,)
        Starting controls [m/s²] (clipped to the bounds).
    x0 : array (4,); other_d : array (N + 1,); theta : (θ1, θ2)

    Returns
    -------
    best objective, its control (N,), the name of the start it came from.
    """
    problem = _OwnControlProblem(car, np.asarray(x0, dtype=np.float64), other_d, theta, params)
    bounds = [(params.u_min, params.u_max)] * problem.n

    def neg(uu: NDArray) -> tuple[float, NDArray]:
        f, g = problem(uu)
        return -f, -g

    best: tuple[float, NDArray, str] = (-np.inf, np.zeros(problem.n), "")
    for name, u_start in starts.items():
        res = minimize(
            neg,
            np.clip(u_start, params.u_min, params.u_max),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": maxiter, "ftol": 1e-13, "gtol": 1e-7, "maxcor": 20},
        )
        if -res.fun > best[0]:
            best = (-float(res.fun), res.x, name)
    return best


def certify(
    control: Callable[[NDArray], NDArray],
    x0: NDArray,
    theta: tuple[float, float],
    values: NDArray,
    params: GameParams = DEFAULT_PARAMS,
    settings: CertificateSettings = CertificateSettings(),
) -> CertificateResult:
    """Check a candidate equilibrium by both cars' best responses.

    Parameters
    ----------
    control : callable t (n,) -> u (n, 2)
        The candidate's control trajectories [m/s²].
    x0 : array (4,)
        Initial joint state.
    theta : (θ1, θ2)
    values : array (2,)
        The candidate's values V_i(0) (from the BVP); only compared (``value_mismatch``).
    params, settings

    Returns
    -------
    CertificateResult
    """
    x0 = np.asarray(x0, dtype=np.float64)
    n = settings.n_steps

    def sample(m: int) -> tuple[NDArray, list[NDArray]]:
        dt = params.horizon / m
        u = np.clip(np.asarray(control((np.arange(m) + 0.5) * dt)), params.u_min, params.u_max)  # (m, 2)
        pos = [car_trajectory(x0[D1], x0[V1], u[:, 0], dt)[0], car_trajectory(x0[D2], x0[V2], u[:, 1], dt)[0]]
        return u, pos

    u_cand, pos = sample(n)
    u_fine, pos_fine = sample(2 * n)
    cand_obj = np.zeros(2)
    fine_obj = np.zeros(2)
    best_obj = np.zeros(2)
    best_start = []
    fixed = {"brake": params.u_min, "throttle": params.u_max, "coast": 0.0}
    for car in range(2):
        other = pos[1 - car]
        cand_obj[car] = grid_objective(car, u_cand[:, car], x0, other, theta, params, with_grad=False)[0]
        fine_obj[car] = grid_objective(car, u_fine[:, car], x0, pos_fine[1 - car], theta, params, with_grad=False)[0]
        starts = {s: (u_cand[:, car].copy() if s == "candidate" else np.full(n, fixed[s])) for s in settings.starts}
        best_obj[car], _, name = best_response(car, starts, x0, other, theta, params, settings.maxiter)
        best_start.append(name)
    gains = best_obj - cand_obj
    err = np.abs(cand_obj - fine_obj)
    tol = settings.rel_factor * err + settings.abs_slack
    return CertificateResult(
        certified=bool(np.all(gains <= tol)),
        gains=gains,
        tolerance=tol,
        candidate_objective=cand_obj,
        best_objective=best_obj,
        discretisation_error=err,
        value_mismatch=np.abs(cand_obj - np.asarray(values, dtype=np.float64)),
        best_start=best_start,
    )
