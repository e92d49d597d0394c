"""How good the value networks are: the accuracy report and the closed-loop check (docs/value_networks.md).

Subcommands (``python -m training <cmd> --help``):

- ``value-report``: value relative MAE and co-state relative error on the test split (pooled
  over both cars and all trajectory points, docs/value_networks.md), with the paper's numbers
  beside them; one :class:`ValueReport` per θ pair.
- ``closed-loop``: both cars act by argmax Q with the true θ pair from every test x0; the
  closed-loop social value and the first car through the crossing are compared with the BVP
  equilibrium of the data set; one :class:`ClosedLoopReport` per θ pair.

Importing this module does not import torch (the networks are loaded inside the functions).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.q_values import DEFAULT_GRID
from intersection_env.game import first_to_zone, symmetric_tie
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, parse_theta_pair, theta_pair
from training.dataset.format import default_data_dir, shipped_data_root
from training.errors import CLIError
from training.io import strict_json

__all__ = [
    "PAPER_NUMBERS",
    "TARGETS",
    "ClosedLoopCase",
    "ClosedLoopReport",
    "ValueReport",
    "accuracy",
    "closed_loop_report",
    "closed_loop_reports",
    "register",
    "theta_names",
    "value_report",
]

PAPER_NUMBERS = {
    "value_rel_mae_na": 0.1564,
    "value_rel_mae_a": 0.1217,
    "costate_rel_err_hardest": 0.8373,
}
"""The paper's reported test errors (non-aggressive / aggressive values, hardest co-states)."""

TARGETS = {"value_rel_mae": 0.03, "costate_rel_err": 0.25}
VISITED_TARGETS = {"visited_value_rel_mae": 0.05, "visited_q_agreement": 0.95, "x0_value_rel_mae": 0.03}
"""Targets where the agents look: value error ≤ 5 %, Q argmax agreement ≥ 95 %, fresh-x0 value error ≤ 3 %."""


def meets_visited_targets(m: dict[str, Any]) -> bool:
    """Whether the visited-state metrics ``m`` (:func:`training.dataset.visited.visited_accuracy`) meet
    :data:`VISITED_TARGETS` (a NaN metric, e.g. no usable Q triple, does not)."""
    return (
        m["visited_value_rel_mae"] <= VISITED_TARGETS["visited_value_rel_mae"]
        and m["visited_q_agreement"] >= VISITED_TARGETS["visited_q_agreement"]
        and m["x0_value_rel_mae"] <= VISITED_TARGETS["x0_value_rel_mae"]
    )


"""The project's accuracy targets per θ pair."""


def theta_names(values: Iterable[Any] | None) -> tuple[str, ...]:
    """θ-pair names from any spellings :func:`~intersection_env.params.parse_theta_pair` accepts (None: all four).

    Duplicates are dropped (first occurrence kept); a bad spelling is a ``ValueError`` saying what is accepted.
    """
    if values is None:
        return THETA_PAIRS
    return tuple(dict.fromkeys(parse_theta_pair(v)[0] for v in values))


def _cli_thetas(values: Sequence[str] | None) -> tuple[str, ...]:
    try:
        return theta_names(values)
    except ValueError as exc:
        raise CLIError(f"--theta: {exc}") from None


def accuracy(
    model: Any,
    x: NDArray,
    t: NDArray,
    value: NDArray,
    costate: NDArray,
    chunk: int = 65536,
    gradient: NDArray | None = None,
) -> dict[str, float]:
    """Test errors of ``model`` on points (x (M, 4), t (M,)) with targets value (M, 2), costate (M, 2, 4).

    ``model(x, t) -> (M, 2)`` and ``model.costate(x, t) -> (M, 2, 4)`` (a ``ValueModel``). Returns
    ``value_rel_mae`` = mean|V̂ − V| / mean|V| and ``costate_rel_err`` = mean‖∇V̂ − λ‖ / mean‖λ‖, both
    pooled over both players and all points, and ``n_points`` = M; with ``gradient`` (M, 2, 4), a second
    target for ∇V̂ (the value gradients), also ``gradient_rel_err`` = mean‖∇V̂ − ∇V‖ / mean‖∇V‖ from the same
    ∇V̂.
    """
    targets = {"costate_rel_err": costate} | ({} if gradient is None else {"gradient_rel_err": gradient})
    v_err = 0.0
    err = dict.fromkeys(targets, 0.0)
    for s in range(0, len(t), chunk):
        sl = slice(s, s + chunk)
        v_err += float(np.abs(model(x[sl], t[sl]) - value[sl]).sum())
        lam_hat = model.costate(x[sl], t[sl])
        for name, target in targets.items():
            err[name] += float(np.linalg.norm(lam_hat - target[sl], axis=-1).sum())
    v_norm = float(np.abs(value).astype(np.float64).sum())
    out = {"value_rel_mae": v_err / max(v_norm, 1e-300)}
    for name, target in targets.items():
        out[name] = err[name] / max(float(np.linalg.norm(target.astype(np.float64), axis=-1).sum()), 1e-300)
    return out | {"n_points": len(t)}


