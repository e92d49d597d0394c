"""Game steps per second of the native vectorised env against the plain PettingZoo loop, in one run.

    python benchmarks/vector_env.py                    # ~45 s
    python benchmarks/vector_env.py --seconds 1 --sizes 1 64 4096

Rows:
- ``PettingZoo loop``: ``parallel_env().step`` over actions drawn beforehand, resetting at the end of
  each episode (benchmarks/env_throughput.py's loop); one step = both cars.
- ``VectorIntersectionEnv N``: ``step`` of N games over (N, 2) actions drawn beforehand, same-step
  auto-reset included; a step of N games counts N game steps.
  ``integrated`` rows: ``reward_mode="integrated"`` (the 64-node quadrature where a car is near a zone).
- ``SB3 VecEnv adapter`` / ``TorchRL adapter``: the same N = 4096 games through
  ``intersection_env.adapters`` (SB3: ``step`` of 2N cars with its per-car info dicts; TorchRL:
  ``step_and_maybe_reset`` with tensordicts), when the library is installed.

Rates divide by this process's CPU time ("what one core delivers" when other jobs share the
machine), with numpy's BLAS/OpenMP threads set to 1 and the process pinned to one core when the
OS allows it. Target (issue 14): >= 5 M game steps/s at N = 4096 and >= 40x the PettingZoo loop.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy is imported

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from benchmarks.env_throughput import (  # noqa: E402
    intersection_actions,
    pin_to_one_core,
    print_table,
    time_parallel_loop,
)
from intersection_env import parallel_env  # noqa: E402
from intersection_env.vector import VectorIntersectionEnv  # noqa: E402

TARGET_N, TARGET_RATE, TARGET_RATIO = 4096, 5e6, 40.0


def time_vector(n: int, seconds: float, reward_mode: str = "sampled", action_type: str = "continuous") -> float:
    """Game steps per CPU second of ``VectorIntersectionEnv(n).step`` (auto-resets included)."""
    env = VectorIntersectionEnv(n, reward_mode=reward_mode, action_type=action_type, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    if action_type == "continuous":
        actions = rng.uniform(-5.0, 10.0, size=(8, n, 2)).astype(np.float32)
    else:
        actions = rng.integers(0, len(env.action_grid), size=(8, n, 2))
    for i in range(3):  # warm up (first generator draws)
        env.step(actions[i])
    steps, i = 0, 0
    cpu0 = time.process_time()
    wall0 = time.perf_counter()
    while True:
        for _ in range(max(1, 4096 // n)):
            env.step(actions[i % 8])
            steps += 1
            i += 1
        if time.perf_counter() - wall0 >= seconds and steps >= 2 * env.params.n_steps:
            break
    return steps * n / (time.process_time() - cpu0)


def time_adapter(kind: str, n: int, seconds: float) -> float | None:
    """Game steps per CPU second through the SB3 VecEnv or the TorchRL env at N games; None without the library."""
    from intersection_env import adapters

    try:
        env = adapters.sb3_vec_env(n, seed=0) if kind == "sb3" else adapters.torchrl_env(n, seed=0)
    except ImportError:
        return None
    rng = np.random.default_rng(0)
    if kind == "sb3":
        env.reset()
        actions = rng.uniform(-5.0, 10.0, size=(8, 2 * n, 1)).astype(np.float32)

        def one(i):
            env.step(actions[i % 8])

    else:
        import torch

        td = env.reset()
        actions = torch.as_tensor(rng.uniform(-5.0, 10.0, size=(8, n, 2, 1)).astype(np.float32))

        def one(i):
            nonlocal td
            td.set(("car", "action"), actions[i % 8])
            _, td = env.step_and_maybe_reset(td)

    steps, i = 0, 0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    while time.perf_counter() - wall0 < seconds or steps < 2 * 60:
        one(i)
        steps += 1
        i += 1
    return steps * n / (time.process_time() - cpu0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="duration of each measurement [s]")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384], help="numbers of games N")
    parser.add_argument("--no-integrated", action="store_true", help="skip the integrated reward mode rows")
    parser.add_argument("--no-adapters", action="store_true", help="skip the SB3 and TorchRL adapter rows")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU core")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or any(n < 1 for n in args.sizes):
        parser.error("--seconds must be > 0 and every --sizes entry >= 1")
    pinned = pin_to_one_core(not args.no_pin)
    _, loop = time_parallel_loop(parallel_env, intersection_actions("continuous", 600), args.seconds)
    rows = [("PettingZoo loop", "sampled", 1, loop)]
    for n in args.sizes:
        rows.append(("VectorIntersectionEnv", "sampled", n, time_vector(n, args.seconds)))
    if not args.no_integrated:
        _, loop_int = time_parallel_loop(
            lambda: parallel_env(reward_mode="integrated"), intersection_actions("continuous", 600), args.seconds
        )
        rows.append(("PettingZoo loop", "integrated", 1, loop_int))
        rows.append(
            ("VectorIntersectionEnv", "integrated", TARGET_N, time_vector(TARGET_N, args.seconds, "integrated"))
        )
    rows.append(
        (
            "VectorIntersectionEnv",
            "sampled, discrete",
            TARGET_N,
            time_vector(TARGET_N, args.seconds, "sampled", "discrete"),
        )
    )
    if not args.no_adapters:
        for kind, label in (("sb3", "SB3 VecEnv adapter"), ("torchrl", "TorchRL adapter")):
            rate = time_adapter(kind, TARGET_N, args.seconds)
            if rate is not None:
                rows.append((label, "sampled", TARGET_N, rate))
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, pinned: {pinned}, load average {os.getloadavg()[0]:.1f}"
    )
    header = ("env", "reward mode", "N", "game steps/s (CPU)", "x PettingZoo loop")
    widths = (22, 18, 6, 19, 17)
    base = {"sampled": loop}
    if not args.no_integrated:
        base["integrated"] = loop_int
    print_table(
        header,
        widths,
        [
            (name, mode, str(n), f"{rate:,.0f}", f"{rate / base[mode.split(',')[0]]:,.1f}")
            for name, mode, n, rate in rows
        ],
    )
    at_target = [
        rate for name, mode, n, rate in rows if name != "PettingZoo loop" and mode == "sampled" and n == TARGET_N
    ]
    if at_target:
        rate = at_target[0]
        met = rate >= TARGET_RATE and rate >= TARGET_RATIO * loop
        print(
            f"target >= {TARGET_RATE / 1e6:g} M game steps/s at N = {TARGET_N} and >= {TARGET_RATIO:g}x the loop: "
            f"{'met' if met else 'MISSED'} ({rate / 1e6:.2f} M/s, {rate / loop:.0f}x)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
