"""Accuracy of the value networks at the states the agents visit, and the cost of building that test set.

    python benchmarks/visited_accuracy.py [--out results/visited_bench] [--n-states 12] [--n-x0 8] [--n-q 3]
                                          [--workers 1] [--models DIR] [--load] [--estimate-full]

Builds (or, with ``--load``, only reads) a visited-state test set (:mod:`training.dataset.visited`) in
``--out`` and prints, per θ pair, the visited-state value relative MAE, co-state relative error,
share of free-value violations, Q argmax agreement with exact Q and the random-x0 value relative
MAE of the networks in ``--models`` (default the shipped ones). Then the build time and the CPU time
per solve (full-horizon solves from x0 and shorter mid-episode ones separately). With
``--estimate-full`` it also counts the solves of the default set (``python -m training visited``)
and estimates its build time with 2 workers from the measured CPU times.

The defaults are a small set (minutes on one core); the full set is ``python -m training visited``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from agents.value_net import load_value_models
from intersection_env.params import DEFAULT_PARAMS
from training.dataset.visited import VisitedConfig, build_visited, query_states, solve_plan, visited_accuracy

COLUMNS = (
    ("visited_value_rel_mae", "V rel MAE", True),
    ("visited_costate_rel_err", "λ rel err", True),
    ("visited_free_value_violations", "V̂>V_free", True),
    ("visited_q_agreement", "Q agree", True),
    ("x0_value_rel_mae", "x0 V rel MAE", True),
    ("n_states", "states", False),
    ("n_q_triples", "Q triples", False),
    ("n_x0", "x0", False),
)


def _fmt(value: float, percent: bool) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return f"{100 * value:.1f} %" if percent else f"{value:d}"


def _solve_times(out: Path) -> dict[str, list[float]]:
    """CPU seconds of every cached solve, split into full-horizon (from x0) and mid-episode solves."""
    times: dict[str, list[float]] = {"full_horizon": [], "mid_episode": []}
    for path in sorted((out / "cache").glob("*.json")):
        rec = json.loads(path.read_text())
        if "steps" not in rec or rec["steps"] == 0:
            continue
        kind = "full_horizon" if rec["steps"] == DEFAULT_PARAMS.n_steps else "mid_episode"
        times[kind].append(rec["cpu_seconds"])
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/visited_bench", help="test-set directory (default results/visited_bench)")
    ap.add_argument("--n-states", type=int, default=12)
    ap.add_argument("--n-x0", type=int, default=8)
    ap.add_argument("--n-q", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--models", default=None, help="value-network directory (default the shipped ones)")
    ap.add_argument("--load", action="store_true", help="only read an existing set in --out")
    ap.add_argument("--estimate-full", action="store_true", help="estimate the build time of the default set")
    args = ap.parse_args()
    out = Path(args.out)
    value_set = load_value_models(directory=args.models)

    if args.load:
        manifest = json.loads((out / "manifest.json").read_text())
    else:
        config = VisitedConfig(n_states=args.n_states, n_x0=args.n_x0, n_q=args.n_q)
        manifest = build_visited(out, config, workers=args.workers, progress=True)
    c, times = manifest["counts"], manifest["times"]
    print(
        f"set in {out}: {c['n_states']} rollout states (of {c['n_candidates']} distinct), {c['n_x0']} fresh x0, "
        f"{c['n_q']} with exact Q; {c['n_certified_solves']}/{c['n_solves']} solves certified"
    )
    if not args.load:
        print(
            f"build: {times['wall_seconds']:.1f} s wall ({times['rollout_seconds']:.1f} s rollouts, "
            f"{times['solve_wall_seconds']:.1f} s solving {times['solved_this_run']} with {args.workers} worker(s))"
        )

    t0 = time.perf_counter()
    acc = visited_accuracy(value_set, out)
    print(f"\naccuracy of {args.models or 'the shipped networks'} ({time.perf_counter() - t0:.2f} s):")
    header = f"{'θ pair':<7}" + "".join(f"{label:>14}" for _, label, _ in COLUMNS)
    print(header)
    for theta, row in acc.items():
        print(f"{theta:<7}" + "".join(f"{_fmt(row[key], pct):>14}" for key, _, pct in COLUMNS))

    solve = _solve_times(out)
    means = {k: float(np.mean(v)) if v else math.nan for k, v in solve.items()}
    print("\nCPU seconds per solve:")
    for kind, values in solve.items():
        if values:
            print(
                f"  {kind:<13} n={len(values):4d}  mean {means[kind]:.2f}  median {np.median(values):.2f}  "
                f"max {max(values):.2f}"
            )

    if args.estimate_full:
        full = VisitedConfig()
        plan = solve_plan(query_states(full, value_set), full, DEFAULT_PARAMS)
        n_full = sum(steps == DEFAULT_PARAMS.n_steps for _, steps, _ in plan.values())
        n_mid = len(plan) - n_full
        cpu = n_full * means["full_horizon"] + n_mid * means["mid_episode"]
        print(
            f"\ndefault set ({full.n_states} states, {full.n_x0} x0, {full.n_q} with Q): {len(plan)} solves "
            f"({n_full} full-horizon, {n_mid} mid-episode) ≈ {cpu / 60:.1f} CPU min, ≈ {cpu / 2 / 60:.1f} min "
            "with --workers 2 on two free cores"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
