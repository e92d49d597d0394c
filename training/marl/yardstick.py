"""``python -m training marl-report``: learned policies measured against the certified equilibria.

Per θ pair, on the test split's initial states (training/dataset/format.py ``load_split(..., "test")``, the
certified equilibria of data/nash) without the symmetric ties (θ1 = θ2 and d1 = d2:
:func:`intersection_env.game.symmetric_tie`, where both mirror equilibria are equally valid):

- **reference**: the equilibrium's own controls replayed on the env's step and rewards
  (:func:`intersection_env.nash.replay_return`), i.e. what the env pays the equilibrium;
  complete information: θ is known to both cars;
- **rows**: the replay itself (its gaps are 0 by construction: the sanity row), the game-theoretic
  agents of :mod:`agents.policies` (complete-information, empathetic and non-empathetic pairs, by the
  batched engine :mod:`agents.rollout`), each learned policy on both cars, and cross play: the
  learned policy in one seat against an empathetic / non-empathetic car in the other, both ways.
  With the game-theoretic agents, "receding Nash": the exact reference car, the certified equilibrium
  re-solved from the current state every step (:func:`intersection_env.nash.receding_nash_rollout`),
  on a few evenly spaced x0 (its gaps are against the replay on those x0).

Columns (all over the x0 without ties):

- ``collisions``: share of episodes whose car bodies overlap at any step;
- ``same first``: share of x0 where the same car reaches the crossing first as in the equilibrium
  (:func:`intersection_env.game.first_to_zone` against the data set's ``first``);
- ``social gap``: (mean V_eq,1+2 − mean v_1+2) / mean |V_eq,1+2| — the share of the equilibrium's
  social value lost (negative: more than the equilibrium pays);
- ``car i``: (mean v_i − mean V_eq,i) / mean |V_eq,i| (negative: worse than at the equilibrium);
- ``BR gain i``: car i's open-loop best-response gain against the other car's realised trajectory,
  mean over x0 [reward]: with the other car's positions fixed, the certificate's best response
  (:func:`intersection_env.nash.best_response`, L-BFGS-B from the car's own controls, full brake,
  full throttle and coasting) on a fine grid, minus the car's own realised controls scored on the
  same grid (:func:`intersection_env.nash.grid_objective`). 0 for an equilibrium (up to the grid);
  positive: the car could have done that much better against what the other car actually did — a
  lower bound on the car's exploitability (a closed-loop deviation could gain more).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.decision import DECISION_RULES, check_decision_rule
from intersection_env.params import AGENTS, DEFAULT_PARAMS, THETA_PAIRS, GameParams, paper_theta_pair
from training.cli import add_config_arguments, add_theta_argument, config_from_args, option, parse_thetas
from training.errors import CLIError
from training.io import strict_json

__all__ = [
    "BR_ROWS",
    "ReportRow",
    "ThetaReport",
    "YardstickOptions",
    "br_gains",
    "equilibrium_reference",
    "format_report",
    "marl_report",
    "register",
    "row_metrics",
]

BR_SUBSTEPS = 5
"""Fine-grid steps per env step of the best-response search (δ = dt/5 = 10 ms by default)."""
BR_ROWS = ("none", "learned", "all")
"""Accepted values of ``marl_report(best_response=...)`` / ``--best-response``."""


@dataclass(frozen=True)
class YardstickOptions:
    """What :func:`marl_report` measures besides the θ pairs (its keyword arguments; flags of ``marl-report``)."""

    runs: tuple[str, ...] | None = option(
        None, "policy directories to measure (none: the policies shipped with the package)", metavar="DIR"
    )
    data: str | None = option(
        None, "Nash data-set directory (none: the certified equilibria shipped with the package)", metavar="DIR"
    )
    best_response: str = option(
        "learned",
        "rows with best-response gains (the slow part): none, learned (the replayed equilibrium and each learned "
        "policy on both cars) or all",
        choices=BR_ROWS,
    )
    baselines: bool = option(True, "rows of the game-theoretic agents (complete information, e-e, ne-ne)")
    decision_rules: tuple[str, ...] = option(
        DECISION_RULES[::-1],
        "decision rules of the game-theoretic rows: costate (clip(λ̂[v]/2), continuous) and/or value (the paper's "
        "argmax Q on its grid); the cross-play opponents use the first",
        choices=DECISION_RULES,
    )
    cross_play: bool = option(True, "rows of each learned policy against an empathetic / non-empathetic car")
    reference: int = option(
        2,
        "x0 (evenly spaced, ties left out) of the receding Nash row, shown with the game-theoretic agents: the "
        "certified equilibrium re-solved every step (about 15 s per x0); 0: no row",
    )

    def __post_init__(self) -> None:
        _check_reference(self.reference)


def _check_reference(n: Any) -> None:
    if not (isinstance(n, int) and not isinstance(n, bool) and n >= 0):
        raise ValueError(f"reference must be a whole number >= 0 (x0 of the receding Nash row); got {n!r}")


@dataclass(frozen=True)
class ReportRow:
    """One agent pairing against the equilibrium on the test x0 without ties (fractions, not per cent)."""

    name: str
    n: int
    collisions: float
    same_first: float
    social_gap: float
    car_rel: tuple[float, float]
    """(mean v_i − mean V_eq,i) / mean |V_eq,i| per car."""
    br_gain: tuple[float, float] | None = None
    """Mean open-loop best-response gain per car [reward] (None: not computed)."""
    br_gain_max: tuple[float, float] | None = None
    social_value: float = math.nan
    """Mean v1 + v2 over the x0."""
    median_abs_rel_gap: float = math.nan
    """Median over x0 of |v_1+2 − V_eq,1+2| / |V_eq,1+2|."""


@dataclass
class ThetaReport:
    """All rows of one θ pair."""

    theta: str
    n_cases: int
    n_ties: int
    equilibrium_social_value: float
    """Mean V_eq,1+2 of the replayed equilibria over the x0 without ties."""
    rows: list[ReportRow] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------ the reference
def equilibrium_reference(theta: str, data: str | Path | None = None, params: GameParams = DEFAULT_PARAMS) -> dict:
    """The test split's certified equilibria of ``theta``, replayed on the env's step.

    Returns x0 (K, 4), ``returns`` (K, 2) the env pays the replay, ``states`` (K, 61, 4),
    ``actions`` (K, 60, 2) the replay's step-held controls [m/s²], ``first`` (K,) the data set's
    first car (1/2), ``tie`` (K,) symmetric ties, ``bvp_values`` (K, 2).
    """
    from intersection_env.game import symmetric_tie
    from intersection_env.nash import replay_return
    from training.dataset.format import default_data_dir, load_manifest, load_split

    data = default_data_dir() if data is None else Path(data)
    name, th = paper_theta_pair(theta)
    manifest = load_manifest(data, params)
    test = load_split(data, name, "test", params)
    k = len(test.case_ids)
    returns, states, actions, bvp = np.empty((k, 2)), np.empty((k, params.n_steps + 1, 4)), [], np.empty((k, 2))
    for i in range(k):
        p = test.case_points(i)
        returns[i], states[i] = replay_return(p["t"], p["costate"], p["x"][0], th, params)
        bvp[i] = p["value"][0]
        # the replay's step-held controls (the step averages replay_return applies), recovered exactly from v
        actions.append(np.diff(states[i][:, 1::2], axis=0) / params.dt)
    return {
        "x0": test.x0.copy(),
        "returns": returns,
        "states": states,
        "actions": np.stack(actions),
        "first": np.array([int(manifest["cases"][cid]["first"]) for cid in test.case_ids]),
        "tie": symmetric_tie(test.x0, th),
        "bvp_values": bvp,
        "case_ids": test.case_ids,
    }


# ------------------------------------------------------------------ best responses
def br_gains(
    x0: NDArray,
    actions: NDArray,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    substeps: int = BR_SUBSTEPS,
) -> NDArray[np.float64]:
    """Each car's open-loop best-response gain against the other's realised controls, shape (K, 2) [reward].

    x0 (K, 4); actions (K, n_steps, 2) the applied accelerations held over each env step [m/s²].
    Both controls are held on a grid of ``substeps`` fine steps per env step (the positions are then
    exact); car i's best response to the other's fine-grid positions is searched by
    :func:`intersection_env.nash.best_response` from its own controls, u_min, u_max and 0.
    """
    from intersection_env.dynamics import car_trajectory
    from intersection_env.nash import best_response, grid_objective

    x0 = np.asarray(x0, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    n = params.n_steps * substeps
    fine = params.horizon / n
    out = np.zeros((len(x0), 2))
    for k in range(len(x0)):
        u = np.clip(np.repeat(actions[k], substeps, axis=0), params.u_min, params.u_max)  # (n, 2)
        pos = [car_trajectory(x0[k, 2 * i], x0[k, 2 * i + 1], u[:, i], fine)[0] for i in (0, 1)]
        for car in (0, 1):
            own = grid_objective(car, u[:, car], x0[k], pos[1 - car], theta, params, with_grad=False)[0]
            starts = {
                "own": u[:, car].copy(),
                "brake": np.full(n, params.u_min),
                "throttle": np.full(n, params.u_max),
                "coast": np.zeros(n),
            }
            best, _, _ = best_response(car, starts, x0[k], pos[1 - car], theta, params, maxiter=300)
            out[k, car] = max(best - own, 0.0)
    return out


# ------------------------------------------------------------------ metrics
def row_metrics(
    name: str,
    ref: dict,
    returns: NDArray,
    states: NDArray,
    actions: NDArray | None,
    theta: tuple[float, float],
    params: GameParams = DEFAULT_PARAMS,
    best_response: bool = True,
) -> ReportRow:
    """One row: returns (K, 2), states (K, 61, 4), actions (K, 60, 2) of an agent pairing on ``ref``'s x0."""
    from intersection_env.game import first_to_zone
    from intersection_env.rewards import physical_collision

    keep = ~ref["tie"]
    eq = ref["returns"][keep]
    ret = np.asarray(returns, dtype=np.float64)[keep]
    times = np.arange(params.n_steps + 1) * params.dt
    first = first_to_zone(times, np.asarray(states)[keep], params)
    eq_soc, soc = eq.sum(-1), ret.sum(-1)
    gains = gains_max = None
    if best_response and actions is not None:
        g = br_gains(ref["x0"][keep], np.asarray(actions)[keep], theta, params)
        gains, gains_max = tuple(float(v) for v in g.mean(0)), tuple(float(v) for v in g.max(0))
    return ReportRow(
        name=name,
        n=int(keep.sum()),
        collisions=float(physical_collision(np.asarray(states)[keep], params).any(axis=1).mean()),
        same_first=float((first == ref["first"][keep]).mean()),
        social_gap=float((eq_soc.mean() - soc.mean()) / abs(eq_soc.mean())),
        car_rel=tuple(float((ret[:, i].mean() - eq[:, i].mean()) / abs(eq[:, i].mean())) for i in (0, 1)),
        br_gain=gains,
        br_gain_max=gains_max,
        social_value=float(soc.mean()),
        median_abs_rel_gap=float(np.median(np.abs(soc - eq_soc) / np.abs(eq_soc))),
    )


