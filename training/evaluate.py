"""The paper's evaluation: roll the agents out over an interaction space and test H1/H2.

``python -m training evaluate [--out DIR] [--quick]`` is the project's main job. It builds
every scenario s = (x0, p0, θ*, empathy pair) of the interaction space (SPEC §7), runs them
all together with the batched engine (:func:`training.rollout.run_scenarios`) and writes:

- ``episodes.csv``: one row per episode (values under the true θ*, social value, physical
  collision, closest approach, each car's fraction of steps with the right estimate of the
  other's θ, who passed first);
- ``trajectories.npz``: states, actions, beliefs and estimates of every step, for re-plotting;
- ``summary.json``: the hypotheses as paired comparisons over x0 (wins / losses / ties,
  mean difference, Wilcoxon signed-rank and sign-test p-values) per (θ*, prior);
- the pictures (:mod:`training.plots`) and ``report.md`` (:mod:`training.report`);
- ``config.json``: the :class:`EvalConfig` of the run.

Hypotheses (paper, Sec. IV-C), compared on the social value v1 + v2 for the same x0:

- H1: when the common belief is wrong (θ* = (a, a) believed na, or (na, na) believed a),
  (e, e) beats (ne, ne) for some x0 — "supported" when it wins at least once, with the
  paired tests telling whether the mean difference is significant;
- H2: when the belief is right, (e, e) does not do worse — "supported" when there is no
  significant loss (mean difference ≥ 0, or two-sided p ≥ 0.05).

Ties: two social values within ``tie_tolerance`` (absolute) are a tie. The paired tests
ignore ties (Wilcoxon ``zero_method="wilcox"``; sign test over wins vs losses).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from agents.q_values import DEFAULT_GRID
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams
from training.rollout import RolloutBatch, Scenario, run_scenarios

__all__ = [
    "EMPATHY_PAIRS",
    "EvalConfig",
    "EvalResult",
    "build_scenarios",
    "evaluate",
    "paired_comparison",
    "register",
    "summarise",
]

EMPATHY_PAIRS: dict[str, tuple[str, str]] = {
    "e_e": ("e", "e"),
    "ne_ne": ("ne", "ne"),
    "e_ne": ("e", "ne"),
    "ne_e": ("ne", "e"),
    "complete": ("complete", "complete"),
}
"""Empathy settings by name: estimation mode of (car 1, car 2)."""

PRIORS = ("na", "a")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run: the interaction space and the agents' settings."""

    d_values: tuple[float, ...] = (15.0, 16.0, 17.0, 18.0, 19.0, 20.0)
    """Initial positions [m]; x0 runs over d_values² with both speeds ``v0``."""
    v0: float = DEFAULT_PARAMS.v0
    """Initial speed of both cars [m/s]."""
    priors: tuple[str, ...] = PRIORS
    """Common priors p0: ``na`` (all believed non-aggressive) and/or ``a``."""
    thetas: tuple[str, ...] = ("a_a", "na_na")
    """True θ* pairs (car 1 first); ``a_na`` and ``na_a`` are available too."""
    empathy: tuple[str, ...] = ("e_e", "ne_ne", "e_ne", "ne_e", "complete")
    """Empathy settings (see :data:`EMPATHY_PAIRS`); ``e_e`` and ``ne_ne`` are needed for H1/H2."""
    lam: tuple[str, str] = ("ln", "ln")
    """True rationality λ* of the two cars."""
    action_grid: tuple[float, ...] = tuple(float(u) for u in DEFAULT_GRID)
    """Acceleration grid U_d of both cars [m/s²]."""
    epsilon: float = 0.05
    """Mixing weight ε of the belief update."""
    tie_tolerance: float = 1e-6
    """Two social values closer than this (absolute) are a tie."""
    models: str | None = None
    """Directory of value networks; None = the shipped ones."""
    plots: bool = True
    """Write the pictures and report.md."""

    def __post_init__(self) -> None:
        if not self.d_values or not all(math.isfinite(d) for d in self.d_values):
            raise ValueError(f"d_values must be a non-empty list of finite positions (got {self.d_values!r})")
        for name, chosen, accepted in (
            ("priors", self.priors, PRIORS),
            ("thetas", self.thetas, THETA_PAIRS),
            ("empathy", self.empathy, tuple(EMPATHY_PAIRS)),
        ):
            bad = [c for c in chosen if c not in accepted]
            if not chosen or bad:
                raise ValueError(f"{name} must be a non-empty subset of {accepted} (got {list(chosen)!r})")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1] (got {self.epsilon})")

    @classmethod
    def quick(cls, **overrides: Any) -> EvalConfig:
        """A small space for smoke tests: x0 on {15, 17.5, 20}², both priors, the paper's θ*, e_e / ne_ne."""
        base = {"d_values": (15.0, 17.5, 20.0), "empathy": ("e_e", "ne_ne", "complete")}
        base.update(overrides)
        return cls(**base)


