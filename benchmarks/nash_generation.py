"""Benchmark: the full Nash data set (docs/nash.md, 628 cases) with 2 workers.

Prints seconds per solve (median, max; wall and CPU) per θ pair, the certified fraction, how
many case files pass verification (their manifest SHA-256, or loading them) and the wall time
of the whole run. Targets (issue 3): every case certified; ≤ 10 minutes with
2 workers on a 2-core machine.

    python benchmarks/nash_generation.py                    # generate into a fresh temp dir, then report
    python benchmarks/nash_generation.py --out data/nash    # generate/resume there (wall time = this run)
    python benchmarks/nash_generation.py --report data/nash # only report on an existing data set
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intersection_env.params import THETA_PAIRS
from training.dataset.format import load_manifest, read_case
from training.dataset.generate import run_generate


def report(directory: str | os.PathLike, wall: float | None, splits: tuple[str, ...] = ("train", "test")) -> int:
    """Print the table of the cases of ``splits``; returns 0 when every one of them is certified
    (and, for the paper's train + test, when all 628 are there)."""
    manifest = load_manifest(directory)
    cases = [e for e in manifest["cases"].values() if e["split"] in splits]
    failed = {k: e for k, e in manifest.get("failed", {}).items() if e.get("split") in splits}
    print(f"data set: {directory}, splits {', '.join(splits)}   ({os.cpu_count()} CPUs)")
    print(f"{'theta':>6} {'cases':>6} {'certified':>10} {'median s':>9} {'max s':>7} {'median cpu':>11} {'max cpu':>8}")
    for theta in THETA_PAIRS:
        sel = [e for e in cases if e["theta"] == theta]
        if not sel:
            continue
        sec = np.array([e["seconds"] for e in sel])
        cpu = np.array([e.get("cpu_seconds", np.nan) for e in sel])
        n_cert = sum(e["certified"] for e in sel)
        print(
            f"{theta:>6} {len(sel):>6} {n_cert:>5}/{len(sel):<4} {np.median(sec):>9.2f} {sec.max():>7.2f}"
            f" {np.median(cpu):>11.2f} {cpu.max():>8.2f}"
        )
    n_cert = sum(e["certified"] for e in cases)
    total = len(cases) + len(failed)
    print(f"certified: {n_cert}/{total} = {n_cert / max(total, 1):.1%}   (no solution: {len(failed)})")
    methods = {e.get("method", "?") for e in cases}
    print(f"methods: {sorted(methods)}")
    listed = {cid: e for cid, e in manifest["cases"].items() if e["split"] in splits}
    for cid, e in sorted(listed.items()):
        if not e["certified"]:
            print(f"  not certified: {cid} gains={e['gains']} tol={e['tolerance']}: {e['message']}")
    for cid, e in sorted(failed.items()):
        print(f"  no solution: {cid}: {e['message']}")
    damaged = []
    for cid, e in sorted(listed.items()):
        try:
            read_case(directory, e["file"], e.get("sha256"))
        except ValueError as err:
            damaged.append(f"  damaged: {cid}: {err}")
    n_sha = sum("sha256" in e for e in cases)
    print(f"case files verified: {len(cases) - len(damaged)}/{len(cases)} ({n_sha} by SHA-256, the rest by loading)")
    for line in damaged:
        print(line)
    sec_all = np.array([e["seconds"] for e in cases])
    cpu_all = np.array([e.get("cpu_seconds", np.nan) for e in cases])
    print(f"sum of per-case wall seconds {sec_all.sum():.0f}, of CPU seconds {np.nansum(cpu_all):.0f}")
    if wall is not None:
        print(f"wall time of this run: {wall:.1f} s = {wall / 60:.2f} min (target <= 10 min)")
    complete = total == 628 if set(splits) == {"train", "test"} else total > 0
    return 0 if n_cert == total and complete and not damaged else 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=None, help="generate into this directory (default: a fresh temp dir)")
    parser.add_argument("--report", default=None, help="only report on this existing data set")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--split", nargs="+", default=["train", "test"], help="splits (default train test)")
    args = parser.parse_args()
    if args.report:
        return report(args.report, None, tuple(args.split))
    with tempfile.TemporaryDirectory(prefix="nash-bench-") as tmp:
        out = args.out or tmp
        start = time.perf_counter()
        run_generate(out, split=list(args.split), workers=args.workers)
        wall = time.perf_counter() - start
        return report(out, wall, tuple(args.split))


if __name__ == "__main__":
    sys.exit(main())