def _receding_row(ref: dict, n: int, theta: tuple[float, float], params: GameParams, br: bool) -> ReportRow:
    """The "receding Nash" row on ``n`` evenly spaced x0 of ``ref`` without ties (its gaps against those x0)."""
    from intersection_env.nash import receding_nash_rollout

    keep = np.flatnonzero(~ref["tie"])
    idx = keep[np.unique(np.linspace(0, len(keep) - 1, min(n, len(keep))).round().astype(int))]
    sub = {key: np.asarray(v)[idx] for key, v in ref.items()}
    runs = [receding_nash_rollout(x, theta, params) for x in sub["x0"]]
    returns, states, actions = (np.stack([getattr(r, a) for r in runs]) for a in ("returns", "states", "actions"))
    return row_metrics(f"receding Nash ({len(idx)} x0)", sub, returns, states, actions, theta, params, br)


def _play(car_policies: Sequence[Any], x0: NDArray, theta: tuple[float, float], params: GameParams) -> dict:
    """Episodes of two policy objects (car 1, car 2) in the PettingZoo env from each x0: returns, states, actions."""
    import intersection_env

    env = intersection_env.parallel_env(theta=theta, params=params)
    k_steps = params.n_steps
    returns = np.zeros((len(x0), 2))
    states = np.empty((len(x0), k_steps + 1, 4))
    actions = np.empty((len(x0), k_steps, 2))
    for k, x in enumerate(np.asarray(x0, dtype=np.float64)):
        obs, _ = env.reset(options={"initial_state": tuple(x), "theta": theta})
        for p in car_policies:
            p.reset()
        states[k, 0] = x
        for s in range(k_steps):
            act = {a: p.act(obs[a]) for a, p in zip(AGENTS, car_policies, strict=True)}
            obs, rewards, _, _, infos = env.step(act)
            for i, a in enumerate(AGENTS):
                returns[k, i] += rewards[a]
                actions[k, s, i] = infos[a]["applied_action"]
            st = env.state()
            states[k, s + 1] = st[:4]
    return {"returns": returns, "states": states, "actions": actions}


