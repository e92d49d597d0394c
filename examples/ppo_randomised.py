"""Single-agent PPO (Stable-Baselines3) against empathetic opponents of random type (domain randomisation).

Usage::

    pip install -e ".[marl]"
    python examples/ppo_randomised.py [--timesteps 12000] [--distribution lattice] [--seed 0] [--episodes 50]

Every episode draws both cars' true θ from ``--distribution`` (``lattice``: θ1, θ2 ∈ {1, …, 5}, 25 pairs
uniformly; :mod:`intersection_env.theta_draw`). The other car is :class:`agents.EmpatheticPolicy` re-typed at
every reset: it knows its own θ, believes over the distribution's types × {n, ln} (10 per car, a uniform prior)
and plays the ``"costate"`` rule with the θ-conditioned co-state network. The learner sees the env's 7-float
observation only (not the types), so it learns one policy for all of them.

The learner's deterministic policy is scored before and after training on ``--episodes`` fixed episodes
(initial states and types drawn with seed 10_000 + k, the same for every policy): the learner's mean return,
the opponent's, the social value and the share of episodes with overlapping car bodies; beside it the same
episodes with an empathetic car of the learner's true type in the learner's seat (the game-theoretic reference).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.opponents import make_single_car_env  # noqa: E402
from agents.policies import EmpatheticPolicy  # noqa: E402


def evaluate(env, act, episodes: int) -> dict[str, float]:
    """Mean returns and collision share of ``act(obs, info)`` on the fixed episodes (seeds 10_000 + k)."""
    returns, collided = np.zeros((episodes, 2)), np.zeros(episodes, dtype=bool)
    for k in range(episodes):
        obs, info = env.reset(seed=10_000 + k)
        done = False
        while not done:
            obs, reward, terminated, truncated, step_info = env.step(act(obs, info))
            returns[k] += (reward, step_info["opponent_reward"])
            collided[k] |= step_info["collision"] > 0
            done = terminated or truncated
    mean = returns.mean(axis=0)
    return {"learner": mean[0], "opponent": mean[1], "social": mean.sum(), "collisions": collided.mean()}


def report(label: str, result: dict[str, float]) -> None:
    print(
        f"{label:<30} learner {result['learner']:8.1f}  opponent {result['opponent']:8.1f}  "
        f"social {result['social']:8.1f}  collisions {100 * result['collisions']:5.1f} %",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=12_000, help="PPO timesteps (200 episodes of 60 steps)")
    parser.add_argument("--distribution", default="lattice", help="θ distribution (lattice, paper)")
    parser.add_argument("--episodes", type=int, default=50, help="fixed evaluation episodes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    except ImportError as err:
        print(f'this example needs the MARL extras ({err}): pip install -e ".[marl]"')
        return 1
    kwargs = {"theta_distribution": args.distribution, "prior": "uniform", "action_type": "discrete"}
    env = make_single_car_env("empathetic", **kwargs)
    hyp = env.opponent.hypotheses
    torch.set_num_threads(1)
    print(
        f"PPO for car_1 against an empathetic car_2, types drawn from {args.distribution!r} per episode "
        f"({hyp.n_beta} hypotheses per car); {args.timesteps} timesteps, seed {args.seed}"
    )
    reference = EmpatheticPolicy("car_1", "na", prior="uniform", hypotheses=hyp, action_type="discrete")

    def game_theoretic(obs, info):
        if obs[4] == 0.0:
            reference.retype(info["theta"][0], info["theta"][1])
        return reference.act(obs)

    eval_env = make_single_car_env("empathetic", **kwargs)
    t0 = time.perf_counter()
    report("empathetic car in the seat", evaluate(eval_env, game_theoretic, args.episodes))
    vec = VecNormalize(DummyVecEnv([lambda: env]), norm_obs=True, norm_reward=True, gamma=0.99)
    vec.seed(args.seed)
    model = PPO("MlpPolicy", vec, n_steps=600, batch_size=120, seed=args.seed, verbose=0)

    def ppo(obs, info):
        return int(model.predict(vec.normalize_obs(obs), deterministic=True)[0])

    report("PPO before training", evaluate(eval_env, ppo, args.episodes))
    t1 = time.perf_counter()
    model.learn(args.timesteps)
    train = time.perf_counter() - t1
    vec.training = False
    report(f"PPO after {args.timesteps} steps", evaluate(eval_env, ppo, args.episodes))
    per_step = 1e3 * train / args.timesteps
    print(f"training {train:.0f} s ({per_step:.2f} ms per step); total {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
