"""How firm H1/H2 are across the shipped network seeds: the evaluation run with each set, side by side.

    python benchmarks/seed_agreement.py [--seeds 0 1 2] [--out results/seeds]

Runs ``python -m training evaluate --seed k --no-plots`` for every seed (into ``OUT/seed<k>``), then
prints, per reward mode and H1/H2 case, each seed's wins / losses / ties, mean difference and
Wilcoxon p, and the per-x0 agreement of the sign of the social-value difference (e, e) − (ne, ne)
across the seeds: the share of x0 where every seed gives the same sign (ties counted as sign 0).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.__main__ import main as cli
from training.evaluation.analysis import COLUMNS as REWARD_MODES
from training.evaluation.store import EvalResult


def _differences(result: EvalResult, theta: str, prior: str, column: str, tol: float) -> dict:
    rows = result.rows
    pick = {
        emp: {
            (r["d1"], r["d2"]): r[column] for r in rows if (r["theta"], r["prior"], r["empathy"]) == (theta, prior, emp)
        }
        for emp in ("e_e", "ne_ne")
    }
    keys = sorted(set(pick["e_e"]) & set(pick["ne_ne"]))
    diff = np.array([pick["e_e"][k] - pick["ne_ne"][k] for k in keys])
    return dict(zip(keys, np.where(np.abs(diff) <= tol, 0, np.sign(diff)).tolist(), strict=True))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--out", default="results/seeds")
    args = parser.parse_args()
    results = {}
    for seed in args.seeds:
        out = Path(args.out) / f"seed{seed}"
        with contextlib.redirect_stdout(io.StringIO()):  # each run's own summary; the table below compares them
            code = cli(["evaluate", "--seed", str(seed), "--no-plots", "--no-progress", "--out", str(out)])
        if code:
            return code
        results[seed] = EvalResult.load(out)
    first = results[args.seeds[0]]
    for mode, column in REWARD_MODES.items():
        print(f"\nsocial value with {mode} rewards")
        for name, wanted in (("H1", "wrong"), ("H2", "right")):
            cases = [
                c for c in first.summary["comparisons"] if c["compare"] == "e_e vs ne_ne" and c["belief"] == wanted
            ]
            for c in cases:
                theta, prior = c["theta"], c["prior"]
                if theta not in ("a_a", "na_na"):
                    continue
                print(f"  {name} theta*={theta} prior={prior}")
                signs = []
                for seed, res in results.items():
                    block = res.summary if mode == "sampled" else res.summary["integrated"]
                    cc = next(
                        x
                        for x in block["comparisons"]
                        if (x["theta"], x["prior"], x["compare"]) == (theta, prior, "e_e vs ne_ne")
                    )
                    print(
                        f"    seed {seed}: W/L/T {cc['wins']}/{cc['losses']}/{cc['ties']}  mean diff "
                        f"{cc['mean_difference']:+.2f}  Wilcoxon p={cc['wilcoxon_p']:.3g}"
                    )
                    signs.append(_differences(res, theta, prior, column, res.config.tie_tolerance))
                keys = sorted(signs[0])
                same = np.mean([len({s[k] for s in signs}) == 1 for k in keys])
                pos = np.mean([all(s[k] > 0 for s in signs) for k in keys])
                print(
                    f"    sign of (e,e) - (ne,ne) the same for every seed at {same:.0%} of x0 (all positive: {pos:.0%})"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