@dataclass(frozen=True)
class ValueReport:
    """Test-split accuracy of one θ pair's value network (errors are fractions, not per cent)."""

    theta: str
    """θ-pair name."""
    value_rel_mae: float
    """mean|V̂ − V| / mean|V|, pooled over both cars and all test points."""
    costate_rel_err: float
    """mean‖∇ₓV̂ − λ‖ / mean‖λ‖, pooled the same way."""
    n_points: int
    """Test points (all points of all certified test trajectories)."""
    n_cases: int
    """Certified test trajectories."""
    n_tie_cases: int
    """Test x0 that are symmetric ties (θ1 = θ2, d1 = d2, v1 = v2; :func:`~intersection_env.game.symmetric_tie`)."""
    value_rel_mae_excl_ties: float | None = None
    """``value_rel_mae`` without the tie cases (None when there are none, or nothing else)."""
    costate_rel_err_excl_ties: float | None = None
    """``costate_rel_err`` without the tie cases."""
    gradient_rel_err: float | None = None
    """mean‖∇ₓV̂ − ∇ₓV‖ / mean‖∇ₓV‖ against the test split's value gradients (``python -m training gradients``;
    they differ from the co-states λ where the cars interact, docs/nash.md); None without gradient files."""
    gradient_costate_gap: float | None = None
    """mean‖∇ₓV − λ‖ / mean‖λ‖ of the exact targets themselves: the co-state error of a network whose gradients
    were exactly ∇ₓV (one that fits ∇ₓV to ``gradient_rel_err`` is within that much of it, by the triangle
    inequality); None without gradient files."""
    visited: dict[str, float] | None = None
    """Accuracy where the agents look (:func:`training.dataset.visited.visited_accuracy`: ``visited_value_rel_mae``,
    ``visited_costate_rel_err``, ``visited_free_value_violations``, ``visited_q_agreement``,
    ``x0_value_rel_mae`` and counts); None without a visited-state test set."""

    @property
    def meets_targets(self) -> bool:
        """Both errors within :data:`TARGETS`; the gradient error is the value gradient's when it is known (the
        networks' gradient is ∇ₓV̂, and ∇ₓV is what it estimates), else the co-states'."""
        grad = self.costate_rel_err if self.gradient_rel_err is None else self.gradient_rel_err
        return self.value_rel_mae <= TARGETS["value_rel_mae"] and grad <= TARGETS["costate_rel_err"]


SHIPPED_VISITED = ("visited", "visited_costate_nets", "visited_gradient_nets")
"""The shipped visited-state test sets that ``value-report`` pools by default, named by the networks whose play
drew them: the first ones (fitted on the t = 0 grid), those whose gradients were fitted to the co-states, and
those fitted to the value gradients (16, 48 and 32 states with exact Q)."""


def default_visited_dirs() -> list[Path]:
    """The shipped visited-state test sets that exist (:data:`SHIPPED_VISITED`, in
    :func:`~training.dataset.format.shipped_data_root`, ``data/`` in the repository)."""
    root = shipped_data_root()
    return [root / name for name in SHIPPED_VISITED if (root / name / "manifest.json").is_file()]


