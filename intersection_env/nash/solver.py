"""Certified open-loop Nash equilibria of the intersection game.

:func:`solve_nash` runs the Pontryagin BVP (:mod:`.bvp`) with ``scipy.integrate.solve_bvp``
from several initial guesses, certifies the converged candidates by best responses
(:mod:`.certificate`) and returns a :class:`NashResult`.

Choices (and why):

- **Guesses.** The paper's: the leader keeps its initial speed, the trailer brakes at u_min
  until t1 (its front reaches its own danger zone) and then restores v_ref by T, with mesh
  nodes packed around t1 and t2 (the leader leaves the zone); made once with car 1 and once
  with car 2 leading, because at equal distances either may go first. Plus the constant-action
  guesses (10, −5), (−5, 10), (−5, −5), (10, 10). Costate guesses are λ_i[v_i] = 2u_i,
  λ_i[d_i] = α; value guesses integrate the rewards of the guessed trajectory.
- **Staged mesh.** ``solve_bvp`` only ever adds nodes; from a rough guess its first Newton
  iterations refine everywhere and the mesh explodes (10⁴ nodes, seconds per solve). So each
  stage is capped (``stage_nodes``); when a stage hits the cap, its solution is resampled on a
  fresh mesh — uniform plus dense nodes around the times where a car crosses a boundary of its
  danger zone (where ∂C/∂d is nearly a delta function) — and solved again. The converged stage
  meets ``tol`` (relative collocation residual, ≤ 5e-3) on its own mesh.
- **Selection.** Equilibria are not unique (who goes first). Candidates are certified in
  descending V1 + V2 and the first certified one is returned: the same answer as certifying
  all and keeping the largest V1 + V2 among the certified, with fewer certificates.
- **Symmetric ties.** With θ1 = θ2 and x0 symmetric (d1 = d2, v1 = v2) the game is
  symmetric under swapping the cars, so the two mirror-image equilibria (car 1 first, car 2
  first) have exactly the same V1 + V2 and "largest V1 + V2" does not decide: which one wins
  would be floating-point noise. By default (``symmetric_tie="car_1_first"``) such a solution
  is returned with car 1 first: a car-2-first result is replaced by its exact mirror image
  (cars swapped; an equilibrium of the same game with the same values, swapped, and the same
  certificate gains, swapped), so the data set and the value networks follow one convention.
- **No false claims.** If no candidate certifies, the result says so (``certified=False``,
  ``status=1``) and carries the best-sum candidate only for inspection.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_bvp

from ..dynamics import D1, D2, V1, V2, car_trajectory
from ..game import first_to_zone, swap_state, symmetric_tie
from ..params import DEFAULT_PARAMS, GameParams
from .bvp import N_BVP, P1D, P1V, P2D, P2V, NashBVP, full_solution
from .certificate import CertificateResult, CertificateSettings, certify

__all__ = [
    "GUESSES",
    "SYMMETRIC_TIES",
    "NashResult",
    "SolverSettings",
    "initial_guess",
    "solve_nash",
    "swap_cars",
]

SYMMETRIC_TIES = ("car_1_first", "as_solved")
"""Accepted values of ``SolverSettings.symmetric_tie``."""
_PER_CAR_CERT_FIELDS = (
    "gains",
    "tolerance",
    "candidate_objective",
    "best_objective",
    "discretisation_error",
    "value_mismatch",
)

GUESSES: tuple[str, ...] = ("paper_1", "paper_2", "const_10_-5", "const_-5_10", "const_-5_-5", "const_10_10")
"""Names of the initial guesses: paper_<leader> and const_<u1>_<u2>."""


@dataclass(frozen=True)
class SolverSettings:
    """Settings of :func:`solve_nash` (recorded in data-set manifests)."""

    tol: float = 1e-3
    """``solve_bvp`` tolerance on the relative collocation residual (≤ 5e-3)."""
    bc_tol: float = 1e-6
    """``solve_bvp`` tolerance on the boundary residuals."""
    stage_nodes: int = 800
    """Node cap of one ``solve_bvp`` stage; a capped stage is re-meshed and restarted."""
    max_stages: int = 10
    """Stages per guess before giving up on it."""
    base_nodes: int = 151
    """Uniform nodes of a fresh mesh (plus the dense nodes around zone crossings)."""
    dense_halfwidth: float = 0.03
    """Half-width of the dense windows around zone crossings [s]."""
    dense_spacing: float = 1e-3
    """Node spacing in the dense windows [s] (a car at 18 m/s crosses a sigmoid of width 1/γ in 5.6 ms)."""
    n_fine: int = 12001
    """Uniform grid on which cross co-states and values are integrated (0.25 ms steps)."""
    guesses: tuple[str, ...] = GUESSES
    """Initial guesses to try (see :data:`GUESSES`)."""
    certificate: CertificateSettings = field(default_factory=CertificateSettings)
    """Best-response certificate settings."""
    symmetric_tie: str = "car_1_first"
    """Which mirror equilibrium a symmetric instance (θ1 = θ2, d1 = d2, v1 = v2) returns: ``car_1_first``
    (the mirror image of a car-2-first solution) or ``as_solved`` (whichever round-off ranked first)."""

    def __post_init__(self) -> None:
        if not 0 < self.tol <= 5e-3:
            raise ValueError(f"SolverSettings.tol must be in (0, 5e-3] (got {self.tol})")
        unknown = [g for g in self.guesses if not _parse_guess(g)]
        if unknown or not self.guesses:
            raise ValueError(f"unknown guess name(s) {unknown}; accepted: paper_1, paper_2, const_<u1>_<u2>")
        if self.symmetric_tie not in SYMMETRIC_TIES:
            raise ValueError(
                f"SolverSettings.symmetric_tie must be one of {SYMMETRIC_TIES} (got {self.symmetric_tie!r})"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict."""
        d = asdict(self)
        d["guesses"] = list(self.guesses)
        d["certificate"] = self.certificate.to_dict()
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SolverSettings:
        """Inverse of :meth:`to_dict`."""
        d = dict(data)
        cert = dict(d.pop("certificate", {}))
        if "starts" in cert:
            cert["starts"] = tuple(cert["starts"])
        if "guesses" in d:
            d["guesses"] = tuple(d["guesses"])
        return cls(**d, certificate=CertificateSettings(**cert))


