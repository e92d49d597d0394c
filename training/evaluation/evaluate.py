"""The paper's evaluation: roll the agents out over an interaction space and test H1/H2.

``python -m training evaluate [--out DIR] [--quick]`` is the project's main job. It builds
every scenario s = (x0, p0, θ*, empathy pair) of the interaction space (docs/evaluation.md
describes it), runs them all together with the batched engine
(:func:`agents.rollout.run_scenarios`) and writes one directory that describes exactly
this run (file formats in :mod:`training.evaluation.store`):

- ``episodes.csv``: one row per episode (values under the true θ*, social value, physical
  collision, closest approach, each car's fraction of steps with the right estimate of the
  other's θ, who reached the crossing first by :func:`intersection_env.game.first_to_zone`);
- ``trajectories.npz``: states, actions, beliefs and estimates of every step, for re-plotting;
- ``summary.json``: the hypotheses as paired comparisons over x0 (wins / losses / ties,
  mean difference, Wilcoxon signed-rank and sign-test p-values) per (θ*, prior);
- the pictures (:mod:`training.evaluation.figures`) and ``report.md`` (:mod:`training.evaluation.report`);
- ``config.json``: the :class:`EvalConfig` of the run and the list of files it wrote.

Rerunning into the same ``--out`` removes the files the previous run listed and this run
did not write (e.g. the pictures after ``--no-plots``); a non-empty directory that no run
wrote is refused unless ``--force`` (and then nothing in it is removed); a file is refused
before any work.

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
import math
import pickle
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from agents.hypotheses import EMPATHY_PAIRS, PRIOR_NAMES, empathy_pair
from agents.rollout import RolloutBatch, run_scenarios
from intersection_env.game import first_to_zone
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, THETA_PAIRS, parse_theta_pair
from training.errors import CLIError
from training.evaluation.store import (
    EvalConfig,
    EvalResult,
    build_scenarios,
    previous_run_files,
    remove_stale_files,
)

__all__ = [
    "EvalConfig",
    "EvalResult",
    "build_scenarios",
    "evaluate",
    "paired_comparison",
    "register",
    "summarise",
]

HYPOTHESIS_NEEDS = {
    "H1": "needs e_e and ne_ne with a wrong-belief prior: θ* a_a with prior na, or na_na with prior a",
    "H2": "needs e_e and ne_ne with a right-belief prior: θ* a_a with prior a, or na_na with prior na",
}
"""Why a hypothesis is "not tested" when the run's settings lack the comparison it rests on."""