def marl_report(
    runs: Iterable[str | Path] | None = None,
    thetas: Iterable[Any] = THETA_PAIRS,
    data: str | Path | None = None,
    params: GameParams = DEFAULT_PARAMS,
    best_response: str = "learned",
    baselines: bool = True,
    cross_play: bool = True,
    decision_rules: Sequence[str] = DECISION_RULES[::-1],
    reference: int = 2,
) -> dict[str, ThetaReport]:
    """The yardstick (module docstring) for the policies saved in ``runs`` (default: the shipped ones).

    ``best_response``: on which rows the best-response gains are computed (about 0.3 s per car and x0):
    ``"none"``, ``"learned"`` (the replayed equilibrium and each learned policy on both cars) or ``"all"``.
    ``runs`` given: every run must have been trained for one of ``thetas`` (``ValueError`` naming the run and
    its θ otherwise: a run asked for is never left out silently); the shipped ones are picked by ``thetas``.
    ``decision_rules``: the rules of the game-theoretic rows (each row's label names it); the cross-play opponents
    act by the first. ``reference``: x0 of the "receding Nash" row (with the baselines; 0: none).
    """
    _check_reference(reference)
    rules = tuple(check_decision_rule(r) for r in decision_rules)
    if not rules:
        raise ValueError(f"decision_rules must name at least one of {', '.join(DECISION_RULES)}")
    if best_response not in BR_ROWS:
        raise ValueError(f"unknown best_response {best_response!r}; accepted: {', '.join(BR_ROWS)}")
    br_main, br_all = best_response != "none", best_response == "all"
    from agents.marl_policy import MARLPolicy, shipped_policy_dirs
    from training.marl.train import evaluate_policy

    run_dirs = shipped_policy_dirs() if runs is None else [Path(r) for r in runs]
    policies = [(d.name, MARLPolicy.load(d, params=params)) for d in run_dirs]
    names = [paper_theta_pair(t)[0] for t in thetas]
    if runs is not None:
        for d, (_, policy) in zip(run_dirs, policies, strict=True):
            if policy.config.theta not in names:
                raise ValueError(
                    f"run {d} was trained for θ {policy.config.theta}, not for the θ asked for ({', '.join(names)}); "
                    f"add --theta {policy.config.theta} or leave the run out"
                )
    out: dict[str, ThetaReport] = {}
    for theta in names:
        th = paper_theta_pair(theta)[1]
        ref = equilibrium_reference(theta, data, params)
        keep = ~ref["tie"]
        rep = ThetaReport(theta, len(keep), int(ref["tie"].sum()), float(ref["returns"][keep].sum(-1).mean()))
        rep.rows.append(
            row_metrics(
                "equilibrium (replayed)", ref, ref["returns"], ref["states"], ref["actions"], th, params, br_main
            )
        )
        if baselines:
            from agents.rollout import Scenario, run_scenarios

            pairs = {
                "complete-information": ("complete", "complete"),
                "empathetic (e-e)": ("e", "e"),
                "non-empathetic (ne-ne)": ("ne", "ne"),
            }
            names_ = tuple(theta.split("_"))
            scen = [Scenario(tuple(x), theta=names_, empathy=emp) for emp in pairs.values() for x in ref["x0"]]
            k = len(ref["x0"])
            for rule in rules:
                batch = run_scenarios(scen, params=params, decision_rule=rule)
                for j, label in enumerate(pairs):
                    sl = slice(j * k, (j + 1) * k)
                    values, states, actions = batch.values[sl], batch.states[sl], batch.actions[sl]
                    tag = f"{label} [{rule}]"
                    rep.rows.append(row_metrics(tag, ref, values, states, actions, th, params, br_all))
            if reference and keep.any():
                rep.rows.append(_receding_row(ref, reference, th, params, br_all))
        for label, policy in policies:
            if policy.config.theta != theta:
                continue
            ev = evaluate_policy(policy, ref["x0"], params)
            rep.rows.append(row_metrics(label, ref, ev["returns"], ev["states"], ev["actions"], th, params, br_main))
            if cross_play:
                from agents.opponents import make_opponent

                th1, th2 = theta.split("_")
                own = (th1, th2)
                for kind in ("e", "ne"):
                    for seat in (0, 1):
                        learned = policy.for_agent(AGENTS[seat])
                        other = make_opponent(
                            kind, AGENTS[1 - seat], own[1 - seat], own[seat], params=params, decision_rule=rules[0]
                        )
                        pols = [learned, other] if seat == 0 else [other, learned]
                        tag = f"{label} vs {kind}" if seat == 0 else f"{kind} vs {label}"
                        res = _play(pols, ref["x0"], th, params)
                        rep.rows.append(
                            row_metrics(tag, ref, res["returns"], res["states"], res["actions"], th, params, br_all)
                        )
        out[theta] = rep
    return out


