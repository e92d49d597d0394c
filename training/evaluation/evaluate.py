"""``python -m training evaluate``: the paper's evaluation, with every episode kept.

``python -m training evaluate [--out DIR] [--quick] [--decision-rule costate|value|both]`` runs the harness's
``paper`` preset under each decision rule (``both``, the default: the co-state rule into ``--out``, the paper's
argmax-Q rule into ``<out>/value``, one worker process each); each run is the ``paper`` preset
(:data:`training.evaluation.config.PRESETS`; ``--quick``: ``paper_small``): every scenario s = (x0, p0, θ*,
empathy pair) of the interaction space — x0 on {15, …, 20}² m at 18 m/s, both priors, θ* a_a and na_na,
every empathy setting — in one batch of the engine (:mod:`training.evaluation.engine`), and writes one
directory that describes exactly this run (:class:`training.evaluation.store.OutputDir`):

- ``episodes.csv``: one row per episode (values under the true θ*, social value in both reward modes, physical
  collision, closest approach, each car's fraction of steps with the right estimate of the other's θ, who
  reached the crossing first by :func:`intersection_env.game.first_to_zone`);
- ``trajectories.npz``: states, actions, beliefs and estimates of every step, for re-plotting;
- ``summary.json``: H1 / H2 per reward mode as paired comparisons over x0 with their verdicts
  (:func:`training.evaluation.analysis.summarise`), every setting against (ne, ne), per-setting means;
- the pictures (:mod:`training.evaluation.figures`) and ``report.md`` (:mod:`training.evaluation.report`);
- ``config.json``: the :class:`EvalConfig` of the run and the list of files it wrote.

The verdicts are the study's (:mod:`training.evaluation.analysis`): H1 holds only when the mean paired
difference (e, e) − (ne, ne) is positive with its bootstrap 95 % interval above 0 and its Holm-adjusted
Wilcoxon p below 0.05 (Holm over the H1 / H2 tests of both reward modes); H2 holds unless there is such a
loss. The x0 where (e, e) wins are counts. Ties: two social values within ``tie_tolerance`` (absolute).

Rerunning into the same ``--out`` removes the files the previous run listed and this run did not write (e.g.
the pictures after ``--no-plots``); a non-empty directory that no evaluation wrote is refused unless
``--force`` (and then nothing in it is removed); a file or an unwritable directory is refused before any work.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from agents.rollout import RolloutBatch
from intersection_env.game import first_to_zone
from training import cli
from training.errors import CLIError
from training.evaluation import engine
from training.evaluation.analysis import summarise
from training.evaluation.config import EvalConfig, add_run_flags, build_scenarios, rule_runs
from training.evaluation.stats import paired_comparison
from training.evaluation.store import EPISODE_FILES, EVALUATE, EvalResult, OutputDir, previous_run_files
from training.pool import LocalPool, run_pool

__all__ = [
    "EvalConfig",
    "EvalResult",
    "build_scenarios",
    "config_from_args",
    "episode_rows",
    "evaluate",
    "load_models",
    "paired_comparison",
    "register",
    "summarise",
]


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


def load_models(config: EvalConfig) -> Any:
    """The value networks of ``config`` (its directory ``models``, else the shipped set of its seed)."""
    return engine.load_networks(config.seeds[0], config.models)


def evaluate(
    config: EvalConfig,
    out: str | Path | None = "results",
    value_set: Any = None,
    progress: bool = True,
    force: bool = False,
    costate_set: Any = None,
) -> EvalResult:
    """Run the sweep of ``config``; write the outputs into ``out`` unless it is None.

    ``config`` has one network set and one initial speed (episodes are rows per (d1, d2)). ``value_set`` (rule
    "value") or ``costate_set`` (rule "costate") defaults to the networks of ``config``. ``out`` is checked before
    any work (a file, or a non-empty directory no evaluation wrote without ``force``, is refused; an unwritable one
    too) and locked for the run; the files of the previous run there that this run did not write are removed
    (``result.removed``).
    """
    if len(config.seeds) != 1 or len(config.speeds) != 1 or config.h3_dts or config.closed_loop_dts:
        raise ValueError(
            "evaluate runs one network seed at one initial speed and one ΔT (got seeds "
            f"{list(config.seeds)}, speeds {list(config.speeds)}, h3_dts {list(config.h3_dts)}, closed_loop_dts "
            f"{list(config.closed_loop_dts)}); the study runs the others"
        )
    t0 = time.perf_counter()
    directory = OutputDir(out, EVALUATE, force) if out is not None else None
    nets = value_set if config.decision_rule == "value" else costate_set
    if nets is None:
        nets = engine.rule_networks(config, config.seeds[0])
    if config.decision_rule == "value":
        value_set = nets
    t_load = time.perf_counter()
    with directory or contextlib.nullcontext():
        outcomes = engine.run(replace(config, workers=1), networks=nets, keep_batch=True, bar=progress)
        batch = outcomes.batches[(config.seeds[0], config.dt)]
        rows = episode_rows(batch, build_scenarios(config)[1])
        result = EvalResult(config, batch, rows, summarise(rows, config))
        result.seconds = {"load_models": t_load - t0, "sweep": time.perf_counter() - t_load}
        result.seconds["episodes"] = float(len(rows))
        if directory is not None:
            _write(result, directory, value_set, t0)
    return result


def _write(result: EvalResult, directory: OutputDir, value_set: Any, t0: float) -> None:
    """Every file of an evaluation into ``directory``: episodes, pictures and report, summary, config.json last."""
    from training.evaluation import figures as plots
    from training.evaluation import report

    plots_on = result.config.plots
    planned = [*EPISODE_FILES, *((*plots.FIGURE_FILES, report.REPORT_FILE) if plots_on else ())]
    directory.begin(planned, result.meta())
    result.write_episodes(directory)
    if plots_on:
        t_plot = time.perf_counter()
        figures = plots.evaluation_figures(result, directory.out, value_set=value_set)
        directory.wrote(Path(f).name for f in figures.values())
        result.seconds["plots"] = time.perf_counter() - t_plot
        directory.write(report.REPORT_FILE, report.evaluation_report(result, figures))
    result.seconds["total"] = time.perf_counter() - t0
    result.write_summary(directory)
    result.files = directory.finish(result.meta())
    result.removed = directory.removed


# ----------------------------------------------------------------------------- the command line
_FLAGS = (
    "thetas",
    "priors",
    "empathy",
    "hypotheses",
    "d_values",
    "action_grid",
    "epsilon",
    "models",
    "costate_models",
    "plots",
)
"""The :class:`EvalConfig` fields that are ``evaluate``'s flags (generated from the fields, :mod:`training.cli`)."""


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of the command line's flags; bad values are a one-line CLIError naming the flag."""
    extra: dict[str, Any] = {}
    if args.seed is not None:
        if args.models is not None:
            raise CLIError("--seed and --models both name the value networks; give one of them")
        from agents.value_net import seed_model_dir

        try:
            seed_model_dir(args.seed)
        except (ValueError, FileNotFoundError) as err:
            raise CLIError(f"--seed: {err}") from None
        extra["seeds"] = (args.seed,)
    base = EvalConfig.preset("paper_small" if args.quick else "paper")
    return cli.config_from_args(EvalConfig, args, base=base, **extra)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    runs = rule_runs(args.decision_rule, args.out)
    tasks = [
        (replace(config, decision_rule=rule), out, args.force, not args.no_progress and k == len(runs) - 1)
        for k, (rule, out) in enumerate(runs)
    ]
    for task in tasks:
        try:
            previous_run_files(task[1], args.force, EVALUATE)
        except (OSError, ValueError) as err:
            raise CLIError(str(err)) from None
    # both rules at once: one in a worker, started now so that its imports overlap the checks below, one here
    both = len(tasks) > 1 and (os.cpu_count() or 1) > 1
    with LocalPool(1, torch_threads=True, warm=_warm) if both else contextlib.nullcontext() as pool:
        for task in tasks:  # every run's networks are checked before any work
            try:
                engine.rule_networks(task[0], config.seeds[0])
            except (OSError, ValueError) as err:
                raise CLIError(str(err)) from None
        if len(runs) > 1:
            # the outer directory is claimed first so that the nested one (<out>/value) cannot make it look like a
            # directory no evaluation wrote
            with OutputDir(runs[0][1], EVALUATE, args.force) as outer:
                outer.begin([], {"decision_rule": runs[0][0]})
        lines: dict[int, list[str]] = {}
        try:
            # the last task runs here (with the progress bar): the value rule's, the longer one, since this process
            # has its imports done before the worker has; the co-state run goes to the worker
            todo = list(enumerate(tasks))
            run_pool(_rule_task, todo, 2 if pool else 1, lines.__setitem__, here=True, pool=pool)
        except ValueError as err:
            raise CLIError(str(err)) from None
    for k in sorted(lines):
        if len(runs) > 1:
            print(f"=== decision rule {runs[k][0]!r} ===")
        print("\n".join(lines[k]))
    return 0


