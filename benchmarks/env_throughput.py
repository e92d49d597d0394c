"""Throughput of the intersection environment (and of MPE2's simple_spread when installed), as a table.

    python benchmarks/env_throughput.py            # ~30 s
    python benchmarks/env_throughput.py --seconds 1 --no-mpe

Rows:
- ``parallel loop``: ``ParallelEnv.step`` with actions drawn beforehand from a seeded generator
  (the policy's cost is not counted), resetting at the end of each episode; one step = both cars.
  ``integrated``: the same with ``reward_mode="integrated"`` (a 64-node quadrature per step).
- ``performance_benchmark (AEC)``: PettingZoo's own ``pettingzoo.test.performance_benchmark`` on
  the AEC version (samples actions from the action spaces, 5 s, wall clock); a *cycle* is one
  step of every agent, i.e. one parallel step.

"steps/s (CPU)" divides by this process's CPU time, which is what one core delivers even when
other jobs share the machine; "steps/s (wall)" by elapsed time. The process is pinned to one
core when the OS allows it. Target (issue 2): >= 40,000 parallel steps/s on one core.

The MPE2 rows use the newest ``simple_spread_v<N>`` module the installed mpe2 has (mpe2 1.0 ships
``simple_spread_v3``, 1.1+ ``simple_spread_v4``); ``pip install mpe2`` to get them.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import os
import pkgutil
import platform
import re
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from pettingzoo.test import performance_benchmark

import intersection_env

Row = tuple[str, str, float, float]  # env, loop, steps/s wall, steps/s CPU


def time_parallel_loop(make_env: Callable, actions: list[dict], seconds: float) -> tuple[float, float]:
    """(steps/s wall, steps/s CPU) of ``env.step`` over pre-drawn ``actions``, resetting when the episode ends."""
    env = make_env()
    env.reset(seed=0)
    steps, i, n = 0, 0, len(actions)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    deadline = wall0 + seconds
    while True:
        for _ in range(256):  # check the clock rarely
            env.step(actions[i])
            steps += 1
            i = (i + 1) % n
            if not env.agents:
                env.reset()
        if time.perf_counter() >= deadline:
            break
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    env.close()
    return steps / wall, steps / cpu


def time_performance_benchmark(aec_env) -> tuple[float, float]:
    """PettingZoo's performance_benchmark: (cycles/s wall as it prints, the same per CPU second)."""
    out = io.StringIO()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(out):
        performance_benchmark(aec_env)
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    match = re.search(r"([0-9.eE+-]+) cycles per second", out.getvalue())
    if match is None:
        raise RuntimeError(f"could not read performance_benchmark's output:\n{out.getvalue()}")
    cycles_per_s = float(match.group(1))
    return cycles_per_s, cycles_per_s * wall / cpu


def intersection_actions(action_type: str, n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    if action_type == "continuous":
        u = rng.uniform(-5.0, 10.0, size=(n, 2, 1)).astype(np.float32)
        return [{"car_1": u[k, 0], "car_2": u[k, 1]} for k in range(n)]
    idx = rng.integers(0, 5, size=(n, 2))
    return [{"car_1": int(idx[k, 0]), "car_2": int(idx[k, 1])} for k in range(n)]


def mpe2_simple_spread() -> tuple[str, ModuleType] | None:
    """(module name, module) of the newest ``mpe2.simple_spread_v<N>`` installed, or None (with a note on stderr)."""
    try:
        import mpe2
    except ImportError:
        print("mpe2 is not installed (pip install mpe2): simple_spread not measured", file=sys.stderr)
        return None
    versions = [
        (int(m.group(1)), info.name)
        for info in pkgutil.iter_modules(mpe2.__path__)
        if (m := re.fullmatch(r"simple_spread_v(\d+)", info.name))
    ]
    if not versions:
        print("the installed mpe2 has no simple_spread_v<N> module: not measured", file=sys.stderr)
        return None
    name = max(versions)[1]
    return name, importlib.import_module(f"mpe2.{name}")


def measure(seconds: float, with_mpe: bool) -> list[Row]:
    rows: list[Row] = []
    for action_type in ("continuous", "discrete"):
        rate = time_parallel_loop(
            lambda a=action_type: intersection_env.parallel_env(action_type=a),
            intersection_actions(action_type, 600),
            seconds,
        )
        rows.append(("intersection", f"parallel loop, {action_type}", *rate))
    rate = time_parallel_loop(
        lambda: intersection_env.parallel_env(reward_mode="integrated"),
        intersection_actions("continuous", 600),
        seconds,
    )
    rows.append(("intersection", "parallel loop, continuous, integrated", *rate))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows.append(
            (
                "intersection",
                "performance_benchmark (AEC), continuous",
                *time_performance_benchmark(intersection_env.env()),
            )
        )
    if not with_mpe:
        return rows
    found = mpe2_simple_spread()
    if found is None:
        return rows
    name, spread = found
    env = spread.parallel_env()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n_actions = env.action_space(env.agents[0]).n
    actions = [{a: int(rng.integers(n_actions)) for a in env.possible_agents} for _ in range(600)]
    n_agents = len(env.possible_agents)
    env.close()
    rate = time_parallel_loop(lambda: spread.parallel_env(), actions, seconds)
    rows.append((f"mpe2 {name}", f"parallel loop, discrete ({n_agents} agents)", *rate))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows.append((f"mpe2 {name}", "performance_benchmark (AEC)", *time_performance_benchmark(spread.env())))
    return rows


def pin_to_one_core(enabled: bool = True) -> str:
    """Pin this process to its lowest allowed CPU core (where the OS allows it); returns what was done."""
    if not enabled or not hasattr(os, "sched_setaffinity"):
        return "no"
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return f"core {core}"


def print_table(header: tuple[str, ...], widths: tuple[int, ...], rows: list[tuple[str, ...]]) -> None:
    """Print a left-aligned ``|`` table: the header, a rule, then one line per row of cells."""
    print(" | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)))
    print("-|-".join("-" * w for w in widths))
    for cells in rows:
        print(" | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="duration of each parallel-loop measurement [s]")
    parser.add_argument("--no-mpe", action="store_true", help="skip mpe2's simple_spread")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU core")
    args = parser.parse_args(argv)
    if args.seconds <= 0:
        parser.error("--seconds must be > 0")
    pinned = pin_to_one_core(not args.no_pin)
    rows = measure(args.seconds, with_mpe=not args.no_mpe)
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores, pinned: {pinned}"
    )
    header = ("env", "loop", "steps/s (wall)", "steps/s (CPU)", "µs/step (CPU)")
    widths = (22, 42, 15, 14, 13)
    print_table(
        header,
        widths,
        [(env_name, loop, f"{wall:,.0f}", f"{cpu:,.0f}", f"{1e6 / cpu:.1f}") for env_name, loop, wall, cpu in rows],
    )
    worst = min(  # the target is the default (sampled) env's
        cpu for name, loop, _, cpu in rows if name == "intersection" and "parallel" in loop and "integrated" not in loop
    )
    print(
        f"target >= 40,000 parallel steps/s on one core: {'met' if worst >= 40_000 else 'MISSED'} "
        f"(slowest intersection loop: {worst:,.0f} steps/s CPU)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
