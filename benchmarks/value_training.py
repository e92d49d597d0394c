"""Benchmark: value-network training time and test accuracy per θ pair.

Trains with the recipe of the shipped models (``RECIPES["shipped"]`` of ``training.value_nets.config``, the
default of ``python -m training train``; a_na's run also writes na_a, its swap twin; ``--recipe``, ``--arch``,
``--max-minutes``, ``--costate-weight``, ``--own-costate-weight``, ``--lbfgs-steps``, ``--seed``, ``--splits``,
``--threads``, ``--workers`` override) into a temporary directory, one run at a time, and prints per θ pair the wall
time, the optimiser iterations, why it stopped, and the test errors (value relative MAE, co-state relative error).
Targets: ≤ 10 minutes per model on 2 cores; value rel. MAE ≤ 3 %, co-state rel. err ≤ 25 %. With ``--visited DIR``
(a visited-state test set, ``python -m training visited``) it adds the visited-state metrics of
:func:`training.dataset.visited.visited_accuracy` per θ pair.

    python benchmarks/value_training.py                       # all four pairs: three runs (~30 min on 2 cores)
    python benchmarks/value_training.py --theta na_na --max-minutes 2
    python benchmarks/value_training.py --max-minutes 0.2     # a quick smoke run
    python benchmarks/value_training.py --theta a_na --visited data/visited
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.value_net import ARCH_PRESETS, ValueModelSet, swap_twin
from intersection_env.params import THETA_PAIRS
from training.dataset.format import default_data_dir, load_split
from training.dataset.visited import visited_accuracy
from training.value_nets.accuracy import TARGETS, accuracy
from training.value_nets.config import RECIPES, TrainConfig
from training.value_nets.fit import run_train


def _one(job: tuple[TrainConfig, str | None]) -> list[dict]:
    """Train one run; one row per model it writes (a run with ``swap_twin`` writes two)."""
    config, visited = job
    result = run_train(config, progress=False)
    m = result.metrics
    models = [result.model] + ([swap_twin(result.model)] if config.swap_twin else [])
    rows = []
    for model in models:
        test = load_split(config.data, model.theta_pair, "test")
        acc = accuracy(model, test.x, test.t, test.value, test.costate)
        extra = {}
        if visited:
            extra = visited_accuracy(ValueModelSet([model]), visited).get(model.theta_pair, {})
        rows.append(
            extra
            | {
                "theta": model.theta_pair,
                "seconds": m["train_seconds"],
                "models": len(models),
                "adam": m["steps"],
                "lbfgs": m["lbfgs_steps"],
                "stop": m["stop_reason"] + (f" (swap twin of {config.theta})" if model is not result.model else ""),
                "value": acc["value_rel_mae"],
                "costate": acc["costate_rel_err"],
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--theta", nargs="+", choices=THETA_PAIRS, default=list(THETA_PAIRS))
    parser.add_argument(
        "--data", default=str(default_data_dir()), help="Nash data set (default: the shipped data/nash)"
    )
    parser.add_argument("--recipe", choices=tuple(RECIPES), default=TrainConfig.recipe, help="default: shipped")
    parser.add_argument("--arch", choices=tuple(ARCH_PRESETS), default=None, help="default: the recipe's")
    parser.add_argument("--max-minutes", type=float, default=None, help="time budget of a run (default: the recipe's)")
    parser.add_argument("--costate-weight", type=float, default=None, help="C (default: the recipe's)")
    parser.add_argument(
        "--own-costate-weight", type=float, default=None, help="weight of λi[vi] (default: the recipe's)"
    )
    parser.add_argument("--lbfgs-steps", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--seed", type=int, default=TrainConfig.seed)
    parser.add_argument("--splits", nargs="+", default=None, help="training splits (default: the recipe's)")
    parser.add_argument("--visited", default=None, help="visited-state test set directory (adds its metrics)")
    parser.add_argument(
        "--workers", type=int, default=1, help="runs at the same time (default 1: each run uses 2 torch threads)"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads per run (default: the recipe's)")
    parser.add_argument("--out", default=None, help="keep the models here (default: a temporary directory)")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or tmp
        chosen = {"data": args.data, "out": out, "recipe": args.recipe, "seed": args.seed}
        for name in ("arch", "max_minutes", "costate_weight", "own_costate_weight", "lbfgs_steps", "threads"):
            if getattr(args, name) is not None:
                chosen[name] = getattr(args, name)
        if args.splits is not None:
            chosen["splits"] = tuple(args.splits)
        twins = RECIPES[args.recipe].twins
        trained = dict.fromkeys(twins.get(theta, theta) for theta in args.theta)  # a twin comes with its run
        configs = [(TrainConfig(theta=theta, **chosen), args.visited) for theta in trained]
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            rows = [row for run in pool.map(_one, configs) for row in run if row["theta"] in args.theta]
    arch = args.arch or "the recipe's"
    print(
        f"value-network training, recipe {args.recipe}, arch {arch}, seed {args.seed}, "
        f"{args.workers} at a time ({os.cpu_count()} CPUs)"
    )
    print(f"{'theta':6s} {'seconds':>8s} {'Adam':>5s} {'L-BFGS':>6s} {'value':>7s} {'co-state':>8s}  stop")
    ok = True
    for r in rows:
        met = r["value"] <= TARGETS["value_rel_mae"] and r["costate"] <= TARGETS["costate_rel_err"]
        ok &= met and r["seconds"] / r["models"] <= 600.0
        print(
            f"{r['theta']:6s} {r['seconds']:8.1f} {r['adam']:5d} {r['lbfgs']:6d} {100 * r['value']:6.2f}% "
            f"{100 * r['costate']:7.2f}%  {r['stop']}"
        )
        if "visited_value_rel_mae" in r:
            print(
                f"{'':6s} visited: value {100 * r['visited_value_rel_mae']:.2f} %, "
                f"co-state {100 * r['visited_costate_rel_err']:.2f} %, "
                f"V̂ > V_free {100 * r['visited_free_value_violations']:.1f} %, "
                f"Q agreement {100 * r['visited_q_agreement']:.1f} %, "
                f"fresh x0 value {100 * r['x0_value_rel_mae']:.2f} %"
            )
    print(f"targets (value <= 3 %, co-state <= 25 %, <= 600 s per model): {'met' if ok else 'missed'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