def _warm() -> None:
    """A worker's start-up before its task: the modules an evaluation imports (torch by the pool's initializer)."""
    import matplotlib.pyplot  # noqa: F401

    from training.evaluation import figures  # noqa: F401


def _rule_task(task: tuple[int, tuple[EvalConfig, Path, bool, bool]]) -> tuple[int, list[str]]:
    """(index, printed lines) of one decision rule's evaluation (module level: the pool's workers import it)."""
    from training.evaluation.report import evaluation_summary

    k, (config, out, force, progress) = task
    result = evaluate(config, out=out, progress=progress, force=force)
    lines = [*evaluation_summary(result), f"wrote {out}/ ({', '.join(result.files)})"]
    if result.removed:
        lines.append(f"removed the previous run's {', '.join(result.removed)}")
    return k, lines


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` subcommand."""
    p = subparsers.add_parser(
        "evaluate",
        help="the paper's evaluation: sweep the interaction space, test H1/H2, write tables, report and pictures",
        description=__doc__.split("\n\n")[0],
    )
    add_run_flags(p, "results", "evaluation", "a small interaction space (smoke test, a few seconds)")
    cli.add_config_arguments(
        p,
        EvalConfig,
        only=_FLAGS,
        shown={"empathy": "all; --quick: e_e ne_ne complete", "d_values": "15 16 ... 20; --quick: 15 17.5 20"},
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        metavar="K",
        help="the shipped network set of this training seed (default: 0, the default set)",
    )
    p.set_defaults(func=_cmd_evaluate)