@dataclass
class NashResult:
    """Result of :func:`solve_nash` (in the spirit of scipy's ``OptimizeResult``).

    Attributes
    ----------
    status : int
        0: certified equilibrium; 1: BVP candidates converged but none certified;
        2: no guess converged.
    message : str
    success, certified : bool
        True only for a certified equilibrium (status 0).
    gains, tolerance : array (2,)
        Best-response gains of the returned candidate and the accepted gains (NaN if none).
    guess : str
        The initial guess whose solution is returned ("" if none).
    method : str
        "bvp".
    seconds : float
        Wall time of the whole solve [s].
    t : array (m,)
        The solver's mesh [s].
    x : array (m, 4); costate : array (m, 2, 4); value : array (m, 2); control : array (m, 2)
        State, co-states (row i = λ_i), reward-to-go V_i(t) and controls on the mesh.
    values : array (2,)
        V_i(0).
    first : int
        1 or 2: whose front reaches the physical zone start R/2 − W/2 first (0 if no solution).
    sol : callable
        ``sol(t)`` for any t (array (n,)) → dict with "x" (n, 4), "costate" (n, 2, 4),
        "value" (n, 2), "control" (n, 2) (C¹ cubic interpolant of ``solve_bvp``).
    candidates : list of dict
        Every converged candidate: guess, values, certified (None = not checked), gains.
    certificate : CertificateResult or None
    x0, theta
    """

    status: int
    message: str
    certified: bool
    gains: NDArray[np.float64]
    tolerance: NDArray[np.float64]
    guess: str
    seconds: float
    t: NDArray[np.float64]
    x: NDArray[np.float64]
    costate: NDArray[np.float64]
    value: NDArray[np.float64]
    control: NDArray[np.float64]
    first: int
    sol: Callable[[ArrayLike], dict[str, NDArray[np.float64]]] | None
    candidates: list[dict[str, Any]]
    certificate: CertificateResult | None
    x0: NDArray[np.float64]
    theta: tuple[float, float]
    method: str = "bvp"

    @property
    def success(self) -> bool:
        """True for a certified equilibrium."""
        return self.certified

    @property
    def values(self) -> NDArray[np.float64]:
        """V_i(0), shape (2,) (NaN if no solution)."""
        return self.value[0] if self.value.shape[0] else np.full(2, np.nan)

    def summary(self) -> dict[str, Any]:
        """JSON-serialisable summary (no trajectories)."""
        return {
            "values": [float(v) for v in self.values],
            "certified": bool(self.certified),
            "gains": [float(g) for g in self.gains],
            "tolerance": [float(g) for g in self.tolerance],
            "first": int(self.first),
            "status": int(self.status),
            "message": self.message,
            "guess": self.guess,
            "method": self.method,
            "seconds": float(self.seconds),
            "x0": [float(v) for v in self.x0],
            "theta": [float(v) for v in self.theta],
            "mesh_nodes": int(self.t.shape[0]),
            "candidates": self.candidates,
        }