@dataclass
class EvalResult:
    """Outputs of :func:`evaluate`."""

    config: EvalConfig
    batch: RolloutBatch
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    seconds: dict[str, float] = field(default_factory=dict)


def build_scenarios(config: EvalConfig) -> tuple[list[Scenario], list[dict[str, Any]]]:
    """All scenarios of the interaction space and a label dict for each (same order)."""
    scenarios, labels = [], []
    for theta in config.thetas:
        th1, th2 = theta.split("_")
        for prior in config.priors:
            for emp in config.empathy:
                for d1 in config.d_values:
                    for d2 in config.d_values:
                        scenarios.append(
                            Scenario(
                                x0=(d1, config.v0, d2, config.v0),
                                prior=prior,
                                theta=(th1, th2),
                                lam=config.lam,
                                empathy=EMPATHY_PAIRS[emp],
                            )
                        )
                        labels.append({"d1": d1, "d2": d2, "prior": prior, "theta": theta, "empathy": emp})
    return scenarios, labels


def first_to_pass(states: NDArray[np.float64], params: GameParams) -> NDArray[np.int64]:
    """Which car's front enters the physical zone first (1 or 2; 0 if neither does), states (S, K+1, 4)."""
    start = params.physical_zone[0]
    k_big = states.shape[1] + 1

    def entry_step(d: NDArray) -> NDArray:
        inside = d >= start
        return np.where(inside.any(axis=1), inside.argmax(axis=1), k_big)

    k1, k2 = entry_step(states[:, :, 0]), entry_step(states[:, :, 2])
    # equal entry steps: the one further in at that step counts as first
    tie_first = np.where(
        states[np.arange(len(k1)), np.minimum(k1, states.shape[1] - 1), 0]
        >= states[np.arange(len(k1)), np.minimum(k2, states.shape[1] - 1), 2],
        1,
        2,
    )
    out = np.where(k1 < k2, 1, np.where(k2 < k1, 2, tie_first))
    return np.where((k1 == k_big) & (k2 == k_big), 0, out)


