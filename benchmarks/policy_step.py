"""Per-step decision time of one policy object (target: under 1 ms), and of the batched engine.

Usage::

    python benchmarks/policy_step.py [--values auto|shipped|analytic|untrained] [--episodes 20] [--sweep]

``--values auto`` (default) uses the shipped value networks when they are in ``agents/models``
and the closed-form test double of ``tests/analytic_values.py`` otherwise; ``untrained``
builds networks of the shipped architecture with seeded random weights (same cost as the
trained ones, to time the agents before the models exist; ``--arch`` picks the preset). The decision time
is measured around :meth:`GamePolicy.act` alone (belief update + estimate + Q + argmax), in
the plain PettingZoo loop of the real environment. ``--sweep`` also times the batched engine
on the default interaction space of the evaluation (docs/evaluation.md: 36 x0 × 2 priors × 2 θ* × 5 empathy pairs = 720
episodes of 60 steps).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.policies import EmpatheticPolicy, NonEmpatheticPolicy  # noqa: E402
from intersection_env.params import AGENTS  # noqa: E402


def value_set(kind: str, arch: str = "branched"):
    """(value set, label) for ``kind`` in auto | shipped | analytic | untrained."""
    if kind == "untrained":
        import torch

        from agents.value_net import ARCH_PRESETS, ValueModel, ValueModelSet, ValueNetwork
        from intersection_env.params import THETA_PAIRS, theta_pair

        g = torch.Generator().manual_seed(0)
        nets = [ValueNetwork(theta_pair(p), arch=ARCH_PRESETS[arch], generator=g) for p in THETA_PAIRS]
        models = [ValueModel(p, n) for p, n in zip(THETA_PAIRS, nets, strict=True)]
        return ValueModelSet(models), f"untrained '{arch}' networks"
    if kind in ("auto", "shipped"):
        try:
            from agents.value_net import load_value_models

            return load_value_models(), "shipped value networks"
        except (ImportError, FileNotFoundError, ValueError) as err:
            if kind == "shipped":
                raise SystemExit(f"shipped value models unavailable: {err}") from err
    sys.path.insert(0, str(ROOT / "tests"))
    from analytic_values import AnalyticValueSet

    return AnalyticValueSet(), "analytic test double (tests/analytic_values.py)"


def time_policy(vs, episodes: int) -> tuple[list[float], float]:
    """(wall seconds of each act() call, CPU seconds per call) over ``episodes`` env episodes, E and NE car.

    CPU time (``time.process_time``) is reported beside wall time because these machines are shared: it
    is what the decision costs, whatever else runs.
    """
    from intersection_env.environment import parallel_env

    env = parallel_env()
    policies = {
        AGENTS[0]: EmpatheticPolicy(AGENTS[0], "a", prior="na", value_set=vs),
        AGENTS[1]: NonEmpatheticPolicy(AGENTS[1], "a", prior="na", value_set=vs),
    }
    times = []
    cpu = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep, options={"theta": (1.0, 1.0)})
        while env.agents:
            actions = {}
            for a in env.agents:
                c0, t0 = time.process_time(), time.perf_counter()
                actions[a] = policies[a].act(obs[a])
                times.append(time.perf_counter() - t0)
                cpu += time.process_time() - c0
            obs, *_ = env.step(actions)
    return times, cpu / len(times)


def time_sweep(vs) -> tuple[int, float]:
    """(episodes, seconds) of the default interaction space in the batched engine."""
    from agents.rollout import Scenario, run_scenarios

    scenarios = [
        Scenario((float(d1), 18.0, float(d2), 18.0), prior, (th, th), empathy=emp)
        for d1 in range(15, 21)
        for d2 in range(15, 21)
        for prior in ("na", "a")
        for th in ("a", "na")
        for emp in (("e", "e"), ("ne", "ne"), ("e", "ne"), ("ne", "e"), ("complete", "complete"))
    ]
    t0 = time.perf_counter()
    run_scenarios(scenarios, vs)
    return len(scenarios), time.perf_counter() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--values", choices=("auto", "shipped", "analytic", "untrained"), default="auto")
    parser.add_argument("--arch", default="branched", help="architecture preset for --values untrained")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--sweep", action="store_true", help="also time the batched engine on 720 episodes")
    args = parser.parse_args()
    vs, label = value_set(args.values, args.arch)
    time_policy(vs, 1)  # warm-up (imports, allocations)
    wall, cpu = time_policy(vs, args.episodes)
    times = np.array(wall) * 1e3
    print(f"values: {label}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'measure':<38} {'value':>10}")
    print(f"{'act() calls':<38} {times.size:>10d}")
    print(f"{'decision time, median [ms]':<38} {statistics.median(times):>10.3f}")
    print(f"{'decision time, mean [ms]':<38} {times.mean():>10.3f}")
    print(f"{'decision time, 99th percentile [ms]':<38} {np.percentile(times, 99):>10.3f}")
    print(f"{'decision CPU time, mean [ms]':<38} {cpu * 1e3:>10.3f}")
    print(f"{'target [ms]':<38} {1.0:>10.3f}")
    if args.sweep:
        c0 = time.process_time()
        n, sec = time_sweep(vs)
        cpu_sweep = time.process_time() - c0
        print(f"{'engine: episodes x 60 steps':<38} {n:>10d}")
        print(f"{'engine: wall time [s]':<38} {sec:>10.2f}")
        print(f"{'engine: CPU time, all threads [s]':<38} {cpu_sweep:>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