# ------------------------------------------------------------------ output
def format_report(report: dict[str, ThetaReport]) -> str:
    """A markdown table per θ pair (per cent, best-response gains in reward units)."""
    lines = []
    for theta, rep in report.items():
        lines.append(
            f"\n### {theta}: {rep.n_cases - rep.n_ties} test x0 without ties ({rep.n_ties} ties left out), "
            f"equilibrium mean social value {rep.equilibrium_social_value:.1f}\n"
        )
        lines.append(
            "| agents (car 1 vs car 2) | collisions | same first | social gap | car 1 | car 2 | BR gain 1 | BR gain 2 |"
        )
        lines.append("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        for r in rep.rows:
            br = ("—", "—") if r.br_gain is None else tuple(f"{g:.2f}" for g in r.br_gain)
            lines.append(
                f"| {r.name} | {100 * r.collisions:.1f} % | {100 * r.same_first:.1f} % | {100 * r.social_gap:+.1f} % "
                f"| {100 * r.car_rel[0]:+.1f} % | {100 * r.car_rel[1]:+.1f} % | {br[0]} | {br[1]} |"
            )
    return "\n".join(lines).lstrip("\n")


def _cmd(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(1)
    options = config_from_args(YardstickOptions, args)
    thetas = parse_thetas(args.theta)
    try:
        report = marl_report(thetas=thetas, **asdict(options))
    except (ValueError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None
    if args.json:
        print(strict_json({k: r.to_dict() for k, r in report.items()}))
    else:
        print(format_report(report))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``marl-report``: the θ pairs, the flags generated from :class:`YardstickOptions`, and ``--json``."""
    p = subparsers.add_parser(
        "marl-report",
        help="learned MARL policies against the certified equilibria (the yardstick)",
        description="Per θ pair, the learned policies, the game-theoretic agents and cross play measured against "
        "the certified equilibria of the test split: collisions, who goes first, value gaps, best-response gains.",
    )
    add_theta_argument(p, many=True)
    add_config_arguments(p, YardstickOptions)
    p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair instead of the tables")
    p.set_defaults(func=_cmd)