def episode_rows(batch: RolloutBatch, labels: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One dict per episode with the columns of ``episodes.csv``."""
    first = first_to_pass(batch.states, batch.params)
    rows = []
    for s, label in enumerate(labels):
        rows.append(
            {
                **label,
                "value_1": float(batch.values[s, 0]),
                "value_2": float(batch.values[s, 1]),
                "social_value": float(batch.values[s].sum()),
                "collision": int(batch.collision[s]),
                "min_distance": float(batch.min_distance[s]),
                "correct_1": float(batch.correct[s, 0]),
                "correct_2": float(batch.correct[s, 1]),
                "first": int(first[s]),
            }
        )
    return rows


def paired_comparison(a: Sequence[float], b: Sequence[float], tie_tolerance: float = 1e-6) -> dict[str, Any]:
    """Paired comparison of a against b (same x0 at each position).

    Returns wins (a > b), losses, ties (|a − b| ≤ tolerance), the mean and median
    difference a − b, a two-sided Wilcoxon signed-rank p-value over the non-tied pairs and
    a two-sided sign-test p-value (binomial, wins vs losses). p-values are 1 when every
    pair is a tie.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_comparison needs two 1-D arrays of equal, non-zero length (got {a.shape}, {b.shape})")
    diff = a - b
    tie = np.abs(diff) <= tie_tolerance
    wins, losses = int(np.sum(~tie & (diff > 0))), int(np.sum(~tie & (diff < 0)))
    untied = diff[~tie]
    if untied.size:
        wilcoxon_p = float(stats.wilcoxon(untied, zero_method="wilcox", alternative="two-sided").pvalue)
        sign_p = float(stats.binomtest(wins, wins + losses, 0.5).pvalue)
    else:
        wilcoxon_p = sign_p = 1.0
    return {
        "n": int(a.size),
        "wins": wins,
        "losses": losses,
        "ties": int(tie.sum()),
        "mean_difference": float(diff.mean()),
        "median_difference": float(np.median(diff)),
        "wilcoxon_p": wilcoxon_p,
        "sign_test_p": sign_p,
    }


def _social(rows: list[dict[str, Any]], theta: str, prior: str, empathy: str) -> dict[tuple[float, float], float]:
    return {
        (r["d1"], r["d2"]): r["social_value"]
        for r in rows
        if r["theta"] == theta and r["prior"] == prior and r["empathy"] == empathy
    }


def summarise(rows: list[dict[str, Any]], config: EvalConfig) -> dict[str, Any]:
    """H1/H2 verdicts, every paired comparison against (ne, ne), and per-setting means."""
    comparisons = []
    for theta in config.thetas:
        for prior in config.priors:
            base = _social(rows, theta, prior, "ne_ne")
            wrong = theta.split("_") != [prior, prior]
            for emp in config.empathy:
                if emp == "ne_ne" or not base:
                    continue
                other = _social(rows, theta, prior, emp)
                keys = sorted(set(base) & set(other))
                comp = paired_comparison([other[k] for k in keys], [base[k] for k in keys], config.tie_tolerance)
                comparisons.append(
                    {
                        "theta": theta,
                        "prior": prior,
                        "belief": "wrong" if wrong else "right",
                        "compare": f"{emp} vs ne_ne",
                        **comp,
                    }
                )
    hypotheses: dict[str, Any] = {}
    for name, wanted in (("H1", "wrong"), ("H2", "right")):
        cases = []
        for c in comparisons:
            if c["compare"] != "e_e vs ne_ne" or c["belief"] != wanted:
                continue
            if c["theta"] not in ("a_a", "na_na"):
                continue  # the paper's hypotheses speak of same-type pairs
            if name == "H1":
                supported = c["wins"] > 0
                significant = c["mean_difference"] > 0 and c["wilcoxon_p"] < 0.05
            else:
                supported = not (c["mean_difference"] < 0 and c["wilcoxon_p"] < 0.05)
                significant = c["losses"] > 0 and c["mean_difference"] < 0 and c["wilcoxon_p"] < 0.05
            cases.append({**c, "supported": bool(supported), "significant": bool(significant)})
        hypotheses[name] = {
            "statement": (
                "belief wrong: (e,e) has a higher social value than (ne,ne) for some x0"
                if name == "H1"
                else "belief right: (e,e) is not significantly worse than (ne,ne)"
            ),
            "cases": cases,
            "supported": bool(cases) and all(c["supported"] for c in cases),
        }
    settings = []
    for theta in config.thetas:
        for prior in config.priors:
            for emp in config.empathy:
                sel = [r for r in rows if r["theta"] == theta and r["prior"] == prior and r["empathy"] == emp]
                if not sel:
                    continue
                settings.append(
                    {
                        "theta": theta,
                        "prior": prior,
                        "empathy": emp,
                        "episodes": len(sel),
                        "mean_social_value": float(np.mean([r["social_value"] for r in sel])),
                        "collision_rate": float(np.mean([r["collision"] for r in sel])),
                        "mean_min_distance": float(np.mean([r["min_distance"] for r in sel])),
                        "mean_correct_1": float(np.mean([r["correct_1"] for r in sel])),
                        "mean_correct_2": float(np.mean([r["correct_2"] for r in sel])),
                    }
                )
    return {"hypotheses": hypotheses, "comparisons": comparisons, "settings": settings}


CSV_COLUMNS = (
    "d1", "d2", "prior", "theta", "empathy", "value_1", "value_2", "social_value", "collision", "min_distance",
    "correct_1", "correct_2", "first",
)  # fmt: skip


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_outputs(result: EvalResult, out: Path) -> None:
    """Write episodes.csv, trajectories.npz, summary.json and config.json into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".episodes.csv.tmp"
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        writer.writeheader()
        writer.writerows(result.rows)
    tmp.replace(out / "episodes.csv")
    b = result.batch
    np.savez_compressed(
        out / "trajectories.npz",
        states=b.states,
        actions=b.actions,
        beliefs=b.beliefs.astype(np.float32),
        other_theta=b.other_theta.astype(np.int8),
        planning=b.planning.astype(np.int8),
        rewards=b.rewards,
        labels=np.array(
            [json.dumps({k: r[k] for k in ("d1", "d2", "prior", "theta", "empathy")}) for r in result.rows]
        ),
    )
    summary = {**result.summary, "seconds": result.seconds, "episodes": len(result.rows)}
    _write_text_atomic(out / "summary.json", json.dumps(summary, indent=1))
    config = {**asdict(result.config), "game_params": b.params.to_dict()}
    _write_text_atomic(out / "config.json", json.dumps(config, indent=1))


def evaluate(
    config: EvalConfig, out: str | Path | None = "results", value_set: Any = None, progress: bool = True
) -> EvalResult:
    """Run the sweep of ``config``; write the outputs into ``out`` unless it is None.

    ``value_set`` defaults to the networks in ``config.models`` (the shipped ones if None).
    """
    t0 = time.perf_counter()
    if value_set is None:
        from agents.value_net import load_value_models

        value_set = load_value_models(directory=config.models)
    t_load = time.perf_counter()
    scenarios, labels = build_scenarios(config)
    batch = run_scenarios(scenarios, value_set, grid=config.action_grid, epsilon=config.epsilon, progress=progress)
    t_run = time.perf_counter()
    rows = episode_rows(batch, labels)
    summary = summarise(rows, config)
    result = EvalResult(config, batch, rows, summary)
    result.seconds = {"load_models": t_load - t0, "sweep": t_run - t_load, "episodes": float(len(rows))}
    if out is not None:
        out = Path(out)
        write_outputs(result, out)
        if config.plots:
            from training import plots, report

            t_plot = time.perf_counter()
            figures = plots.evaluation_figures(result, out, value_set=value_set)
            result.seconds["plots"] = time.perf_counter() - t_plot
            report.write_report(result, out, figures)
        result.seconds["total"] = time.perf_counter() - t0
        write_outputs(result, out)  # again, with the final timings
    return result


def _print_summary(result: EvalResult) -> None:
    s = result.seconds
    print(f"{len(result.rows)} episodes: sweep {s['sweep']:.1f} s (models {s['load_models']:.1f} s)")
    for name, h in result.summary["hypotheses"].items():
        print(f"{name}: {h['statement']} -> {'supported' if h['supported'] else 'NOT supported'}")
        for c in h["cases"]:
            print(
                f"  theta*={c['theta']:6s} prior={c['prior']:3s} wins/losses/ties {c['wins']}/{c['losses']}/{c['ties']}"
                f"  mean diff {c['mean_difference']:+.2f}  Wilcoxon p={c['wilcoxon_p']:.3g}"
            )


def _cmd_evaluate(args: argparse.Namespace) -> int:
    kwargs: dict[str, Any] = {"models": args.models, "plots": not args.no_plots}
    for name in ("thetas", "priors", "empathy"):
        if getattr(args, name):
            kwargs[name] = tuple(getattr(args, name))
    if args.d_values:
        kwargs["d_values"] = tuple(args.d_values)
    if args.grid:
        kwargs["action_grid"] = tuple(args.grid)
    if args.epsilon is not None:
        kwargs["epsilon"] = args.epsilon
    try:
        config = EvalConfig.quick(**kwargs) if args.quick else EvalConfig(**kwargs)
    except ValueError as err:
        print(f"error: {err}")
        return 2
    result = evaluate(config, out=args.out, progress=not args.no_progress)
    _print_summary(result)
    print(f"wrote {args.out}/ (episodes.csv, summary.json, report.md, pictures)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="the paper's evaluation: sweep the interaction space, test H1/H2, write tables, report and pictures",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--out", default="results", help="output directory (default: results)")
    p.add_argument("--quick", action="store_true", help="a small interaction space (smoke test, a few seconds)")
    p.add_argument("--theta", dest="thetas", nargs="+", choices=THETA_PAIRS, help="true θ* pairs (default a_a na_na)")
    p.add_argument("--prior", dest="priors", nargs="+", choices=PRIORS, help="common priors (default na a)")
    p.add_argument("--empathy", nargs="+", choices=tuple(EMPATHY_PAIRS), help="empathy settings (default all)")
    p.add_argument("--d-values", nargs="+", type=float, help="initial positions [m] (default 15 16 ... 20)")
    p.add_argument("--grid", nargs="+", type=float, help="acceleration grid [m/s²] (default -5 0 3 7 10)")
    p.add_argument("--epsilon", type=float, help="belief mixing weight (default 0.05)")
    p.add_argument("--models", help="directory of value networks (default: the shipped ones)")
    p.add_argument("--no-plots", action="store_true", help="skip pictures and report.md")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)
