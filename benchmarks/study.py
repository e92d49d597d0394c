"""Wall time of the study: ``python -m training study --quick`` and the full study, each a fresh process.

    python benchmarks/study.py              # both (~3-5 min on 2 free cores)
    python benchmarks/study.py --quick      # --quick only (~20 s)
    python benchmarks/study.py --workers 1  # the rollouts in one process

Targets (issue 13): the full study ≤ 5 min on 2 cores, ``--quick`` ≤ 30 s. Each run writes into a temporary
directory (removed afterwards) and is timed from the process start, model loading and pictures included; the
study's own split (engine wall, rollout and closed-loop worker seconds) is read back from its config.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"quick": 30.0, "full": 300.0}


def run(quick: bool, workers: int | None) -> dict[str, float]:
    """Run the study in a fresh process; its wall time [s] and the study's own timings."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "study"
        cmd = [sys.executable, "-m", "training", "study", "--out", str(out), "--no-progress"]
        cmd += ["--quick"] if quick else []
        cmd += ["--workers", str(workers)] if workers else []
        env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, env=env, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        seconds = json.loads((out / "config.json").read_text())["seconds"]
    return {"wall": wall, **seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="time --quick only")
    parser.add_argument("--workers", type=int, help="rollout worker processes (default the study's 2)")
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the start")
    for name in ("quick",) if args.quick else ("quick", "full"):
        s = run(name == "quick", args.workers)
        verdict = "met" if s["wall"] <= TARGETS[name] else "MISSED"
        print(
            f"study {'--quick' if name == 'quick' else '(full)':8s}: {s['wall']:6.1f} s wall (target ≤ "
            f"{TARGETS[name]:.0f} s: {verdict}); engine {s['engine_wall']:.1f} s wall, rollouts "
            f"{s['rollouts_cpu']:.1f} s + closed loop {s['closed_loop_cpu']:.1f} s of worker time, "
            f"{s['episodes']:.0f} episodes"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
