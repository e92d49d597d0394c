"""PPO with one policy shared by both cars, on the PettingZoo env through SuperSuit + Stable-Baselines3.

Usage::

    pip install -e ".[marl]"
    python examples/ppo_shared.py [--timesteps 40000] [--copies 4] [--seed 0] [--action-type continuous]

``pettingzoo_env_to_vec_env_v1`` turns the two cars of one game into two sub-envs of a vector env
(each sees its own ego-first observation, so one policy can drive either car), and
``concat_vec_envs_v1`` stacks ``--copies`` games. The shared policy is evaluated (deterministic
actions) on the 36 initial states of the paper's grid (d1, d2 ∈ {15, …, 20} m, v = 18 m/s) before
and after training: mean return of each car, social value (their sum) and the fraction of episodes
in which the car bodies overlapped.

Seeding: SB3's ``PPO(seed=...)`` calls ``env.seed()``, which SuperSuit's vector env does not have
(AttributeError). The route that works: seed torch/numpy with SB3's ``set_random_seed`` and reset
SuperSuit's gymnasium vector env once with the seed (copy i gets seed + i); ``learn()``'s own
unseeded reset then continues each copy's generator, so a run is reproducible bit for bit.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import intersection_env  # noqa: E402
from intersection_env.params import AGENTS  # noqa: E402

GRID = [(d1, d2) for d1 in range(15, 21) for d2 in range(15, 21)]
"""The paper's test grid of initial positions [m] (both speeds 18 m/s)."""


def make_vec_env(copies: int, seed: int, action_type: str = "continuous"):
    """Both cars of ``copies`` games as one SB3 VecEnv of 2·copies sub-envs, seeded (see the module docstring)."""
    import supersuit as ss

    vec = ss.pettingzoo_env_to_vec_env_v1(intersection_env.parallel_env(action_type=action_type))
    vec = ss.concat_vec_envs_v1(vec, copies, num_cpus=0, base_class="stable_baselines3")
    vec.venv.reset(seed=seed)  # SuperSuit's gymnasium ConcatVecEnv: copy i is seeded with seed + i
    return vec


def evaluate(model, normalizer, action_type: str) -> dict[str, float]:
    """Mean returns, social value and collision fraction of the shared policy on :data:`GRID`."""
    env = intersection_env.parallel_env(action_type=action_type)
    returns, collided = np.zeros((len(GRID), 2)), np.zeros(len(GRID), dtype=bool)
    for n, (d1, d2) in enumerate(GRID):
        obs, _ = env.reset(options={"initial_state": (d1, 18.0, d2, 18.0)})
        while env.agents:
            batch = normalizer.normalize_obs(np.stack([obs[a] for a in AGENTS]))
            actions, _ = model.predict(batch, deterministic=True)
            obs, rewards, _, _, infos = env.step({a: actions[j] for j, a in enumerate(AGENTS)})
            returns[n] += [rewards[a] for a in AGENTS]
            collided[n] |= infos["car_1"]["collision"] > 0
    mean = returns.mean(axis=0)
    return {"car_1": mean[0], "car_2": mean[1], "social": mean.sum(), "collisions": collided.mean()}


def report(label: str, result: dict[str, float]) -> None:
    print(
        f"{label:<7} mean return car_1 {result['car_1']:9.1f}  car_2 {result['car_2']:9.1f}  "
        f"social {result['social']:9.1f}  collisions {100 * result['collisions']:5.1f} %"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=40_000, help="SB3 timesteps (one per car per step)")
    parser.add_argument("--copies", type=int, default=4, help="games stacked by concat_vec_envs_v1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--action-type", choices=("continuous", "discrete"), default="continuous")
    args = parser.parse_args(argv)
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.utils import set_random_seed
        from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    except ImportError as err:
        print(f'this example needs the MARL extras ({err}): pip install -e ".[marl]"')
        return 1

    torch.set_num_threads(1)  # a tiny MLP: more threads only add synchronisation on small CPUs
    # SB3's VecEnv wrappers ask SuperSuit's vector env for render_mode via get_attr, which it lacks; harmless.
    warnings.filterwarnings("ignore", message="The `render_mode` attribute is not defined")
    set_random_seed(args.seed)
    vec = VecNormalize(VecMonitor(make_vec_env(args.copies, args.seed, args.action_type)))
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=120,  # two episodes per sub-env per rollout
        batch_size=120 * args.copies // 2,
        n_epochs=5,
        learning_rate=1e-3,
        policy_kwargs={"log_std_init": 1.0} if args.action_type == "continuous" else None,
        device="cpu",
        verbose=0,
    )
    print(
        f"PPO, one policy for both cars: {args.copies} games = {vec.num_envs} SB3 envs, "
        f"{args.timesteps} timesteps, seed {args.seed}, {args.action_type} actions"
    )
    print(f"evaluation: deterministic policy on the {len(GRID)} initial states d1, d2 in 15..20 m, v = 18 m/s")
    report("before", evaluate(model, vec, args.action_type))
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    elapsed = time.perf_counter() - start
    vec.training = False  # freeze the observation statistics for evaluation
    report("after", evaluate(model, vec, args.action_type))
    print(
        f"trained {model.num_timesteps} timesteps in {elapsed:.1f} s: {model.num_timesteps / elapsed:,.0f} timesteps/s "
        f"({model.num_timesteps / 2 / elapsed:,.0f} game steps/s through SuperSuit, collection + updates)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
