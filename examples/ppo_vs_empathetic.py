"""Single-agent PPO (Stable-Baselines3) for one car against an empathetic game-theoretic opponent.

Usage::

    pip install -e ".[marl]"
    python examples/ppo_vs_empathetic.py [--timesteps 6000] [--learner car_1] [--learner-theta a]
                                         [--opponent-theta na] [--prior na] [--opponent empathetic]

The other car is :class:`agents.EmpatheticPolicy` with the shipped value networks: it starts from
the common prior ``--prior``, updates its belief about both cars' (θ, λ) from the actions it sees
(including the learner's) and plays argmax Q of the Nash values under its estimate.
:func:`agents.single_agent.make_single_car_env` builds the :class:`intersection_env.SingleCarEnv`
so that the env's true θ are the two cars' and the opponent plans with its own.

Before and after training, the learner's deterministic policy is evaluated on the 36 initial
states of the paper's grid: the learner's mean return, the opponent's, the social value and the
fraction of episodes with overlapping car bodies, next to a baseline learner that keeps its speed
(u = 0). Training runs the opponent's belief update and Q evaluation at every step, so it is
slower per step than the shared-policy example.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.single_agent import OPPONENT_KINDS, make_single_car_env  # noqa: E402

GRID = [(d1, d2) for d1 in range(15, 21) for d2 in range(15, 21)]
"""The paper's test grid of initial positions [m] (both speeds 18 m/s)."""


def evaluate(env, act) -> dict[str, float]:
    """Mean returns and collision fraction when the learner plays ``act(obs)`` on :data:`GRID`."""
    returns, collided = np.zeros((len(GRID), 2)), np.zeros(len(GRID), dtype=bool)
    for n, (d1, d2) in enumerate(GRID):
        obs, _ = env.reset(options={"initial_state": (d1, 18.0, d2, 18.0)})
        done = False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            returns[n] += (reward, info["opponent_reward"])
            collided[n] |= info["collision"] > 0
            done = terminated or truncated
    mean = returns.mean(axis=0)
    return {"learner": mean[0], "opponent": mean[1], "social": mean.sum(), "collisions": collided.mean()}


def report(label: str, result: dict[str, float]) -> None:
    print(
        f"{label:<16} learner {result['learner']:9.1f}  opponent {result['opponent']:9.1f}  "
        f"social {result['social']:9.1f}  collisions {100 * result['collisions']:5.1f} %"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=6_000, help="PPO timesteps (100 episodes of 60 steps)")
    parser.add_argument("--learner", choices=("car_1", "car_2"), default="car_1")
    parser.add_argument("--learner-theta", choices=("a", "na"), default="a", help="learner's true aggressiveness")
    parser.add_argument("--opponent-theta", choices=("a", "na"), default="na", help="opponent's true aggressiveness")
    parser.add_argument("--prior", choices=("na", "a"), default="na", help="the opponent's common prior p0")
    parser.add_argument("--opponent", choices=tuple(OPPONENT_KINDS), default="empathetic")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        import torch
        from stable_baselines3 import PPO
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    except ImportError as err:
        print(f'this example needs the MARL extras ({err}): pip install -e ".[marl]"')
        return 1
    try:
        env = make_single_car_env(
            args.opponent,
            learner=args.learner,
            learner_theta=args.learner_theta,
            opponent_theta=args.opponent_theta,
            prior=args.prior,
        )
    except (FileNotFoundError, ValueError) as err:
        print(f"could not build the opponent: {err}")
        return 1

    torch.set_num_threads(1)  # a tiny MLP: more threads only add synchronisation on small CPUs
    print(
        f"PPO for {args.learner} (θ = {args.learner_theta}) against a {args.opponent} {env.other} "
        f"(θ = {args.opponent_theta}, prior p0^{args.prior}); {args.timesteps} timesteps, seed {args.seed}"
    )
    print(f"evaluation: deterministic learner on the {len(GRID)} initial states d1, d2 in 15..20 m, v = 18 m/s")
    # Rewards span 1e-3 (effort) to 500 per step (collision): normalise observations and returns for PPO.
    vec = VecNormalize(DummyVecEnv([lambda: env]))
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=600,  # ten episodes per rollout
        batch_size=100,
        n_epochs=10,
        learning_rate=1e-3,
        policy_kwargs={"log_std_init": 1.0},
        seed=args.seed,  # reaches the env: DummyVecEnv passes it to SingleCarEnv.reset(seed=...)
        device="cpu",
        verbose=0,
    )

    def policy(obs):
        return model.predict(vec.normalize_obs(obs), deterministic=True)[0]

    report("PPO before", evaluate(env, policy))
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    elapsed = time.perf_counter() - start
    vec.training = False  # freeze the observation statistics for evaluation
    report("PPO after", evaluate(env, policy))
    print(f"trained {model.num_timesteps} timesteps in {elapsed:.1f} s ({model.num_timesteps / elapsed:,.0f} steps/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