# --------------------------------------------------------------------------- guesses
def _parse_guess(name: str) -> tuple[str, Any] | None:
    if name in ("paper_1", "paper_2"):
        return ("paper", int(name[-1]))
    if name.startswith("const_"):
        parts = name[len("const_") :].split("_")
        try:
            if len(parts) == 2:
                return ("const", (float(parts[0]), float(parts[1])))
        except ValueError:
            return None
    return None


def _crossing_time(d0: float, v0: float, u: float, target: float) -> float:
    """First t ≥ 0 with d0 + v0 t + u t²/2 = target (inf if never)."""
    gap = target - d0
    if gap <= 0:
        return 0.0
    if abs(u) < 1e-12:
        return gap / v0 if v0 > 0 else np.inf
    disc = v0 * v0 + 2.0 * u * gap
    if disc < 0:
        return np.inf
    return (-v0 + np.sqrt(disc)) / u


def _paper_plan(x0: NDArray, theta: tuple[float, float], leader: int, params: GameParams):
    """Controls u(t) (callable) and the predicted t1, t2 of the paper's guess."""
    lead, trail = leader - 1, 2 - leader
    dl, vl = x0[2 * lead], x0[2 * lead + 1]
    dtr, vtr = x0[2 * trail], x0[2 * trail + 1]
    t2 = _crossing_time(dl, vl, 0.0, params.zone_exit)
    t1 = _crossing_time(dtr, vtr, params.u_min, params.zone_entry(theta[trail]))
    T = params.horizon
    t_brake = min(t1, 0.95 * T) if np.isfinite(t1) else 0.5 * T
    v_low = vtr + params.u_min * t_brake
    u_back = np.clip((params.v_ref - v_low) / (T - t_brake), params.u_min, params.u_max)

    def control(t: NDArray) -> NDArray:
        u = np.zeros((t.shape[0], 2))
        u[:, trail] = np.where(t < t_brake, params.u_min, u_back)
        return u

    return control, t1, t2


def _rollout(x0: NDArray, control: Callable[[NDArray], NDArray], t: NDArray) -> tuple[NDArray, NDArray]:
    """States (m, 4) under u(t) integrated exactly on the (fine) grid t, and the controls (m, 2)."""
    u = control(t)
    x = np.empty((t.shape[0], 4))
    x[0] = x0
    h = np.diff(t)
    for i, (d, v) in enumerate(((D1, V1), (D2, V2))):
        x[:, d], x[:, v] = car_trajectory(x0[d], x0[v], u[:-1, i], h)
    return x, u