def value_report(
    data: str | Path | None = None,
    models: str | Path | None = None,
    thetas: Iterable[Any] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
    visited: str | Path | Sequence[str | Path] | None = None,
) -> dict[str, ValueReport]:
    """Test-split errors of the models in ``models`` (default: shipped), keyed by θ-pair name.

    ``thetas``: θ pairs in any spelling :func:`~intersection_env.params.parse_theta_pair` accepts.
    ``visited``: one visited-state test set or several, pooled (default: the shipped ones that exist,
    :func:`default_visited_dirs`; a named directory without ``manifest.json`` is a ``FileNotFoundError``), whose
    metrics fill
    :attr:`ValueReport.visited`; with several, also ``visited_q_agreement_by_set`` and
    ``n_q_triples_by_set`` (keyed by directory name).
    """
    from agents.value_net import ValueModelSet, load_value_model
    from training.dataset.format import load_split
    from training.dataset.gradients import load_gradients

    data = default_data_dir() if data is None else data
    if visited is None:
        dirs = default_visited_dirs()
    else:
        dirs = [Path(visited)] if isinstance(visited, (str, os.PathLike)) else [Path(v) for v in visited]
        for d in dirs:
            if not (d / "manifest.json").is_file():
                raise FileNotFoundError(
                    f"no visited-state test set at {d} (no manifest.json); build one with "
                    f"`python -m training visited --out {d}`, or leave --visited out for the shipped sets"
                )
    at_visited: dict[str, dict[str, Any]] = {}
    names = theta_names(thetas)
    loaded = {theta: load_value_model(theta, models, params) for theta in names}
    if dirs:
        from training.dataset.visited import visited_accuracy

        at_visited = visited_accuracy(ValueModelSet(list(loaded.values())), dirs, params)

    out = {}
    for theta in names:
        model = loaded[theta]
        test = load_split(data, theta, "test", params)
        try:
            gradient = load_gradients(data, test)
        except ValueError:  # no value-gradient files (`python -m training gradients` makes them)
            gradient = None
        acc = accuracy(model, test.x, test.t, test.value, test.costate, gradient=gradient)
        gap = None
        if gradient is not None:
            lam = test.costate.astype(np.float64)
            gap = float(np.linalg.norm(gradient - lam, axis=-1).sum() / max(np.linalg.norm(lam, axis=-1).sum(), 1e-300))
        # Diagnostic beside the metric: with θ1 = θ2 and d1 = d2 the game is symmetric and the two mirror-image
        # equilibria (car 1 first / car 2 first) have the same social value. The data set holds the car-1-first
        # one by convention (SolverSettings.symmetric_tie), but the training grid has no such x0
        # (d1 − d2 = 0.1 + 0.5k): these test trajectories sit on the edge of each branch's data.
        tie_case = symmetric_tie(test.x0, theta_pair(theta))
        keep = ~tie_case[test.case]
        excl: dict[str, float] = {}
        if tie_case.any() and keep.any():
            sub = accuracy(model, test.x[keep], test.t[keep], test.value[keep], test.costate[keep])
            excl = {
                "value_rel_mae_excl_ties": sub["value_rel_mae"],
                "costate_rel_err_excl_ties": sub["costate_rel_err"],
            }
        out[theta] = ValueReport(
            theta=theta,
            value_rel_mae=acc["value_rel_mae"],
            costate_rel_err=acc["costate_rel_err"],
            n_points=acc["n_points"],
            n_cases=len(test.case_ids),
            n_tie_cases=int(tie_case.sum()),
            gradient_rel_err=acc.get("gradient_rel_err"),
            gradient_costate_gap=gap,
            visited=at_visited.get(theta),
            **excl,
        )
    return out


@dataclass(frozen=True)
class ClosedLoopCase:
    """One test x0 of the closed-loop check."""

    case: str
    x0: list[float]
    bvp_social_value: float
    """V1 + V2 of the BVP equilibrium at t = 0."""
    closed_loop_social_value: float
    """v1 + v2 paid to the argmax-Q closed loop."""
    rel_gap: float
    """(closed loop − BVP) / |BVP|."""
    replay_social_value: float
    """The equilibrium's own controls replayed with the closed loop's step and rewards (NaN: partial trajectory)."""
    rel_gap_env: float
    """(closed loop − replay) / |replay|."""
    bvp_first: int
    """Car (1 or 2) first at the physical zone start in the equilibrium (the manifest's ``first``)."""
    closed_loop_first: int
    """The same in the closed loop (:func:`~intersection_env.game.first_to_zone`)."""
    symmetric_tie: bool
    """θ1 = θ2, d1 = d2, v1 = v2: both mirror equilibria are equally valid."""


