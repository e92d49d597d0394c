"""Steps per second of the env through SuperSuit's vector envs (and SB3 PPO on top), with library versions.

Usage::

    python benchmarks/supersuit_throughput.py [--seconds 3] [--copies 1 4 16] [--ppo-steps 20000] [--no-mpe]

Rows: the plain PettingZoo parallel loop (reference); ``pettingzoo_env_to_vec_env_v1`` (one env,
both cars as two sub-envs); ``concat_vec_envs_v1(..., base_class="stable_baselines3")`` with N copies
in this process (``num_cpus=0``) and, for the largest N, in 2 worker processes (``num_cpus=2``);
and PPO ``learn`` (rollout collection + updates, one torch thread) on 4 copies. "env steps/s" counts
joint steps of one game (both cars move); "agent steps/s" = 2 × that, which is what SB3 counts as
timesteps. Actions are uniform random in [-5, 10] m/s², drawn up front so they cost nothing.
When mpe2 is installed, two reference rows put MPE2's ``simple_spread`` (3 agents, the newest
``simple_spread_v<N>`` it has) through the same plain loop and ``pettingzoo_env_to_vec_env_v1``.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import intersection_env  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env_throughput import mpe2_simple_spread  # noqa: E402  (the one place that picks mpe2's module)


def timed(step, seconds: float) -> tuple[int, float]:
    """Call ``step()`` repeatedly for about ``seconds``; returns (calls, elapsed s)."""
    n, start = 0, time.perf_counter()
    while True:
        for _ in range(100):
            step()
        n += 100
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n, elapsed


def plain_loop(seconds: float) -> float:
    env = intersection_env.parallel_env()
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-5, 10, size=(4096, 2, 1)).astype(np.float32)
    return parallel_rate(env, [{"car_1": a[0], "car_2": a[1]} for a in actions], seconds)


def parallel_rate(env, actions: list[dict], seconds: float) -> float:
    """Parallel steps per second of ``env`` (already reset) over ``actions``, resetting when the episode ends."""
    i = 0

    def step():
        nonlocal i
        if not env.agents:
            env.reset()
        env.step(actions[i % len(actions)])
        i += 1

    n, elapsed = timed(step, seconds)
    return n / elapsed


def vec_loop(vec, n_agents: int, seconds: float, sb3: bool, actions=None, per_game: int = 2) -> float:
    """Joint env steps per second of a SuperSuit vector env with ``n_agents`` sub-envs (= ``per_game`` × copies).

    ``actions``: (K, n_agents, ...) array cycled through; default uniform accelerations in [-5, 10] m/s².
    """
    if actions is None:
        actions = np.random.default_rng(0).uniform(-5, 10, size=(256, n_agents, 1)).astype(np.float32)
    i = 0
    if sb3:
        vec.venv.reset(seed=0)
        vec.reset()
    else:
        vec.reset(seed=0)

    def step():
        nonlocal i
        vec.step(actions[i % len(actions)])
        i += 1

    n, elapsed = timed(step, seconds)
    return n * (n_agents // per_game) / elapsed


def mpe_rows(seconds: float) -> list[tuple[str, int, float, int]]:
    """Reference rows for MPE2's simple_spread (plain parallel loop and pettingzoo_env_to_vec_env_v1), or []."""
    import supersuit as ss

    found = mpe2_simple_spread()
    if found is None:
        return []
    name, spread = found
    env = spread.parallel_env()
    env.reset(seed=0)
    agents = env.possible_agents
    n_actions = env.action_space(agents[0]).n
    idx = np.random.default_rng(0).integers(n_actions, size=(256, len(agents)))
    actions = [{agent: int(k) for agent, k in zip(agents, row, strict=True)} for row in idx]
    rows = [(f"{name}: plain parallel loop", 1, parallel_rate(env, actions, seconds))]
    vec = ss.pettingzoo_env_to_vec_env_v1(spread.parallel_env())
    rate = vec_loop(vec, len(agents), seconds, sb3=False, actions=idx, per_game=len(agents))
    rows.append((f"{name}: pettingzoo_env_to_vec_env_v1", 1, rate))
    return [(*row, len(agents)) for row in rows]


def ppo_rate(total: int) -> float:
    import supersuit as ss
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(1)
    vec = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env()), 4, num_cpus=0, base_class="stable_baselines3"
    )
    vec.venv.reset(seed=0)
    set_random_seed(0)
    model = PPO("MlpPolicy", vec, n_steps=120, batch_size=240, n_epochs=5, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=total)
    return model.num_timesteps / 2 / (time.perf_counter() - start)  # joint steps: SB3 counts both cars


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement [s]")
    parser.add_argument("--copies", type=int, nargs="+", default=[1, 4, 16], help="env copies for concat_vec_envs_v1")
    parser.add_argument("--ppo-steps", type=int, default=20_000, help="SB3 timesteps for the PPO row (0: skip)")
    parser.add_argument("--no-mpe", action="store_true", help="skip the rows of mpe2's simple_spread")
    args = parser.parse_args(argv)
    try:
        import supersuit as ss
    except ImportError:
        print('supersuit is not installed: pip install -e ".[marl]"')
        return 1

    versions = ", ".join(
        f"{name} {md.version(name)}"
        for name in ("pettingzoo", "gymnasium", "supersuit", "stable-baselines3", "torch", "numpy")
    )
    print(f"# {versions}; {os.cpu_count()} cores\n")
    rows = [("plain parallel loop", 1, plain_loop(args.seconds))]
    vec = ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env())
    rows.append(("pettingzoo_env_to_vec_env_v1", 1, vec_loop(vec, 2, args.seconds, sb3=False)))
    for copies in args.copies:
        vec = ss.concat_vec_envs_v1(
            ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env()),
            copies,
            num_cpus=0,
            base_class="stable_baselines3",
        )
        rows.append(("concat_vec_envs_v1 sb3, num_cpus=0", copies, vec_loop(vec, 2 * copies, args.seconds, sb3=True)))
    big = max(args.copies)
    vec = ss.concat_vec_envs_v1(
        ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env()),
        big,
        num_cpus=2,
        base_class="stable_baselines3",
    )
    rows.append(("concat_vec_envs_v1 sb3, num_cpus=2", big, vec_loop(vec, 2 * big, args.seconds, sb3=True)))
    vec.close()
    if args.ppo_steps:
        rows.append(("SB3 PPO learn (collect + update)", 4, ppo_rate(args.ppo_steps)))
    table = [(*row, 2) for row in rows] + ([] if args.no_mpe else mpe_rows(args.seconds))

    width = max(36, *(len(name) for name, *_ in table))
    print(f"| {'setting':<{width}} | copies | env steps/s | agent steps/s |")
    print(f"| {'-' * width} | -----: | ----------: | ------------: |")
    for name, copies, rate, n_agents in table:
        print(f"| {name:<{width}} | {copies:>6} | {rate:>11,.0f} | {n_agents * rate:>13,.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
