"""How accurate the value networks are: ``python -m training value-report``.

Value relative MAE and gradient relative errors on the test split (pooled over both cars and all trajectory
points), with the paper's numbers beside them, and the accuracy where the agents look (the visited-state test
sets); one :class:`ValueReport` per θ pair.

Importing this module does not import torch (the networks are loaded inside the functions).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from intersection_env.game import symmetric_tie
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, paper_theta_pair, theta_pair
from training.cli import add_config_arguments, add_theta_argument, config_from_args, option, parse_thetas
from training.dataset.format import default_data_dir, shipped_data_root
from training.errors import CLIError
from training.io import strict_json

__all__ = [
    "PAPER_NUMBERS",
    "SHIPPED_VISITED",
    "TARGETS",
    "VISITED_TARGETS",
    "ModelSources",
    "ValueReport",
    "ValueReportConfig",
    "accuracy",
    "default_visited_dirs",
    "meets_visited_targets",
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
"""The project's accuracy targets on the test split, per θ pair."""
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


def theta_names(values: Iterable[Any] | None) -> tuple[str, ...]:
    """θ-pair names from any spellings :func:`~intersection_env.params.parse_theta_pair` accepts (None: all four).

    Duplicates are dropped (first occurrence kept); a bad spelling is a ``ValueError`` saying what is accepted.
    """
    if values is None:
        return THETA_PAIRS
    return tuple(dict.fromkeys(paper_theta_pair(v)[0] for v in values))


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
    they differ from the co-states λ where the cars interact: the other car's plan reacts to the state); None
    without gradient files."""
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


@dataclass(frozen=True)
class ModelSources:
    """Where ``value-report`` and ``closed-loop`` read the data set and the networks (their shared flags)."""

    data: str = option(str(default_data_dir()), "Nash data-set directory", shown="the shipped data/nash")
    models: str | None = option(None, "model directory", shown="the shipped agents/models")


@dataclass(frozen=True)
class ValueReportConfig(ModelSources):
    """The settings of ``python -m training value-report`` (its flags, besides ``--theta`` and ``--json``)."""

    visited: tuple[str, ...] | None = option(
        None,
        "visited-state test set(s), pooled",
        metavar="DIR",
        shown="the shipped data/visited, data/visited_costate_nets and data/visited_gradient_nets",
    )
    costate_models: str | None = option(
        None, "co-state network directory (the second table)", shown="the shipped agents/costate_models"
    )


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


def _by_set(m: dict[str, Any]) -> str:
    """The per-set Q agreement of a pooled visited-state report, e.g. "  93.3 % (30) / 97.6 % (85)"."""
    if "n_q_triples_by_set" not in m:
        return ""
    agree, n = m["visited_q_agreement_by_set"], m["n_q_triples_by_set"]
    return "  " + " / ".join(f"{100 * agree[k]:.1f}% ({n[k]})" for k in n)


# ------------------------------------------------------------------------ command line
def _cmd_value_report(args: argparse.Namespace) -> int:
    thetas = parse_thetas(args.theta)
    config = config_from_args(ValueReportConfig, args)
    from training.value_nets.costate import costate_report

    try:
        report = value_report(config.data, config.models, thetas, visited=config.visited)
        dirs = default_visited_dirs() if config.visited is None else [Path(v) for v in config.visited]
        costates = costate_report(config.data, config.costate_models, thetas, dirs)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        keys = ("value_rel_mae", "costate_rel_err", "gradient_rel_err", "gradient_costate_gap")
        table = {k: {m: getattr(r, m) for m in keys} | (r.visited or {}) for k, r in report.items()}
        for k, row in costates.items():
            table[k]["costate_nets"] = row
        print(strict_json(table))
        return 0
    print(f"Value-network accuracy on the test split of {config.data} (pooled over both cars and all points)")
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
        print(f"Where the agents look (visited-state test set{pooled}): certified equilibria at")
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
    _print_costates(costates)
    return 0


def _print_costates(costates: dict[str, dict[str, Any]]) -> None:
    """The co-state networks' table of ``value-report``."""
    from training.value_nets.costate import CONTROL_TOLERANCE, COSTATE_TARGETS

    print()
    print(
        "Co-state networks (the costate rule's λ̂1[v1], λ̂2[v2]): relative error Σ|λ̂ − λ| / Σ|λ| and the share of "
        f"(state, car) pairs whose action clip(λ̂/2) is within {CONTROL_TOLERANCE:g} m/s² of the equilibrium's"
    )
    print(
        f"{'theta':7s} {'test points':>11s} {'rel err':>8s} {'(no ties)':>9s} {'action ok':>9s} | {'visited':>7s} "
        f"{'rel err':>8s} {'(no ties)':>9s} {'action ok':>9s} {'(no ties)':>9s} {'action MAE':>10s}  target"
    )
    for theta, r in costates.items():
        vis = (
            f"{r['visited_n']:7d} {100 * r['visited_rel_err']:7.2f}% {100 * r['visited_excl_ties_rel_err']:8.2f}% "
            f"{100 * r['visited_control_share']:8.1f}% {100 * r['visited_excl_ties_control_share']:8.1f}% "
            f"{r['visited_control_mae']:10.3f}"
            if "visited_n" in r
            else f"{'-':>7s}"
        )
        print(
            f"{theta:7s} {r['test_n']:11d} {100 * r['test_rel_err']:7.2f}% {100 * r['test_excl_ties_rel_err']:8.2f}% "
            f"{100 * r['test_control_share']:8.1f}% | {vis}  {'met   ' if r['meets_targets'] else 'MISSED'}"
        )
    print(
        f"targets: test <= {100 * COSTATE_TARGETS['test_rel_err']:.0f} %, visited (pooled) <= "
        f"{100 * COSTATE_TARGETS['visited_rel_err']:.0f} %, action within {CONTROL_TOLERANCE:g} m/s² at >= "
        f"{100 * COSTATE_TARGETS['visited_control_share']:.0f} % of visited (state, car) pairs, ties included"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``value-report``: the :class:`ValueReportConfig` flags, ``--theta T [T ...]`` and ``--json``."""
    p = subparsers.add_parser("value-report", help="value / co-state errors of the value networks on the test split")
    add_theta_argument(p)
    add_config_arguments(p, ValueReportConfig)
    p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair")
    p.set_defaults(func=_cmd_value_report)
