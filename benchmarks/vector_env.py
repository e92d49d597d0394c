"""Game steps per second of the native vectorised env as a user's script gets them: each figure from a fresh process.

    python benchmarks/vector_env.py                       # ~3 min on a quiet machine
    python benchmarks/vector_env.py --sizes 1 64 4096 --repeats 1 --no-adapters --no-integrated --large

Every row is measured in new Python processes (``--repeats`` of them; the median is shown) that do what
a user's script does: import the package, build ONE env, ``reset(seed=0)`` and step it ``--steps``
times with its auto-resets (600 steps = 10 episodes), over actions drawn beforehand. Nothing is warmed
up, and no other size runs first in the same process: the first-touch page faults and the allocator's
state are part of the figure (an earlier, larger instance in the same process would leave the C
allocator with thresholds that hide them). The time covers building the env, the reset and the steps.

Rows:
- ``PettingZoo loop``: ``parallel_env().step`` of one game, resetting at each episode's end
  (``--loop-steps`` steps); one step = both cars.
- ``VectorIntersectionEnv N``: ``step`` of N games over (N, 2) actions; a step of N games counts N
  game steps. The script keeps each step's outputs until the next step (``obs, rewards, ... =
  env.step(a)``); ``outputs dropped``: it calls ``env.step(a)`` and keeps nothing.
  ``integrated``: ``reward_mode="integrated"``; ``discrete``: grid indices.
- ``... MALLOC_TOP_PAD_=512 MiB``: the same process with glibc told to keep 512 MiB at the top of
  its heap (so freed memory is never returned to the OS and faulted in again): the gap to the row
  above is what the allocator's returns cost.
- ``SB3 VecEnv adapter`` / ``TorchRL adapter``: the same games through ``intersection_env.adapters``
  (SB3: ``step`` of 2N cars; TorchRL: ``step_and_maybe_reset``), when the library is installed
  (imported before the clock starts).
- Then, for each ``--large`` N (default 1e5 and 1e6; none with a bare ``--large``): the CPU and wall
  time of the first ``reset(seed=0)`` in a fresh process and its peak memory before, after the reset
  and after 3 steps.

Rates divide by the worker's CPU time ("what one core delivers" when other jobs share the machine),
with BLAS/OpenMP threads set to 1 and the worker pinned to one core when the OS allows it. ``faults/step``
is the worker's minor page faults per step. Target (issues 14, 26): >= 5 M game steps/s at N = 4096
in such a fresh process without any malloc environment variable, and >= 40x the PettingZoo loop.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_N, TARGET_RATE, TARGET_RATIO = 4096, 5e6, 40.0
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
TOP_PAD = {"MALLOC_TOP_PAD_": str(512 * 2**20)}


# ------------------------------------------------------------------------------ the worker (a fresh process)
def _worker(spec: dict) -> dict:
    """What a user's script does (see the module docstring); returns the rate, the faults and the CPU time."""
    import resource

    if spec["pin"] and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import numpy as np

    if spec["kind"] == "large":
        return _large(spec["n"])

    kind, n, steps = spec["kind"], spec["n"], spec["steps"]
    rng = np.random.default_rng(0)
    discrete = spec["action_type"] == "discrete"
    if kind == "pettingzoo":
        from intersection_env import parallel_env

        u = rng.uniform(-5.0, 10.0, size=(512, 2, 1)).astype(np.float32)
        actions = [{"car_1": u[k, 0], "car_2": u[k, 1]} for k in range(len(u))]
    elif discrete:
        actions = rng.integers(0, 5, size=(8, n, 2))
    else:
        actions = rng.uniform(-5.0, 10.0, size=(8, n, 2)).astype(np.float32)  # a policy's float32 accelerations
    if kind == "vector":
        from intersection_env import VectorIntersectionEnv
    elif kind == "sb3":
        import stable_baselines3.common.vec_env  # noqa: F401  (imported before the clock starts, as by a script)

        from intersection_env.adapters import sb3_vec_env

        actions = actions.reshape(8, 2 * n, 1)
    elif kind == "torchrl":
        import torch
        import torchrl.envs  # noqa: F401

        from intersection_env.adapters import torchrl_env

        actions = torch.as_tensor(actions[..., None])
    kept: list = [None]
    faults0, cpu0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.process_time()
    if kind == "pettingzoo":
        env = parallel_env(reward_mode=spec["reward_mode"])
        env.reset(seed=0)
        for i in range(steps):
            env.step(actions[i % len(actions)])
            if not env.agents:
                env.reset()
    elif kind == "vector":
        env = VectorIntersectionEnv(n, reward_mode=spec["reward_mode"], action_type=spec["action_type"], seed=0)
        env.reset()
        for i in range(steps):
            if spec["keep"]:
                kept[0] = env.step(actions[i % 8])  # held until the next step, as a script's variables hold them
            else:
                env.step(actions[i % 8])
    elif kind == "sb3":
        env = sb3_vec_env(n, seed=0)
        env.reset()
        for i in range(steps):
            kept[0] = env.step(actions[i % 8])
    else:
        env = torchrl_env(n, seed=0)
        td = env.reset()
        for i in range(steps):
            td.set(("car", "action"), actions[i % 8])
            _, td = env.step_and_maybe_reset(td)
    cpu = time.process_time() - cpu0
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0
    return {"rate": steps * n / cpu, "faults_per_step": faults / steps, "cpu": cpu}


