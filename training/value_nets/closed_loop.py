"""The closed-loop check of the networks: ``python -m training closed-loop``.

Both cars act with the true θ pair from every test x0, by a decision rule (``"costate"``: clip(λ̂[v]/2) of the
co-state networks; ``"value"``: argmax Q of the value networks); the closed-loop social value and the first car
through the crossing are compared with the BVP equilibrium of the data set; one :class:`ClosedLoopReport` per θ
pair. Beside it, on a sample of x0, the exact reference: the equilibrium re-solved at every step.

Importing this module does not import torch (the networks are loaded inside the functions).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.decision import DECISION_RULES, DEFAULT_DECISION_RULE
from agents.q_values import DEFAULT_GRID
from intersection_env.game import REWARD_MODES, first_to_zone, symmetric_tie
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.cli import (
    add_config_arguments,
    add_theta_argument,
    config_from_args,
    option,
    parse_thetas,
    positive_float,
)
from training.dataset.format import default_data_dir
from training.errors import CLIError
from training.io import strict_json
from training.value_nets.accuracy import ModelSources, theta_names

__all__ = [
    "ClosedLoopCase",
    "ClosedLoopConfig",
    "ClosedLoopReport",
    "ReferenceSummary",
    "closed_loop_report",
    "closed_loop_reports",
    "reference_summaries",
    "register",
    "summarise_play",
]


@dataclass(frozen=True)
class ClosedLoopConfig(ModelSources):
    """The settings of ``python -m training closed-loop`` (its flags, besides ``--theta`` and ``--json``)."""

    tolerance: float = option(0.05, "relative social-value tolerance")
    grid: tuple[float, ...] = option(DEFAULT_GRID, "acceleration grid [m/s²]")
    dt: float = option(
        DEFAULT_PARAMS.dt,
        f"decision step [s] of the closed loop; must divide T = {DEFAULT_PARAMS.horizon:g} s: a finer step than the "
        "env's separates the networks' error from the env's discretisation",
        type=positive_float,
    )
    decision_rule: str = option(
        DEFAULT_DECISION_RULE,
        "how the cars act: costate, clip(λ̂[v]/2) of the co-state networks (continuous actions); value, argmax over "
        "the grid of dt·f + V̂(x⁺) (the paper's)",
        choices=DECISION_RULES,
    )
    costate_models: str | None = option(None, "co-state network directory", shown="the shipped agents/costate_models")
    reward: str = option(
        "sampled",
        "how the closed loop and the replay are paid: sampled, the env's (the running reward at each step's "
        "start), or integrated (over each step)",
        choices=REWARD_MODES,
    )
    reference: int = option(
        2,
        "test x0 per θ pair (evenly spaced over the split) also played by the receding-horizon Nash reference, the "
        "certified equilibrium re-solved every step (about 15 s per x0 at 0.05 s); 0: none",
    )

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tolerance) and self.tolerance >= 0):
            raise ValueError(f"tolerance must be a finite number >= 0 (got {self.tolerance})")
        if not (isinstance(self.reference, int) and self.reference >= 0):
            raise ValueError(f"reference must be a whole number >= 0 (got {self.reference!r})")
        try:
            replace(DEFAULT_PARAMS, dt=self.dt)  # GameParams is the one judge of a decision step
        except ValueError as err:
            raise ValueError(f"dt: {err}") from None

    @property
    def params(self) -> GameParams:
        """The game constants of the closed loop: the defaults with this decision step."""
        return DEFAULT_PARAMS if self.dt == DEFAULT_PARAMS.dt else replace(DEFAULT_PARAMS, dt=self.dt)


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
    decision_rule: str = DEFAULT_DECISION_RULE,
    costate_models: str | Path | None = None,
) -> dict[str, ClosedLoopReport]:
    """Closed-loop argmax-Q play vs the BVP equilibria of the test split (the paper's Fig. 4e,f).

    Per θ pair: for every certified test x0, the relative social-value gap
    (v1 + v2 − (V1 + V2)) / |V1 + V2| against the equilibrium's values at t = 0, and whether the
    same car reaches the physical zone start R/2 − W/2 first (the manifest's ``first``; both by
    :func:`~intersection_env.game.first_to_zone`, the solver's rule). The cars decide every
    ``params.dt`` (a finer step than the env's separates the networks' error from the env's
    discretisation: the networks are continuous-time values). ``reward_mode`` is how the closed loop
    and the replay are paid: "sampled" (the env's default: the running reward at each step's start, times dt) or
    "integrated" (over each step).

    Beside it (``*_env``, ``replay_*``): the equilibrium's own controls replayed with the same step and
    rewards (:func:`~intersection_env.nash.replay_return`). Its gap to V1 + V2 is the discretisation
    floor: the env sums the collision term at the step starts only, and its sigmoid edges (~6 ms) are
    far shorter than 0.05 s, so even the exact equilibrium is paid a few per cent more or less.
    """
    return closed_loop_reports(
        data, models, thetas, params, tolerance, grid, (reward_mode,), decision_rule, costate_models
    )[reward_mode]


def closed_loop_reports(
    data: str | Path | None = None,
    models: str | Path | None = None,
    thetas: Iterable[Any] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
    tolerance: float = 0.05,
    grid: tuple[float, ...] = DEFAULT_GRID,
    reward_modes: tuple[str, ...] = ("sampled", "integrated"),
    decision_rule: str = DEFAULT_DECISION_RULE,
    costate_models: str | Path | None = None,
) -> dict[str, dict[str, ClosedLoopReport]]:
    """:func:`closed_loop_report` under each of ``reward_modes`` from one closed-loop run per θ pair:
    {reward mode: {θ pair: report}} (the engine pays every episode both ways). ``decision_rule`` "value" plays
    argmax Q on ``grid`` with the value networks of ``models``; "costate" plays clip(λ̂[v]/2) (continuous) with the
    co-state networks of ``costate_models`` (default the shipped ones)."""
    from agents.costate_net import load_costate_models
    from agents.decision import check_decision_rule
    from agents.value_net import load_value_models
    from intersection_env.game import check_reward_mode
    from training.dataset.format import load_manifest, load_split

    for mode in reward_modes:
        check_reward_mode(mode)
    data = default_data_dir() if data is None else data
    from agents.rollout import Scenario, run_scenarios

    thetas = theta_names(thetas)
    manifest = load_manifest(data, params)
    check_decision_rule(decision_rule)
    if decision_rule == "value":
        sets = {"value_set": load_value_models(thetas, models, params)}
    else:
        sets = {"costate_set": load_costate_models(thetas, costate_models, params)}
    out: dict[str, dict[str, ClosedLoopReport]] = {mode: {} for mode in reward_modes}
    for theta in thetas:
        test = load_split(data, theta, "test", params)
        th1, th2 = theta.split("_")
        scenarios = [Scenario(tuple(x0), theta=(th1, th2), empathy=("complete", "complete")) for x0 in test.x0]
        # the cars see exact states: this checks the networks, not the env's float32 observations
        batch = run_scenarios(
            scenarios, grid=grid, params=params, observation_dtype=np.float64, decision_rule=decision_rule, **sets
        )
        returns = {"sampled": batch.values, "integrated": batch.values_integrated}
        for mode, report in summarise_play(test, manifest, theta, batch.states, returns, params, tolerance).items():
            if mode in reward_modes:
                out[mode][theta] = report
    return out


def summarise_play(
    test: Any,
    manifest: dict[str, Any],
    theta: str,
    states: NDArray,
    returns: dict[str, NDArray],
    params: GameParams,
    tolerance: float,
) -> dict[str, ClosedLoopReport]:
    """{reward mode: report} of closed-loop play from the test split ``test`` of θ pair ``theta`` (its cases in
    ``manifest``): ``states`` (S, K+1, 4) on the decision grid, ``returns`` {mode: (S, 2)}."""
    first0 = test.case == np.arange(len(test.case_ids))[:, None]
    bvp_social = np.array([test.value[m][np.argmin(test.t[m])].sum() for m in first0], dtype=np.float64)
    th = theta_pair(theta)
    bvp_first = np.array([int(manifest["cases"][cid]["first"]) for cid in test.case_ids])
    times = np.arange(states.shape[1]) * params.dt
    cl_first = first_to_zone(times, states, params)
    # symmetric ties: both mirror equilibria are equally valid, see value_report
    tie = symmetric_tie(test.x0, th)
    out = {}
    for mode, ret in returns.items():
        replay_social = np.array([_replay_social(test, k, th, params, mode) for k in range(len(test.case_ids))])
        out[mode] = _closed_loop_summary(test, bvp_social, bvp_first, ret, replay_social, cl_first, tie, tolerance)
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


@dataclass(frozen=True)
class ReferenceSummary:
    """The receding-horizon Nash reference on a sample of one θ pair's test x0, beside the closed loop on the same x0.

    Gaps are relative to the BVP value, paid like the closed loop (same step, same reward mode); shares are fractions.
    """

    cases: list[str]
    within_tolerance: float
    same_first: float
    median_abs_gap: float
    rule_within_tolerance: float
    """The closed loop's share within the tolerance on the same x0."""
    rule_same_first: float
    rule_median_abs_gap: float
    n_fallbacks: int
    """Steps, over the sample, that applied a previous solution's control (a solve failed)."""
    seconds: float
    social_values: list[float] = field(default_factory=list)
    rel_gaps: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (the ``reference`` entry of a θ pair in ``--json``)."""
        return asdict(self)


def reference_summaries(
    report: dict[str, ClosedLoopReport],
    n: int,
    params: GameParams = DEFAULT_PARAMS,
    tolerance: float = 0.05,
    reward_mode: str = "sampled",
) -> dict[str, ReferenceSummary]:
    """The receding-horizon Nash reference (:func:`~intersection_env.nash.receding_nash_rollout`) on ``n`` evenly
    spaced cases of each θ pair's closed-loop ``report``, paid under ``reward_mode`` at ``params.dt``."""
    from intersection_env.nash import receding_nash_rollout

    out: dict[str, ReferenceSummary] = {}
    for theta, rep in report.items() if n > 0 else ():
        idx = np.unique(np.linspace(0, len(rep.cases) - 1, min(n, len(rep.cases))).round().astype(int))
        cases = [rep.cases[i] for i in idx]
        runs = [receding_nash_rollout(c.x0, theta, params) for c in cases]
        social = np.array([r.social_value if reward_mode == "sampled" else r.social_value_integrated for r in runs])
        bvp = np.array([c.bvp_social_value for c in cases])
        gap, rule_gap = (social - bvp) / np.abs(bvp), np.array([c.rel_gap for c in cases])
        out[theta] = ReferenceSummary(
            cases=[c.case for c in cases],
            within_tolerance=float((np.abs(gap) <= tolerance).mean()),
            same_first=float(np.mean([r.first == c.bvp_first for r, c in zip(runs, cases, strict=True)])),
            median_abs_gap=float(np.median(np.abs(gap))),
            rule_within_tolerance=float((np.abs(rule_gap) <= tolerance).mean()),
            rule_same_first=float(np.mean([c.closed_loop_first == c.bvp_first for c in cases])),
            rule_median_abs_gap=float(np.median(np.abs(rule_gap))),
            n_fallbacks=sum(r.n_fallbacks for r in runs),
            seconds=float(sum(r.seconds.sum() for r in runs)),
            social_values=[float(v) for v in social],
            rel_gaps=[float(g) for g in gap],
        )
    return out


def _cmd_closed_loop(args: argparse.Namespace) -> int:
    thetas = parse_thetas(args.theta)
    config = config_from_args(ClosedLoopConfig, args)
    try:
        report = closed_loop_report(
            config.data,
            config.models,
            thetas,
            config.params,
            tolerance=config.tolerance,
            grid=config.grid,
            reward_mode=config.reward,
            decision_rule=config.decision_rule,
            costate_models=config.costate_models,
        )
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from None
    ref = reference_summaries(report, config.reference, config.params, config.tolerance, config.reward)
    if args.json:
        print(
            strict_json({k: r.to_dict() | ({"reference": ref[k].to_dict()} if ref else {}) for k, r in report.items()})
        )
        return 0
    tol = 100 * config.tolerance
    values = config.grid
    grid = ",".join(f"{g:g}" for g in values)
    if len(values) > 8:
        grid = f"{len(values)} values {min(values):g}…{max(values):g}"
    dt = config.dt
    how = f"argmax Q on the grid {grid}" if config.decision_rule == "value" else "clip(λ̂[v]/2) of the co-state nets"
    print(
        f"Closed loop (both cars {how} every {dt:g} s, true θ, {config.reward} rewards; rule "
        f"{config.decision_rule}) vs BVP equilibria, test split of {config.data}"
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
    if ref:
        n = max(len(r.cases) for r in ref.values())
        print(
            f"receding Nash reference (equilibrium re-solved every {dt:g} s, first control held) on {n} test x0 per "
            f"θ pair | rule {config.decision_rule} on the same x0\n"
            f"{'theta':7s} {'same first':>10s} {f'|gap|<={tol:g}%':>11s} "
            f"{'median':>7s} {'fallbacks':>9s} | {'same first':>10s} {f'|gap|<={tol:g}%':>11s} {'median':>7s}"
        )
        for theta, r in ref.items():
            print(
                f"{theta:7s} {100 * r.same_first:9.1f}% {100 * r.within_tolerance:10.1f}% "
                f"{100 * r.median_abs_gap:6.2f}% {r.n_fallbacks:9d} | {100 * r.rule_same_first:9.1f}% "
                f"{100 * r.rule_within_tolerance:10.1f}% {100 * r.rule_median_abs_gap:6.2f}%"
            )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``closed-loop``: the :class:`ClosedLoopConfig` flags, ``--theta T [T ...]`` and ``--json``."""
    p = subparsers.add_parser(
        "closed-loop", help="complete-information play under a decision rule vs the BVP equilibria"
    )
    add_theta_argument(p)
    add_config_arguments(p, ClosedLoopConfig)
    p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair (NaN as null)")
    p.set_defaults(func=_cmd_closed_loop)