def _bvp_state(x: NDArray, u: NDArray, params: GameParams) -> NDArray:
    """BVP state (8, m) from a state/control trajectory: λ_i[v_i] = 2u_i (so u* = u), λ_i[d_i] = α."""
    y = np.zeros((N_BVP, x.shape[0]))
    y[0:4] = x.T
    y[P1D] = params.progress_weight
    y[P1V] = 2.0 * u[:, 0]
    y[P2D] = params.progress_weight
    y[P2V] = 2.0 * u[:, 1]
    return y


def dense_mesh(events: Sequence[float], settings: SolverSettings, params: GameParams) -> NDArray:
    """The initial mesh on [0, T]: the settings' base nodes, refined around the zone-crossing ``events`` [s]."""
    T = params.horizon
    parts = [np.linspace(0.0, T, settings.base_nodes)]
    k = round(settings.dense_halfwidth / settings.dense_spacing)
    for te in events:
        if np.isfinite(te) and 0.0 < te < T:
            parts.append(te + settings.dense_spacing * np.arange(-k, k + 1))
    mesh = np.unique(np.clip(np.concatenate(parts), 0.0, T))
    # solve_bvp needs strictly increasing nodes; drop near-duplicates
    keep = np.concatenate([[True], np.diff(mesh) > 1e-9])
    return mesh[keep]