def _large(n: int) -> dict:
    """Reset time and peak memory of ``VectorIntersectionEnv(n)``: its first ``reset(seed=0)``, then 3 steps."""
    import resource

    import numpy as np

    from intersection_env import VectorIntersectionEnv

    def peak_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB

    before = peak_mb()
    env = VectorIntersectionEnv(n, seed=0)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    env.reset()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    after_reset = peak_mb()
    actions = np.zeros((n, 2), dtype=np.float32)
    cpu1 = time.process_time()
    for _ in range(3):
        kept = env.step(actions)  # the last step's outputs held until the next one, as by a script
    step = (time.process_time() - cpu1) / 3
    del kept
    return {
        "reset_cpu": cpu,
        "reset_wall": wall,
        "base": before,
        "after_reset": after_reset,
        "after_steps": peak_mb(),
        "step_cpu": step,
    }


# ------------------------------------------------------------------------------ the parent
def measure(spec: dict, repeats: int, extra_env: dict | None = None, raw: bool = False) -> dict | None:
    """Median rate (and the range) of ``repeats`` fresh worker processes; None if the library is missing.

    ``raw``: the one worker's result as it reported it."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env.update({var: "1" for var in THREAD_VARS}, **(extra_env or {}))
    runs = []
    for _ in range(repeats):
        proc = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
        )
        if proc.returncode != 0:
            if "ModuleNotFoundError" in proc.stderr and spec["kind"] in ("sb3", "torchrl"):
                return None
            raise RuntimeError(f"worker {spec} failed:\n{proc.stderr}")
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    if raw:
        return runs[0]
    rates = [r["rate"] for r in runs]
    return {
        "rate": statistics.median(rates),
        "low": min(rates),
        "high": max(rates),
        "faults_per_step": statistics.median(r["faults_per_step"] for r in runs),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384], help="numbers of games N")
    parser.add_argument("--steps", type=int, default=600, help="steps of each vector env (600 = 10 episodes)")
    parser.add_argument("--loop-steps", type=int, default=60_000, help="steps of the PettingZoo loop")
    parser.add_argument("--repeats", type=int, default=3, help="fresh processes per row (the median is shown)")
    parser.add_argument("--no-integrated", action="store_true", help="skip the integrated reward mode rows")
    parser.add_argument("--no-adapters", action="store_true", help="skip the SB3 and TorchRL adapter rows")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the workers to one CPU core")
    parser.add_argument(
        "--large", type=int, nargs="*", default=[100_000, 1_000_000], help="N for the reset time / memory table"
    )
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        sys.path.insert(0, str(ROOT))  # run from a checkout without installing
        print(json.dumps(_worker(json.loads(args.worker))))
        return 0
    if args.steps < 1 or args.loop_steps < 1 or args.repeats < 1 or any(n < 1 for n in args.sizes):
        parser.error("--steps, --loop-steps, --repeats and every --sizes entry must be >= 1")

    def spec(kind: str, n: int = 1, reward_mode: str = "sampled", action_type: str = "continuous") -> dict:
        steps = args.loop_steps if kind == "pettingzoo" else args.steps
        return dict(
            kind=kind,
            n=n,
            steps=steps,
            reward_mode=reward_mode,
            action_type=action_type,
            keep=True,
            pin=not args.no_pin,
        )

    rows = [("PettingZoo loop", "sampled", 1, measure(spec("pettingzoo"), args.repeats))]
    for n in args.sizes:
        rows.append(("VectorIntersectionEnv", "sampled", n, measure(spec("vector", n), args.repeats)))
    dropped = {**spec("vector", TARGET_N), "keep": False}
    rows.append(("VectorIntersectionEnv", "sampled, outputs dropped", TARGET_N, measure(dropped, args.repeats)))
    padded = measure(spec("vector", TARGET_N), args.repeats, TOP_PAD)
    rows.append(("VectorIntersectionEnv", "sampled, MALLOC_TOP_PAD_=512 MiB", TARGET_N, padded))
    padded = measure(dropped, args.repeats, TOP_PAD)
    rows.append(("VectorIntersectionEnv", "sampled, dropped, MALLOC_TOP_PAD_", TARGET_N, padded))
    discrete = measure(spec("vector", TARGET_N, action_type="discrete"), args.repeats)
    rows.append(("VectorIntersectionEnv", "sampled, discrete", TARGET_N, discrete))
    if not args.no_integrated:
        loop_integrated = measure(spec("pettingzoo", reward_mode="integrated"), args.repeats)
        rows.append(("PettingZoo loop", "integrated", 1, loop_integrated))
        integrated = measure(spec("vector", TARGET_N, reward_mode="integrated"), args.repeats)
        rows.append(("VectorIntersectionEnv", "integrated", TARGET_N, integrated))
    if not args.no_adapters:
        for kind, label in (("sb3", "SB3 VecEnv adapter"), ("torchrl", "TorchRL adapter")):
            result = measure(spec(kind, TARGET_N), args.repeats)
            if result is not None:
                rows.append((label, "sampled", TARGET_N, result))
    import numpy as np

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, workers pinned: {not args.no_pin}, load average {os.getloadavg()[0]:.1f}; "
        f"{args.repeats} fresh process(es) per row, {args.steps} steps per vector env"
    )
    base = {mode.split(",")[0]: r["rate"] for name, mode, _, r in rows if name == "PettingZoo loop"}
    header = ("env", "mode", "N", "game steps/s (CPU)", "range", "faults/step", "x PettingZoo loop")
    widths = (22, 33, 6, 18, 21, 11, 17)
    table = []
    for name, mode, n, r in rows:
        spread = f"{r['low'] / 1e6:.2f}–{r['high'] / 1e6:.2f} M" if r["high"] > r["low"] else ""
        ratio = r["rate"] / base[mode.split(",")[0]]
        table.append((name, mode, str(n), f"{r['rate']:,.0f}", spread, f"{r['faults_per_step']:.1f}", f"{ratio:,.1f}"))
    print(" | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    print("-|-".join("-" * w for w in widths))
    for cells in table:
        print(" | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)))
    at_target = [
        r["rate"] for name, mode, n, r in rows if (name, mode, n) == ("VectorIntersectionEnv", "sampled", TARGET_N)
    ]
    if at_target:
        rate, loop = at_target[0], base["sampled"]
        met = rate >= TARGET_RATE and rate >= TARGET_RATIO * loop
        print(
            f"target >= {TARGET_RATE / 1e6:g} M game steps/s at N = {TARGET_N} in a fresh process without a malloc "
            f"variable, and >= {TARGET_RATIO:g}x the loop: {'met' if met else 'MISSED'} "
            f"({rate / 1e6:.2f} M/s, {rate / loop:.0f}x)"
        )
    if args.large:
        print("\nfirst reset(seed=0) of VectorIntersectionEnv(N) in a fresh process, then 3 steps (peak RSS, MB):")
        header = (
            "N",
            "reset CPU [s]",
            "reset wall [s]",
            "process before",
            "after reset",
            "after 3 steps",
            "step CPU [s]",
        )
        widths = (9, 13, 14, 14, 11, 13, 12)
        print(" | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
        print("-|-".join("-" * w for w in widths))
        for n in args.large:
            r = measure({"kind": "large", "n": n, "pin": not args.no_pin}, 1, raw=True)
            cells = (f"{n:,}", *(f"{r[k]:.2f}" for k in ("reset_cpu", "reset_wall")))
            cells += (*(f"{r[k]:,.0f}" for k in ("base", "after_reset", "after_steps")), f"{r['step_cpu']:.2f}")
            print(" | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
