"""``python -m training study``: the paper's hypotheses made firm over a dense interaction space.

``python -m training study [--quick] [--out DIR]`` runs the harness's ``dense`` preset
(:data:`training.evaluation.config.PRESETS`; ``--quick``: ``quick``) through the engine
(:mod:`training.evaluation.engine`, two worker processes that die with this one), for every shipped network
seed:

1. **H1 / H2** over the dense x0 grid (d1, d2 on [15, 20] in 0.25 m steps, both cars at each of 16, 18 and
   20 m/s), both priors, θ* a_a and na_na, (e, e) and (ne, ne), at the env's 0.05 s step: every comparison
   (e, e) − (ne, ne) paired over x0, per seed and pooled (the per-x0 mean over seeds), under both reward modes
   (integrated: the headline);
2. **H3**, the paper's dropped hypothesis: the decision / belief-update interval ΔT ∈ {0.01, 0.25, 1} s (plus
   the 0.05 s of item 1) in the two wrong-belief settings; "Δv̄_ΔT grows with ΔT" is tested on adjacent ΔT
   pairs, paired over x0;
3. **Policies**: each car's share of steps with the correct estimate of the other's θ (= the correct policy),
   split by leader / trailer (:func:`intersection_env.game.first_to_zone`), per setting;
4. **Closed loop** (:func:`training.value_nets.closed_loop.closed_loop_reports`): complete information, the run's
   decision rule (argmax Q on a 0.1 m/s² grid for ``value``), at 0.01 s and at 0.05 s, both reward modes.

With ``--decision-rule both`` (the default) the study runs twice: the co-state rule into ``--out``, the paper's
argmax-Q rule into ``<out>/value``.

Items 1-2 are one family of tests under the harness's one verdict rule (:mod:`training.evaluation.analysis`).
The directory (``report.md``, ``study.json``, the pictures, ``config.json`` last) is written by the harness's
one writer (:class:`training.evaluation.store.OutputDir`), which locks it for the run and refuses a foreign or
unwritable one before any work.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from intersection_env.params import DEFAULT_PARAMS
from training import cli
from training.errors import CLIError
from training.evaluation import engine
from training.evaluation.analysis import analyse
from training.evaluation.config import EvalConfig, add_run_flags, rule_runs
from training.evaluation.store import STUDY, OutputDir, network_hashes, versions
from training.io import strict_json

__all__ = ["register", "study", "write_study"]

STUDY_JSON = "study.json"


def _show(res: dict[str, Any]) -> None:
    what = res.get("settings") or res["rows"][0]["theta"]
    print(f"  {res['kind']:11s} seed {res['seed']} ΔT {res['dt']:g} s {what}: {res['seconds']:.1f} s", flush=True)


def study(
    config: EvalConfig, out: str | Path | None = "results/study", force: bool = False, progress: bool = True
) -> tuple[dict[str, Any], dict[str, float]]:
    """Run the study of ``config``; write it into ``out`` (checked and locked before any work) unless None.

    Returns (the analysis, as in ``study.json``; timings [s])."""
    t0 = time.perf_counter()
    directory = OutputDir(out, STUDY, force) if out is not None else None
    with directory or contextlib.nullcontext():
        outcomes = engine.run(config, on_result=_show if progress else None)
        t1 = time.perf_counter()
        result = analyse(outcomes.data, config)
        result["closed_loop"] = outcomes.closed_loop
        timing = {**outcomes.timing, "analysis": time.perf_counter() - t1}
        if directory is not None:
            t3 = time.perf_counter()
            write_study(directory, config, result, timing, t0)
            timing["write"] = time.perf_counter() - t3
    timing["total"] = time.perf_counter() - t0
    return result, timing


def write_study(
    directory: OutputDir, config: EvalConfig, result: dict[str, Any], timing: dict[str, float], t0: float
) -> list[str]:
    """Write the pictures, study.json, report.md and (last) config.json into ``directory``; returns the files.

    The git state is read before anything is written, so a study writing into a tracked directory does not
    count its own new files as a dirty tree."""
    from training.evaluation import figures, report

    meta = {
        "config": config.to_dict(),
        "x0": {"n": len(config.x0()), "d_values": list(config.d_values), "speeds": list(config.speeds)},
        "game_params": DEFAULT_PARAMS.to_dict(),
        "versions": versions(),
        "networks_sha256": network_hashes(sorted({*config.seeds, *config.closed_loop_seeds})),
    }
    directory.begin([*figures.STUDY_FIGURE_FILES, STUDY_JSON, report.REPORT_FILE], meta)
    directory.wrote(p.name for p in figures.study_figures(result, config, directory.out).values())
    directory.write(STUDY_JSON, strict_json(result))
    timing = {**timing, "until_report": time.perf_counter() - t0}
    directory.write(report.REPORT_FILE, report.study_report(result, config, timing))
    return directory.finish({**meta, "seconds": {**timing, "total": time.perf_counter() - t0}})


_FLAGS = ("workers", "seeds", "hypotheses")
"""The :class:`EvalConfig` fields that are ``study``'s flags (generated from the fields, :mod:`training.cli`)."""


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The study's :class:`EvalConfig`: the ``dense`` preset (``--quick``: ``quick``) with the flags given."""
    return cli.config_from_args(EvalConfig, args, base=EvalConfig.preset("quick" if args.quick else "dense"))


def _cmd_study(args: argparse.Namespace) -> int:
    from training.evaluation.report import study_summary

    config = config_from_args(args)
    from agents.costate_net import costate_model_dir
    from agents.value_net import seed_model_dir

    runs = rule_runs(args.decision_rule, args.out)
    for s in config.seeds:
        for rule, _ in runs:
            try:
                (seed_model_dir if rule == "value" else costate_model_dir)(s)
            except (ValueError, FileNotFoundError) as err:
                raise CLIError(f"--seeds: {err}") from None
    for rule, out in runs:
        rule_config = replace(config, decision_rule=rule)
        try:
            result, timing = study(rule_config, out, args.force, progress=not args.no_progress)
        except ValueError as err:
            raise CLIError(str(err)) from None
        if len(runs) > 1:
            print(f"=== decision rule {rule!r} ===")
        print(study_summary(result, rule_config))
        print(f"study took {timing['total']:.1f} s (engine {timing['engine_wall']:.1f} s); wrote {out}/")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``study`` subcommand."""
    p = subparsers.add_parser(
        "study",
        help="H1/H2/H3, policy claims and closed loop over a dense space, per seed, with intervals and tests",
        description=__doc__.split("\n\n")[0],
    )
    add_run_flags(p, "results/study", "study", "a small study (smoke test, < 30 s)", "no per-run timing lines")
    shown = {"workers": "2", "seeds": "0 1 2; --quick: 0 1"}
    cli.add_config_arguments(p, EvalConfig, only=_FLAGS, shown=shown)
    p.set_defaults(func=_cmd_study)