def episode_rows(batch: RolloutBatch, labels: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One dict per episode with the columns of ``episodes.csv``."""
    t = np.arange(batch.states.shape[1]) * batch.params.dt
    first = first_to_zone(t, batch.states, batch.params)
    rows = []
    for s, label in enumerate(labels):
        rows.append(
            {
                **label,
                "value_1": float(batch.values[s, 0]),
                "value_2": float(batch.values[s, 1]),
                "social_value": float(batch.values[s].sum()),
                "value_1_integrated": float(batch.values_integrated[s, 0]),
                "value_2_integrated": float(batch.values_integrated[s, 1]),
                "social_value_integrated": float(batch.values_integrated[s].sum()),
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


REWARD_MODES: dict[str, str] = {"sampled": "social_value", "integrated": "social_value_integrated"}
"""The two social values of an episode by reward mode, and their ``episodes.csv`` column: "sampled" pays
dt·f(x_k, u_k) per step (the paper's simulation), "integrated" ∫ f over each step (the game's value)."""


def _social(
    rows: list[dict[str, Any]], theta: str, prior: str, empathy: str, column: str = "social_value"
) -> dict[tuple[float, float], float]:
    return {
        (r["d1"], r["d2"]): r[column]
        for r in rows
        if r["theta"] == theta and r["prior"] == prior and r["empathy"] == empathy
    }


def summarise(rows: list[dict[str, Any]], config: EvalConfig) -> dict[str, Any]:
    """H1/H2 verdicts, every paired comparison against (ne, ne), and per-setting means.

    ``hypotheses`` and ``comparisons`` compare the sampled social value (the paper's simulation);
    ``integrated`` holds the same two under integrated rewards (docs/game.md, reward modes).
    """
    hypotheses, comparisons = _hypotheses(rows, config, REWARD_MODES["sampled"])
    hyp_int, comp_int = _hypotheses(rows, config, REWARD_MODES["integrated"])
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
                        "mean_social_value_integrated": float(np.mean([r["social_value_integrated"] for r in sel])),
                        "collision_rate": float(np.mean([r["collision"] for r in sel])),
                        "mean_min_distance": float(np.mean([r["min_distance"] for r in sel])),
                        "mean_correct_1": float(np.mean([r["correct_1"] for r in sel])),
                        "mean_correct_2": float(np.mean([r["correct_2"] for r in sel])),
                    }
                )
    return {
        "hypotheses": hypotheses,
        "comparisons": comparisons,
        "settings": settings,
        "integrated": {"hypotheses": hyp_int, "comparisons": comp_int, "vs_sampled": _mode_gap(rows)},
    }


def _mode_gap(rows: list[dict[str, Any]]) -> dict[str, float]:
    """How far the sampled social value is from the integrated one over the episodes of a run."""
    sampled = np.array([r["social_value"] for r in rows])
    integrated = np.array([r["social_value_integrated"] for r in rows])
    gap = np.abs(sampled - integrated)
    return {
        "share_over_5_percent": float(np.mean(gap > 0.05 * np.abs(integrated))),
        "mean_abs_difference": float(gap.mean()),
        "max_abs_difference": float(gap.max()),
    }


def _hypotheses(
    rows: list[dict[str, Any]], config: EvalConfig, column: str
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """H1/H2 and every comparison against (ne, ne) on the social value in ``column``."""
    comparisons = []
    for theta in config.thetas:
        for prior in config.priors:
            base = _social(rows, theta, prior, "ne_ne", column)
            wrong = theta.split("_") != [prior, prior]
            for emp in config.empathy:
                if emp == "ne_ne" or not base:
                    continue
                other = _social(rows, theta, prior, emp, column)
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
        tested = bool(cases)
        hypotheses[name] = {
            "statement": (
                "belief wrong: (e,e) has a higher social value than (ne,ne) for some x0"
                if name == "H1"
                else "belief right: (e,e) is not significantly worse than (ne,ne)"
            ),
            "cases": cases,
            "tested": tested,
            "supported": all(c["supported"] for c in cases) if tested else None,
            **({} if tested else {"not_tested": HYPOTHESIS_NEEDS[name]}),
        }
    return hypotheses, comparisons


def load_models(directory: str | Path | None) -> Any:
    """The value networks of every θ pair in ``directory`` (None: the shipped ones).

    A missing directory, a directory without ``<pair>.pt`` for each of the four θ pairs, or a
    file that does not load is a ValueError naming the directory (the ``--models`` flag).
    """
    if directory is None:
        from agents.value_net import load_value_models

        return load_value_models()
    where = f"--models {directory}"
    path = Path(directory)
    if not path.is_dir():
        raise ValueError(f"{where}: not a directory (give a directory of value networks <pair>.pt)")
    missing = [f"{p}.pt" for p in THETA_PAIRS if not (path / f"{p}.pt").is_file()]
    if missing:
        raise ValueError(f"{where}: not a value-network directory, it lacks {', '.join(missing)}")
    from agents.value_net import load_value_models

    try:
        return load_value_models(directory=path)
    except (OSError, ValueError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{where}: the value networks do not load ({first_line})") from err


def evaluate(
    config: EvalConfig,
    out: str | Path | None = "results",
    value_set: Any = None,
    progress: bool = True,
    force: bool = False,
) -> EvalResult:
    """Run the sweep of ``config``; write the outputs into ``out`` unless it is None.

    ``value_set`` defaults to the networks in ``config.models`` (the shipped ones if None).
    ``out`` is checked before any work (:func:`training.evaluation.store.previous_run_files`: a file, or
    a non-empty directory no run wrote without ``force``, is refused); after writing, the files
    of the previous run there that this run did not write are removed (``result.removed``).
    """
    t0 = time.perf_counter()
    previous = previous_run_files(out, force) if out is not None else []
    if value_set is None:
        value_set = load_models(config.models)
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
        written: list[str] = []
        if config.plots:
            from training.evaluation import figures as plots
            from training.evaluation import report

            # until the run is complete, config.json lists every file it or the previous run may leave
            result.save(out, extra_files=[*previous, *plots.FIGURE_FILES, report.REPORT_FILE])
            t_plot = time.perf_counter()
            figures = plots.evaluation_figures(result, out, value_set=value_set)
            result.seconds["plots"] = time.perf_counter() - t_plot
            written = [Path(f).name for f in figures.values()]
            written.append(report.write_report(result, out, figures).name)
        result.seconds["total"] = time.perf_counter() - t0
        result.files = result.save(out, extra_files=written)
        result.removed = remove_stale_files(out, previous, result.files)
    return result


def _verdict(h: dict[str, Any]) -> str:
    if not h["tested"]:
        return f"not tested ({h['not_tested']})"
    return "supported" if h["supported"] else "NOT supported"


def _print_summary(result: EvalResult) -> None:
    s = result.seconds
    print(f"{len(result.rows)} episodes: sweep {s['sweep']:.1f} s (models {s['load_models']:.1f} s)")
    for mode, hyps in (
        ("sampled", result.summary["hypotheses"]),
        ("integrated", result.summary["integrated"]["hypotheses"]),
    ):
        print(f"social value with {mode} rewards ({'paper' if mode == 'sampled' else 'game value'}):")
        _print_hypotheses(hyps)
    gap = result.summary["integrated"]["vs_sampled"]
    print(
        f"sampled vs integrated social value: over 5 % apart in {gap['share_over_5_percent']:.0%} of episodes "
        f"(mean |diff| {gap['mean_abs_difference']:.1f}, max {gap['max_abs_difference']:.1f})"
    )


def _print_hypotheses(hyps: dict[str, Any]) -> None:
    for name, h in hyps.items():
        print(f"{name}: {h['statement']} -> {_verdict(h)}")
        for c in h["cases"]:
            print(
                f"  theta*={c['theta']:6s} prior={c['prior']:3s} wins/losses/ties {c['wins']}/{c['losses']}/{c['ties']}"
                f"  mean diff {c['mean_difference']:+.2f}  Wilcoxon p={c['wilcoxon_p']:.3g}"
            )


def _numbers(flag: str, values: Sequence[str]) -> tuple[float, ...]:
    out = []
    for v in values:
        try:
            x = float(v)
        except ValueError:
            raise CLIError(f"{flag} {v!r}: not a number") from None
        if not math.isfinite(x):
            raise CLIError(f"{flag} {v!r}: must be a finite number")
        out.append(x)
    return tuple(out)


def _names(flag: str, values: Sequence[str], parse: Any) -> tuple[str, ...]:
    out = []
    for v in values:
        try:
            out.append(parse(v))
        except ValueError as err:
            raise CLIError(f"{flag} {v!r}: {err}") from None
    return tuple(out)


def _theta_name(value: str) -> str:
    return parse_theta_pair(value)[0]


def _empathy_name(value: str) -> str:
    parts = value.split(",")
    name = empathy_pair(tuple(p.strip() for p in parts) if len(parts) == 2 else value)[0]
    if name not in EMPATHY_PAIRS:
        raise ValueError(f"empathy must be one of {list(EMPATHY_PAIRS)}; got {value!r}")
    return name


def _prior_name(value: str) -> str:
    if value not in PRIOR_NAMES:
        raise ValueError(f"accepted priors: {', '.join(PRIOR_NAMES)}")
    return value


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of the command line's flags; bad values are a one-line CLIError naming the flag."""
    models = args.models
    if args.seed is not None:
        if models is not None:
            raise CLIError("--seed and --models both name the value networks; give one of them")
        from agents.value_net import seed_model_dir

        try:
            models = None if args.seed == 0 else str(seed_model_dir(args.seed))
        except (ValueError, FileNotFoundError) as err:
            raise CLIError(f"--seed: {err}") from None
    kwargs: dict[str, Any] = {"models": models, "plots": not args.no_plots}
    if args.thetas:
        kwargs["thetas"] = _names("--theta", args.thetas, _theta_name)
    if args.priors:
        kwargs["priors"] = _names("--prior", args.priors, _prior_name)
    if args.empathy:
        kwargs["empathy"] = _names("--empathy", args.empathy, _empathy_name)
    if args.d_values:
        kwargs["d_values"] = _numbers("--d-values", args.d_values)
    if args.grid:
        kwargs["action_grid"] = _numbers("--grid", args.grid)
    if args.epsilon is not None:
        kwargs["epsilon"] = _numbers("--epsilon", [args.epsilon])[0]
    flags = {"thetas": "--theta", "priors": "--prior", "empathy": "--empathy", "d_values": "--d-values"}
    flags.update({"action_grid": "--grid", "action grid": "--grid", "epsilon": "--epsilon"})
    try:
        return EvalConfig.quick(**kwargs) if args.quick else EvalConfig(**kwargs)
    except ValueError as err:
        flag = next((f for key, f in flags.items() if str(err).startswith(key)), "evaluate")
        raise CLIError(f"{flag}: {err}") from None


def _cmd_evaluate(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    previous_run_files(args.out, args.force)  # refuse a bad --out before loading anything
    value_set = load_models(config.models)
    result = evaluate(config, out=args.out, value_set=value_set, progress=not args.no_progress, force=args.force)
    _print_summary(result)
    print(f"wrote {args.out}/ ({', '.join(result.files)})")
    if result.removed:
        print(f"removed the previous run's {', '.join(result.removed)}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="the paper's evaluation: sweep the interaction space, test H1/H2, write tables, report and pictures",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--out", default="results", help="output directory (default: results)")
    p.add_argument(
        "--force", action="store_true", help="write into a non-empty directory no evaluation wrote (nothing removed)"
    )
    p.add_argument("--quick", action="store_true", help="a small interaction space (smoke test, a few seconds)")
    p.add_argument(
        "--theta",
        dest="thetas",
        nargs="+",
        metavar="THETA",
        help=f"true θ* pairs: names ({', '.join(THETA_PAIRS)}) or numbers such as 1,5 (default a_a na_na)",
    )
    p.add_argument(
        "--prior", dest="priors", nargs="+", metavar="PRIOR", help=f"common priors from {', '.join(PRIOR_NAMES)}"
    )
    p.add_argument(
        "--empathy",
        nargs="+",
        metavar="SETTING",
        help=f"empathy settings from {', '.join(EMPATHY_PAIRS)} or mode pairs such as e,ne (default all)",
    )
    p.add_argument("--d-values", nargs="+", metavar="D", help="initial positions [m] (default 15 16 ... 20)")
    p.add_argument(
        "--grid",
        nargs="+",
        metavar="U",
        help=f"acceleration grid [m/s²] in [{DEFAULT_PARAMS.u_min:g}, {DEFAULT_PARAMS.u_max:g}] "
        f"(default {' '.join(f'{u:g}' for u in DEFAULT_ACTION_GRID)})",
    )
    p.add_argument("--epsilon", metavar="EPS", help="belief mixing weight in [0, 1] (default 0.05)")
    p.add_argument("--models", help="directory of value networks <pair>.pt (default: the shipped ones)")
    p.add_argument(
        "--seed", type=int, default=None, help="the shipped network set of this training seed (0: the default set)"
    )
    p.add_argument("--no-plots", action="store_true", help="skip pictures and report.md")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_evaluate)
