"""Benchmark: the receding-horizon Nash reference (``intersection_env.nash.receding_nash_rollout``).

On a few evenly spaced test x0 of each θ pair (the rule of ``closed-loop --reference``), prints

- seconds per solve: the first (cold, every guess) solve from x0, the warm-started solves of the episode, and
  cold solves (the named guesses only, the same branch) from the states of a few of its steps; seconds and CPU
  seconds per episode;
- the social-value gaps of each (decision step, hold) run: integrated rewards against the BVP's V1 + V2, and the
  env's sampled rewards against the equilibrium's own controls replayed on the same step (``replay_return``),
  with the same first car and fallbacks.

    python benchmarks/receding_nash.py                                 # 3 x0 per θ pair; 0.05 first/mean, 0.01 first
    python benchmarks/receding_nash.py --per-theta 1 --runs 0.05:first  # quick
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intersection_env.nash import receding_nash_rollout, replay_return, solve_nash
from intersection_env.nash.receding import HOLDS
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, theta_pair
from training.dataset.format import default_data_dir, load_manifest, load_split

COLD_STEPS = (1, 15, 30, 45)
"""Steps of the 0.05 s episode whose states are also solved cold."""


def _run(text: str) -> tuple[float, str]:
    dt, _, hold = text.partition(":")
    hold = hold or "first"
    if hold not in HOLDS:
        raise argparse.ArgumentTypeError(f"hold must be one of {HOLDS}; got {hold!r}")
    replace(DEFAULT_PARAMS, dt=float(dt))  # GameParams checks that dt divides T
    return float(dt), hold


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--per-theta", type=int, default=3, help="test x0 per θ pair, evenly spaced (default 3)")
    parser.add_argument("--theta", nargs="+", default=list(THETA_PAIRS))
    parser.add_argument(
        "--runs",
        nargs="+",
        type=_run,
        default=[(0.05, "first"), (0.05, "mean"), (0.01, "first")],
        help="decision step and hold of each run, as DT:HOLD (hold first or mean)",
    )
    parser.add_argument("--data", default=None, help="Nash data set (default: the shipped one)")
    args = parser.parse_args()
    data = default_data_dir() if args.data is None else Path(args.data)
    manifest = load_manifest(data)
    print(f"receding Nash reference on {data}, {args.per_theta} test x0 per θ pair   ({os.cpu_count()} CPUs)")
    warm_s, first_s, cold_s, episode = [], [], [], {}
    rows = []
    for name in args.theta:
        th = theta_pair(name)
        test = load_split(data, name, "test")
        idx = np.unique(np.linspace(0, len(test.case_ids) - 1, args.per_theta).round().astype(int))
        for k in idx:
            p = test.case_points(k)
            x0, bvp = test.x0[k], float(p["value"][0].sum())
            bvp_first = int(manifest["cases"][test.case_ids[k]]["first"])
            for dt, hold in args.runs:
                params = replace(DEFAULT_PARAMS, dt=dt)
                wall, cpu = time.perf_counter(), time.process_time()
                r = receding_nash_rollout(x0, th, params, hold=hold)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                episode.setdefault((dt, hold), []).append((wall, cpu))
                if (dt, hold) == (0.05, "first"):
                    first_s.append(r.seconds[0])
                    warm_s.extend(r.seconds[1:][np.array(r.guess[1:]) == "warm_start"])
                    lo = params.physical_zone[0]
                    for s in COLD_STEPS:
                        x = r.states[s]
                        first = r.branch if (x[0] < lo and x[2] < lo) else None
                        t = time.perf_counter()
                        solve_nash(x, th, params.remaining(params.n_steps - s), first=first)
                        cold_s.append(time.perf_counter() - t)
                replay, _ = replay_return(p["t"], p["costate"], x0, th, params)
                rows.append(
                    (
                        name,
                        test.case_ids[k],
                        dt,
                        hold,
                        (r.social_value_integrated - bvp) / abs(bvp),
                        (r.social_value - replay.sum()) / abs(replay.sum()),
                        (r.social_value - bvp) / abs(bvp),
                        r.first == bvp_first,
                        r.n_fallbacks,
                        int((~r.certified).sum()),
                    )
                )
                print(
                    f"  {name} {test.case_ids[k]} dt {dt:g} {hold:5s}: integrated vs V {100 * rows[-1][4]:+.3f}%, "
                    f"sampled vs replay {100 * rows[-1][5]:+.3f}%, {wall:.1f} s",
                    flush=True,
                )
    if first_s:
        print("\nseconds per solve (wall) at dt 0.05 s, hold first:")
        for label, v in (
            ("first solve from x0 (all guesses)", first_s),
            ("warm-started", warm_s),
            (f"cold from the states at steps {COLD_STEPS}", cold_s),
        ):
            v = np.asarray(v)
            print(f"  {label:42s} n {v.size:4d}  median {np.median(v):6.3f}  mean {v.mean():6.3f}  max {v.max():6.3f}")
    print("\nseconds per episode (wall, CPU), median over the x0:")
    for (dt, hold), v in episode.items():
        v = np.asarray(v)
        print(f"  dt {dt:g} s, hold {hold:5s}: {np.median(v[:, 0]):7.1f} {np.median(v[:, 1]):7.1f}")
    print("\nsocial-value gaps (median |gap|, max |gap| over the x0), same first car, fallbacks, uncertified solves:")
    print(
        f"{'theta':6s} {'dt':>5s} {'hold':5s} {'integrated vs V':>21s} {'sampled vs replay':>21s} "
        f"{'sampled vs V':>21s} {'same first':>10s} {'fb':>3s} {'unc':>4s}"
    )
    for name in args.theta:
        for dt, hold in args.runs:
            sel = [r for r in rows if r[0] == name and r[2] == dt and r[3] == hold]
            gaps = np.abs(np.array([r[4:7] for r in sel]))
            cols = " ".join(f"{100 * np.median(g):9.3f}% {100 * g.max():9.3f}%" for g in gaps.T)
            print(
                f"{name:6s} {dt:5g} {hold:5s} {cols} {np.mean([r[7] for r in sel]):9.0%} "
                f"{sum(r[8] for r in sel):3d} {sum(r[9] for r in sel):4d}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