def initial_guess(
    name: str,
    x0: ArrayLike,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mesh (m,) and BVP state (14, m) of the initial guess ``name`` (see :data:`GUESSES`)."""
    settings = settings or SolverSettings()
    parsed = _parse_guess(name)
    if parsed is None:
        raise ValueError(f"unknown guess {name!r}; accepted: paper_1, paper_2, const_<u1>_<u2>")
    x0 = np.asarray(x0, dtype=np.float64)
    kind, arg = parsed
    if kind == "paper":
        control, t1, t2 = _paper_plan(x0, theta, arg, params)
        events = [t1, t2]
    else:
        ua = np.clip(np.asarray(arg, dtype=np.float64), params.u_min, params.u_max)

        def control(t: NDArray) -> NDArray:
            return np.broadcast_to(ua, (t.shape[0], 2)).copy()

        events = []
    mesh = dense_mesh(events, settings, params)
    x, u = _rollout(x0, control, mesh)
    events = events + zone_events(mesh, x, theta, params)
    mesh = dense_mesh(events, settings, params)
    x, u = _rollout(x0, control, mesh)
    return mesh, _bvp_state(x, u, params)


def zone_events(t: NDArray, x: NDArray, theta: tuple[float, float], params: GameParams) -> list[float]:
    """Times where a car's front crosses an edge of its danger zone (linear interpolation)."""
    out = []
    for i, d in enumerate((x[:, D1], x[:, D2])):
        for edge in (params.zone_entry(theta[i]), params.zone_exit):
            s = d - edge
            idx = np.nonzero((s[:-1] < 0) & (s[1:] >= 0))[0]
            for k in idx:
                out.append(float(t[k] - s[k] * (t[k + 1] - t[k]) / (s[k + 1] - s[k])))
    return out


# --------------------------------------------------------------------------- solve
def bvp_stage(prob: NashBVP, mesh: NDArray, y: NDArray, settings: SolverSettings, max_nodes: int):
    """One ``solve_bvp`` run of ``prob`` from (mesh, y) with the settings' tolerances and analytic Jacobians."""
    return solve_bvp(
        prob.fun,
        prob.bc,
        mesh,
        y,
        fun_jac=prob.fun_jac,
        bc_jac=prob.bc_jac,
        tol=settings.tol,
        bc_tol=settings.bc_tol,
        max_nodes=max_nodes,
    )


def solve_guess(prob: NashBVP, mesh: NDArray, y: NDArray, settings: SolverSettings):
    """Staged solve_bvp from one guess; returns the converged scipy result or None, and stages used."""
    params = prob.params
    for stage in range(settings.max_stages):
        res = bvp_stage(prob, mesh, y, settings, settings.stage_nodes)
        if res.status == 0:
            return res, stage + 1
        if res.status == 2:  # singular Jacobian: this guess is hopeless
            return None, stage + 1
        fine = np.linspace(0.0, params.horizon, 3001)
        yf = res.sol(fine)
        events = zone_events(fine, yf[0:4].T, prob.theta, params)
        mesh = dense_mesh(events, settings, params)
        y = res.sol(mesh)
    return None, settings.max_stages


class _Candidate:
    """A converged BVP solution with its dense passive parts (cross co-states, values)."""

    def __init__(self, guess: str, prob: NashBVP, res: Any, n_fine: int) -> None:
        self.guess = guess
        self.prob = prob
        self.res = res
        self.fine_t = np.linspace(0.0, prob.params.horizon, n_fine)
        self.fine = full_solution(prob, self.fine_t, res.sol(self.fine_t))
        self.values = self.fine["value"][0].copy()
        self.first = int(first_to_zone(self.fine_t, self.fine["x"], prob.params))
        """Who reaches the zone first on the dense trajectory (1 or 2)."""

    def control(self, t: NDArray) -> NDArray:
        return self.prob.controls(self.res.sol(t))

    def __call__(self, t: ArrayLike) -> dict[str, NDArray[np.float64]]:
        """Dense output at times t (n,): x and own co-states from the BVP's C¹ cubic, the rest interpolated."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        y = self.res.sol(t)
        costate = np.empty((t.shape[0], 2, 4))
        for i in range(2):
            for k in range(4):
                costate[:, i, k] = np.interp(t, self.fine_t, self.fine["costate"][:, i, k])
        costate[:, 0, D1], costate[:, 0, V1] = y[P1D], y[P1V]
        costate[:, 1, D2], costate[:, 1, V2] = y[P2D], y[P2V]
        value = np.stack([np.interp(t, self.fine_t, self.fine["value"][:, i]) for i in range(2)], axis=-1)
        return {"x": y[0:4].T.copy(), "costate": costate, "value": value, "control": self.prob.controls(y)}


def solve_nash(
    x0: ArrayLike,
    theta: tuple[float, float] | Sequence[float],
    params: GameParams = DEFAULT_PARAMS,
    settings: SolverSettings | None = None,
    first: int | None = None,
    warm_start: tuple[ArrayLike, ArrayLike] | None = None,
) -> NashResult:
    """Certified complete-information open-loop Nash equilibrium from ``x0``.

    Parameters
    ----------
    x0 : array (4,)
        Initial joint state (d1, v1, d2, v2) [m, m/s].
    theta : (θ1, θ2)
        Aggressiveness of car 1 and car 2 (e.g. ``theta_pair("a_na")``).
    params : GameParams
    settings : SolverSettings
    first : 1, 2 or None
        Only equilibria in which car ``first`` reaches the physical zone start first
        (:func:`~intersection_env.game.first_to_zone`); None: any order (the game's selection,
        the largest certified V1 + V2).
    warm_start : (mesh (m,), BVP state (8, m)), optional
        An initial guess tried before ``settings.guesses`` (named ``"warm_start"``), e.g. a previous
        solution shifted in time: mesh increasing from 0 to ``params.horizon`` [s], rows as in
        :mod:`.bvp` (x, λ1[d1], λ1[v1], λ2[d2], λ2[v2]). If it converges to a certified equilibrium of
        the order asked for, that is returned and the named guesses are not tried.

    Returns
    -------
    NashResult
        Numerical failure is reported in ``status``/``message``, not raised.
    """
    start = time.perf_counter()
    settings = settings or SolverSettings()
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (4,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"x0 must be 4 finite numbers (d1, v1, d2, v2); got {x0!r}")
    theta = tuple(float(v) for v in theta)
    if len(theta) != 2 or not all(np.isfinite(theta)) or min(theta) <= 0:
        raise ValueError(f"theta must be two positive numbers (θ1, θ2); got {theta!r}")
    if first not in (None, 1, 2):
        raise ValueError(f"first must be 1, 2 or None (any order); got {first!r}")
    warm = None if warm_start is None else _check_warm_start(warm_start, params)
    prob = NashBVP(x0, theta, params)

    distinct: list[_Candidate] = []
    candidates: list[dict[str, Any]] = []
    chosen: _Candidate | None = None
    cert: CertificateResult | None = None
    names = ("warm_start", *settings.guesses) if warm is not None else settings.guesses
    for name in names:
        mesh, y = warm if name == "warm_start" else initial_guess(name, x0, theta, params, settings)
        res, stages = solve_guess(prob, mesh, y, settings)
        if res is None:
            candidates.append({"guess": name, "converged": False, "stages": stages})
            continue
        cand = _Candidate(name, prob, res, settings.n_fine)
        entry = {
            "guess": name,
            "converged": True,
            "stages": stages,
            "values": [float(v) for v in cand.values],
            "nodes": int(res.x.shape[0]),
            "certified": None,
        }
        # the same equilibrium reached from another guess: keep the first
        dup = next((c for c in distinct if np.allclose(c.values, cand.values, rtol=1e-4, atol=1e-3)), None)
        if dup is not None:
            entry["duplicate_of"] = dup.guess
        elif first is not None and cand.first != first:
            entry["other_order"] = True  # not an equilibrium of the order asked for
        else:
            distinct.append(cand)
        candidates.append(entry)
        if name == "warm_start" and cand in distinct:  # a certified warm start ends the search
            c = certify(cand.control, x0, theta, cand.values, params, settings.certificate)
            entry.update(
                certified=c.certified, gains=[float(g) for g in c.gains], tolerance=[float(g) for g in c.tolerance]
            )
            if c.certified:
                chosen, cert = cand, c
                break

    by_guess = {c["guess"]: c for c in candidates}
    ranked = [] if chosen is not None else sorted(distinct, key=lambda c: -float(c.values.sum()))
    for cand in ranked:
        if by_guess[cand.guess]["certified"] is not None:  # the warm start, already refused
            continue
        c = certify(cand.control, x0, theta, cand.values, params, settings.certificate)
        entry = by_guess[cand.guess]
        entry.update(
            certified=c.certified, gains=[float(g) for g in c.gains], tolerance=[float(g) for g in c.tolerance]
        )
        if c.certified:
            chosen, cert = cand, c
            break
    if chosen is not None:
        status, message = 0, f"certified equilibrium from guess {chosen.guess} ({len(distinct)} distinct candidate(s))"
        gains, tol = cert.gains, cert.tolerance
    elif distinct:
        chosen = max(distinct, key=lambda c: float(c.values.sum()))
        entry = by_guess[chosen.guess]
        gains, tol = np.asarray(entry["gains"]), np.asarray(entry["tolerance"])
        status = 1
        message = f"{len(distinct)} distinct BVP candidate(s) converged but none is certified as an equilibrium"
    else:
        status, message = 2, "no initial guess converged"
        if first is not None:
            n_other = sum(bool(c.get("other_order")) for c in candidates)
            message += f" to an equilibrium with car {first} first ({n_other} converged with the other car first)"
        gains = tol = np.full(2, np.nan)

    if chosen is None:
        return NashResult(
            status=status,
            message=message,
            certified=False,
            gains=gains,
            tolerance=tol,
            guess="",
            seconds=time.perf_counter() - start,
            t=np.zeros(0),
            x=np.zeros((0, 4)),
            costate=np.zeros((0, 2, 4)),
            value=np.zeros((0, 2)),
            control=np.zeros((0, 2)),
            first=0,
            sol=None,
            candidates=candidates,
            certificate=None,
            x0=x0,
            theta=theta,
        )
    arrays = chosen(chosen.res.x)
    result = NashResult(
        status=status,
        message=message,
        certified=status == 0,
        gains=np.asarray(gains, dtype=np.float64),
        tolerance=np.asarray(tol, dtype=np.float64),
        guess=chosen.guess,
        seconds=time.perf_counter() - start,
        t=chosen.res.x.copy(),
        first=chosen.first,
        sol=chosen,
        candidates=candidates,
        certificate=cert,
        x0=x0,
        theta=theta,
        **arrays,
    )
    car_2_first_tie = bool(symmetric_tie(x0, theta)) and chosen.first == 2
    if car_2_first_tie and settings.symmetric_tie == "car_1_first" and first is None:
        result = swap_cars(result)
        result.message += "; symmetric instance: returned as the mirror image with car 1 first"
    return result


def _check_warm_start(warm_start: tuple[ArrayLike, ArrayLike], params: GameParams) -> tuple[NDArray, NDArray]:
    """(mesh (m,), y (8, m)) of a warm start as float arrays, or a ValueError saying what is accepted."""
    try:
        mesh, y = (np.asarray(a, dtype=np.float64) for a in warm_start)
    except (TypeError, ValueError):
        raise ValueError("warm_start must be a pair (mesh (m,), BVP state (8, m)) of float arrays") from None
    ok = mesh.ndim == 1 and mesh.size >= 2 and y.shape == (N_BVP, mesh.size) and np.isfinite(y).all()
    if not ok or np.any(np.diff(mesh) <= 0) or abs(mesh[0]) > 1e-9 or abs(mesh[-1] - params.horizon) > 1e-9:
        raise ValueError(
            f"warm_start must be (mesh (m,) strictly increasing from 0 to T = {params.horizon:g} s, finite BVP state "
            f"({N_BVP}, m)); got mesh shape {mesh.shape} and state shape {y.shape}"
        )
    mesh = mesh.copy()
    mesh[0], mesh[-1] = 0.0, params.horizon  # exactly the interval of the game
    return mesh, y


def _swap_dense(d: dict[str, NDArray[np.float64]]) -> dict[str, NDArray[np.float64]]:
    """Dense arrays (x (n, 4), costate (n, 2, 4), value (n, 2), control (n, 2)) with the cars swapped."""
    return {
        "x": swap_state(d["x"]),
        "costate": swap_state(d["costate"][:, ::-1]),
        "value": d["value"][:, ::-1].copy(),
        "control": d["control"][:, ::-1].copy(),
    }


def swap_cars(result: NashResult) -> NashResult:
    """The same solution with the cars' names swapped: an equilibrium of the game with θ reversed from Px0.

    x' = Px with P = (d2, v2, d1, v1); V'ᵢ = V_j; λ'ᵢ = P λ_j (P is a permutation); gains, tolerances
    and the certificate's per-car numbers swap; ``first`` becomes the other car.
    """
    if result.sol is None:
        raise ValueError("swap_cars needs a solution (this result has none)")
    original = result.sol

    def sol(t: ArrayLike) -> dict[str, NDArray[np.float64]]:
        return _swap_dense(original(t))

    cert = result.certificate
    if cert is not None:
        cert = replace(
            cert,
            **{f: np.asarray(getattr(cert, f))[::-1].copy() for f in _PER_CAR_CERT_FIELDS},
            best_start=list(cert.best_start)[::-1],
        )
    return replace(
        result,
        gains=result.gains[::-1].copy(),
        tolerance=result.tolerance[::-1].copy(),
        first={1: 2, 2: 1}.get(result.first, result.first),
        sol=sol,
        certificate=cert,
        x0=swap_state(result.x0),
        theta=(result.theta[1], result.theta[0]),
        **_swap_dense({k: getattr(result, k) for k in ("x", "costate", "value", "control")}),
    )