@dataclass(frozen=True)
class ClosedLoopReport:
    """The closed-loop check of one θ pair; shares are fractions of the test x0, gaps relative."""

    n_cases: int
    same_first: float
    """Share with the same car first as in the equilibrium."""
    within_tolerance: float
    """Share with |rel_gap| ≤ tolerance."""
    both: float
    """Share with both (the target: ≥ 90 %)."""
    mean_abs_gap: float
    median_abs_gap: float
    max_abs_gap: float
    median_abs_diff: float
    """Median |closed loop − BVP| social value."""
    within_tolerance_env: float
    """Like ``within_tolerance`` against the replay (NaN when no case spans the horizon)."""
    both_env: float
    median_abs_gap_env: float
    replay_within_tolerance: float
    """Share of x0 where the replay itself is within the tolerance of the BVP value."""
    replay_median_abs_gap: float
    n_tie_cases: int
    both_excl_ties: float
    cases: list[ClosedLoopCase] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (the ``--json`` output of one θ pair)."""
        return asdict(self)


def _replay_social(
    data: Any, k: int, theta: tuple[float, float], params: GameParams, reward_mode: str = "sampled"
) -> float:
    """Social value the env pays the equilibrium of case ``k`` (:func:`~intersection_env.nash.replay_return`)
    under ``reward_mode``; NaN if the case's trajectory does not span the horizon (test data sets may hold
    partial trajectories)."""
    from intersection_env.nash import replay_return

    p = data.case_points(k)
    if p["t"][0] > 1e-6 or p["t"][-1] < params.horizon - 1e-6:
        return math.nan
    returns, _ = replay_return(p["t"], p["costate"], p["x"][0], theta, params, reward_mode=reward_mode)
    return float(returns.sum())


def _nan_mean(flags: NDArray, keep: NDArray) -> float:
    """Mean of ``flags[keep]``; NaN when nothing is kept."""
    return float(flags[keep].mean()) if keep.any() else math.nan


def closed_loop_report(
    data: str | Path | None = None,
    models: str | Path | None = None,
    thetas: Iterable[Any] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
    tolerance: float = 0.05,
    grid: tuple[float, ...] = DEFAULT_GRID,
    reward_mode: str = "sampled",
) -> dict[str, ClosedLoopReport]:
    """Closed-loop argmax-Q play vs the BVP equilibria of the test split (the paper's Fig. 4e,f).

    Per θ pair: for every certified test x0, the relative social-value gap
    (v1 + v2 − (V1 + V2)) / |V1 + V2| against the equilibrium's values at t = 0, and whether the
    same car reaches the physical zone start R/2 − W/2 first (the manifest's ``first``; both by
    :func:`~intersection_env.game.first_to_zone`, the solver's rule). The cars decide every
    ``params.dt`` (a finer step than the env's separates the networks' error from the env's
    discretisation: the networks are continuous-time values). ``reward_mode`` is how the closed loop
    and the replay are paid (docs/game.md): "sampled" (the env's default) or "integrated".

    Beside it (``*_env``, ``replay_*``): the equilibrium's own controls replayed with the same step and
    rewards (:func:`~intersection_env.nash.replay_return`). Its gap to V1 + V2 is the discretisation
    floor: the env sums the collision term at the step starts only, and its sigmoid edges (~6 ms) are
    far shorter than 0.05 s, so even the exact equilibrium is paid a few per cent more or less.
    """
    return closed_loop_reports(data, models, thetas, params, tolerance, grid, (reward_mode,))[reward_mode]


def closed_loop_reports(
    data: str | Path | None = None,
    models: str | Path | None = None,
    thetas: Iterable[Any] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
    tolerance: float = 0.05,
    grid: tuple[float, ...] = DEFAULT_GRID,
    reward_modes: tuple[str, ...] = ("sampled", "integrated"),
) -> dict[str, dict[str, ClosedLoopReport]]:
    """:func:`closed_loop_report` under each of ``reward_modes`` from one closed-loop run per θ pair:
    {reward mode: {θ pair: report}} (the engine pays every episode both ways)."""
    from agents.value_net import load_value_models
    from intersection_env.game import check_reward_mode
    from training.dataset.format import load_manifest, load_split

    for mode in reward_modes:
        check_reward_mode(mode)
    data = default_data_dir() if data is None else data
    from agents.rollout import Scenario, run_scenarios

    thetas = theta_names(thetas)
    manifest = load_manifest(data, params)
    value_set = load_value_models(thetas, models, params)
    times = np.arange(params.n_steps + 1) * params.dt
    out: dict[str, dict[str, ClosedLoopReport]] = {mode: {} for mode in reward_modes}
    for theta in thetas:
        test = load_split(data, theta, "test", params)
        first0 = test.case == np.arange(len(test.case_ids))[:, None]
        bvp_social = np.array([test.value[m][np.argmin(test.t[m])].sum() for m in first0], dtype=np.float64)
        th = theta_pair(theta)
        bvp_first = np.array([int(manifest["cases"][cid]["first"]) for cid in test.case_ids])
        th1, th2 = theta.split("_")
        scenarios = [Scenario(tuple(x0), theta=(th1, th2), empathy=("complete", "complete")) for x0 in test.x0]
        # the cars see exact states: this checks the networks, not the env's float32 observations
        batch = run_scenarios(scenarios, value_set, grid, params=params, observation_dtype=np.float64)
        cl_first = first_to_zone(times, batch.states, params)
        # symmetric ties: both mirror equilibria are equally valid, see value_report
        tie = symmetric_tie(test.x0, th)
        for mode in reward_modes:
            ret = batch.values if mode == "sampled" else batch.values_integrated
            replay_social = np.array([_replay_social(test, k, th, params, mode) for k in range(len(test.case_ids))])
            out[mode][theta] = _closed_loop_summary(
                test, bvp_social, bvp_first, ret, replay_social, cl_first, tie, tolerance
            )
    return out


def _closed_loop_summary(
    test: Any,
    bvp_social: NDArray,
    bvp_first: NDArray,
    ret: NDArray,
    replay_social: NDArray,
    cl_first: NDArray,
    tie: NDArray,
    tolerance: float,
) -> ClosedLoopReport:
    """The :class:`ClosedLoopReport` of one θ pair and reward mode from the closed loop's returns ``ret`` (S, 2)."""
    gap = (ret.sum(-1) - bvp_social) / np.abs(bvp_social)
    gap_env = (ret.sum(-1) - replay_social) / np.abs(replay_social)
    floor = (replay_social - bvp_social) / np.abs(bvp_social)
    same = cl_first == bvp_first
    close = np.abs(gap) <= tolerance
    close_env = np.abs(gap_env) <= tolerance
    replayed = np.isfinite(replay_social)
    return ClosedLoopReport(
        n_cases=len(test.case_ids),
        same_first=float(same.mean()),
        within_tolerance=float(close.mean()),
        both=float((same & close).mean()),
        mean_abs_gap=float(np.abs(gap).mean()),
        median_abs_gap=float(np.median(np.abs(gap))),
        max_abs_gap=float(np.abs(gap).max()),
        median_abs_diff=float(np.median(np.abs(ret.sum(-1) - bvp_social))),
        within_tolerance_env=_nan_mean(close_env, replayed),
        both_env=_nan_mean(same & close_env, replayed),
        median_abs_gap_env=float(np.median(np.abs(gap_env[replayed]))) if replayed.any() else math.nan,
        replay_within_tolerance=_nan_mean(np.abs(floor) <= tolerance, replayed),
        replay_median_abs_gap=float(np.median(np.abs(floor[replayed]))) if replayed.any() else math.nan,
        n_tie_cases=int(tie.sum()),
        both_excl_ties=float((same & close)[~tie].mean()) if (~tie).any() else float("nan"),
        cases=[
            ClosedLoopCase(
                case=cid,
                x0=[float(v) for v in test.x0[k]],
                bvp_social_value=float(bvp_social[k]),
                closed_loop_social_value=float(ret[k].sum()),
                rel_gap=float(gap[k]),
                replay_social_value=float(replay_social[k]),
                rel_gap_env=float(gap_env[k]),
                bvp_first=int(bvp_first[k]),
                closed_loop_first=int(cl_first[k]),
                symmetric_tie=bool(tie[k]),
            )
            for k, cid in enumerate(test.case_ids)
        ],
    )


def _by_set(m: dict[str, Any]) -> str:
    """The per-set Q agreement of a pooled visited-state report, e.g. "  93.3 % (30) / 97.6 % (85)"."""
    if "n_q_triples_by_set" not in m:
        return ""
    agree, n = m["visited_q_agreement_by_set"], m["n_q_triples_by_set"]
    return "  " + " / ".join(f"{100 * agree[k]:.1f}% ({n[k]})" for k in n)


# ------------------------------------------------------------------------ command line
def _cmd_value_report(args: argparse.Namespace) -> int:
    try:
        report = value_report(args.data, args.models, _cli_thetas(args.theta), visited=args.visited)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        keys = ("value_rel_mae", "costate_rel_err", "gradient_rel_err", "gradient_costate_gap")
        table = {k: {m: getattr(r, m) for m in keys} | (r.visited or {}) for k, r in report.items()}
        print(strict_json(table))
        return 0
    print(
        f"Value-network accuracy on the test split of {args.data} (docs/value_networks.md; pooled over both cars "
        "and all points)"
    )
    print(
        f"{'theta':7s} {'cases':>5s} {'points':>7s} {'value rel MAE':>14s} {'co-state rel err':>17s} "
        f"{'∇V rel err':>11s} {'(∇V vs λ)':>10s}  target   "
        "| without symmetric-tie x0 (θ1 = θ2, d1 = d2): ties, value, co-state"
    )
    for theta, r in report.items():
        extra = "| -"
        if r.value_rel_mae_excl_ties is not None:
            extra = (
                f"| {r.n_tie_cases} ties, {100 * r.value_rel_mae_excl_ties:.2f}%, "
                f"{100 * r.costate_rel_err_excl_ties:.2f}%"
            )
        print(
            f"{theta:7s} {r.n_cases:5d} {r.n_points:7d} {100 * r.value_rel_mae:13.2f}% "
            f"{100 * r.costate_rel_err:16.2f}% "
            f"{'-' if r.gradient_rel_err is None else f'{100 * r.gradient_rel_err:.2f}%':>11s} "
            f"{'-' if r.gradient_costate_gap is None else f'{100 * r.gradient_costate_gap:.1f}%':>10s}  "
            f"{'met   ' if r.meets_targets else 'MISSED'}   {extra}"
        )
    print(
        f"paper: value rel MAE {100 * PAPER_NUMBERS['value_rel_mae_na']:.2f} % (non-aggressive), "
        f"{100 * PAPER_NUMBERS['value_rel_mae_a']:.2f} % (aggressive); co-state rel err "
        f"{100 * PAPER_NUMBERS['costate_rel_err_hardest']:.2f} % (hardest case). "
        f"Targets: <= {100 * TARGETS['value_rel_mae']:.0f} % / <= {100 * TARGETS['costate_rel_err']:.0f} % (the "
        "gradient against ∇V when `python -m training gradients` has been run, else against λ). (∇V vs λ): the exact "
        "value gradients' own distance from the co-states, the co-state error of a network with exact ∇V."
    )
    if any(r.visited for r in report.values()):
        print()
        sets = next((m.get("n_q_triples_by_set") for m in (r.visited for r in report.values()) if m), None)
        pooled = f", pooled: {', '.join(sets)}" if sets else ""
        print(
            f"Where the agents look (visited-state test set{pooled}; docs/value_networks.md): certified equilibria at"
        )
        print("states of evaluation rollouts (t in (0, 1.5] s) and at fresh random x0 (t = 0)")
        print(
            f"{'theta':7s} {'states':>6s} {'value rel MAE':>14s} {'co-state rel err':>17s} {'V > V_free':>10s} "
            f"{'Q argmax agree':>15s} {'Q regret mean/max':>17s} {'x0 value rel MAE':>17s}  target"
            + ("  Q agree by set" if sets else "")
        )
        for theta, r in report.items():
            m = r.visited
            if not m:
                continue
            print(
                f"{theta:7s} {m['n_states']:6d} {100 * m['visited_value_rel_mae']:13.2f}% "
                f"{100 * m['visited_costate_rel_err']:16.2f}% {100 * m['visited_free_value_violations']:9.1f}% "
                f"{100 * m['visited_q_agreement']:10.1f}% ({m['n_q_triples']:2d}) "
                f"{m['visited_q_regret_mean']:10.2f} / {m['visited_q_regret_max']:5.2f} "
                f"{100 * m['x0_value_rel_mae']:16.2f}%  {'met   ' if meets_visited_targets(m) else 'MISSED'}"
                + _by_set(m)
            )
        print(
            "targets: visited value <= 5 %, Q agreement >= 95 % (triples whose exact best and second Q differ > 0.1),"
        )
        print("random x0 <= 3 %; Q regret: exact Q lost by the network's choice on those triples")
    return 0


def _cmd_closed_loop(args: argparse.Namespace) -> int:
    thetas = _cli_thetas(args.theta)
    try:
        grid = tuple(args.grid) if args.grid else DEFAULT_GRID
        params = DEFAULT_PARAMS if args.dt is None else replace(DEFAULT_PARAMS, dt=args.dt)
        report = closed_loop_report(
            args.data, args.models, thetas, params, tolerance=args.tolerance, grid=grid, reward_mode=args.reward
        )
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(strict_json({k: r.to_dict() for k, r in report.items()}))
        return 0
    tol = 100 * args.tolerance
    values = args.grid or DEFAULT_GRID
    grid = ",".join(f"{g:g}" for g in values)
    if len(values) > 8:
        grid = f"{len(values)} values {min(values):g}…{max(values):g}"
    dt = DEFAULT_PARAMS.dt if args.dt is None else args.dt
    print(
        f"Closed loop (both cars argmax Q every {dt:g} s, true θ, grid {grid}, {args.reward} rewards) vs BVP "
        f"equilibria, test split of {args.data}"
    )
    print(
        f"{'theta':7s} {'cases':>5s} {'same first':>10s} {f'|gap|<={tol:g}%':>11s} {'both':>6s} "
        f"{'mean|gap|':>9s} {'median':>7s} {'max|gap|':>8s} {'median|ΔSV|':>11s}  target (both >= 90%) "
        f"| both, no ties | replay <={tol:g}%"
    )
    for theta, r in report.items():
        print(
            f"{theta:7s} {r.n_cases:5d} {100 * r.same_first:9.1f}% {100 * r.within_tolerance:10.1f}% "
            f"{100 * r.both:5.1f}% {100 * r.mean_abs_gap:8.2f}% {100 * r.median_abs_gap:6.2f}% "
            f"{100 * r.max_abs_gap:7.2f}% {r.median_abs_diff:11.2f}  {'met   ' if r.both >= 0.9 else 'MISSED'}"
            f"               | {100 * r.both_excl_ties:5.1f}% ({r.n_tie_cases})"
            f" | {100 * r.replay_within_tolerance:5.1f}%"
        )
    print(
        f"replay: the equilibrium's own controls held over each {dt:g} s step and scored like the env; the share "
        f"within {tol:g}% of the BVP value is what the step alone does to the exact equilibrium "
        "(left-point sums of the collision term, whose edges last ~6 ms)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``value-report`` and ``closed-loop`` (either already present is left as it is)."""
    theta_help = "θ pair: a name (a_na), two names (a,na) or two numbers (1,5); repeatable; default all four"
    if "value-report" not in subparsers.choices:
        p = subparsers.add_parser(
            "value-report", help="value / co-state errors of the value networks on the test split"
        )
        p.add_argument(
            "--data", default=str(default_data_dir()), help="Nash data-set directory (default: the shipped data/nash)"
        )
        p.add_argument("--models", default=None, help="model directory (default: the shipped agents/models)")
        p.add_argument("--theta", action="append", help=theta_help)
        p.add_argument(
            "--visited",
            nargs="+",
            default=None,
            metavar="DIR",
            help="visited-state test set(s), pooled (default: the shipped data/visited, data/visited_costate_nets and "
            "data/visited_gradient_nets)",
        )
        p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair")
        p.set_defaults(func=_cmd_value_report)

    if "closed-loop" not in subparsers.choices:
        p = subparsers.add_parser("closed-loop", help="argmax-Q play with the value networks vs the BVP equilibria")
        p.add_argument(
            "--data", default=str(default_data_dir()), help="Nash data-set directory (default: the shipped data/nash)"
        )
        p.add_argument("--models", default=None, help="model directory (default: the shipped agents/models)")
        p.add_argument("--theta", action="append", help=theta_help)
        p.add_argument("--tolerance", type=float, default=0.05, help="relative social-value tolerance (default 0.05)")
        p.add_argument(
            "--grid", nargs="+", type=float, help="acceleration grid [m/s²] (default the paper's -5 0 3 7 10)"
        )
        p.add_argument(
            "--dt",
            type=float,
            help="decision step [s] of the closed loop (default the env's 0.05; must divide T = 3 s): a finer step "
            "separates the networks' error from the env's discretisation",
        )
        p.add_argument(
            "--reward",
            choices=("sampled", "integrated"),
            default="sampled",
            help="how the closed loop and the replay are paid (docs/game.md; default sampled, the env's)",
        )
        p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair (NaN as null)")
        p.set_defaults(func=_cmd_closed_loop)
