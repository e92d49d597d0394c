"""Single-agent PPO (Stable-Baselines3) for one car against an empathetic game-theoretic opponent.

Usage::

    pip install -e ".[marl]"
    python examples/ppo_vs_empathetic.py [--timesteps 12000] [--learner car_1] [--learner-theta a]
                                         [--opponent-theta na] [--prior na] [--opponent empathetic]
                                         [--action-type discrete] [--seed 0]

The other car is :class:`agents.EmpatheticPolicy` with the shipped value networks: it starts from
the common prior ``--prior``, updates its belief about both cars' (θ, λ) from the actions it sees
(the learner's included) and plays argmax Q of the Nash values under its estimate.
:func:`agents.opponents.make_single_car_env` builds the :class:`intersection_env.SingleCarEnv`
so that the env's true θ are the two cars' and the opponent plans with its own.

The learner's deterministic policy is evaluated on the 36 initial states of the paper's grid
before and after training: the learner's mean return, the opponent's, the social value (their sum)
and the fraction of episodes with overlapping car bodies. For reference, the same table for a
game-theoretic learner: the learner's car driven by the same kind of policy as the opponent (with
its own θ and the same prior), i.e. the paper's pairing. Discrete actions over the paper's grid
(−5, 0, 3, 7, 10) m/s² are the default: PPO learns them much faster here than a Gaussian policy on
[−5, 10] (``--action-type continuous``).

A second reference row is the shipped multi-agent policy of the θ pair (``agents/marl_policies/ippo_<θ>``,
trained by ``python -m training marl`` on the vector env, docs/marl.md) in the learner's seat: a
:class:`agents.marl_policy.MARLPolicy` is a policy object with ``act(obs)``, so it drives a
``SingleCarEnv`` seat as it is (with discrete actions its acceleration is rounded to the nearest grid
value). It was trained against itself, with θ known to both; here it meets a car that estimates θ.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.opponents import OPPONENT_KINDS, make_opponent, make_single_car_env  # noqa: E402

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


def shipped_marl_policy(learner: str, learner_theta: str, opponent_theta: str):
    """The shipped IPPO policy of the θ pair driving ``learner``, or None when it is not there."""
    from agents.marl_policy import MARL_POLICY_DIR, MARLPolicy

    pair = f"{learner_theta}_{opponent_theta}" if learner == "car_1" else f"{opponent_theta}_{learner_theta}"
    path = MARL_POLICY_DIR / f"ippo_{pair}"
    return MARLPolicy.load(path, agent=learner) if (path / "policy.json").is_file() else None


def report(label: str, result: dict[str, float]) -> None:
    print(
        f"{label:<24} learner {result['learner']:8.1f}  opponent {result['opponent']:8.1f}  "
        f"social {result['social']:8.1f}  collisions {100 * result['collisions']:5.1f} %"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=12_000, help="PPO timesteps (200 episodes of 60 steps)")
    parser.add_argument("--learner", choices=("car_1", "car_2"), default="car_1")
    parser.add_argument("--learner-theta", choices=("a", "na"), default="a", help="learner's true aggressiveness")
    parser.add_argument("--opponent-theta", choices=("a", "na"), default="na", help="opponent's true aggressiveness")
    parser.add_argument("--prior", choices=("na", "a"), default="na", help="the opponent's common prior p0")
    parser.add_argument("--opponent", choices=tuple(OPPONENT_KINDS), default="empathetic")
    parser.add_argument("--action-type", choices=("discrete", "continuous"), default="discrete")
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
            action_type=args.action_type,
        )
    except (FileNotFoundError, ValueError) as err:
        print(f"could not build the opponent: {err}")
        return 1

    torch.set_num_threads(1)  # a tiny MLP: more threads only add synchronisation on small CPUs
    print(
        f"PPO for {args.learner} (θ = {args.learner_theta}) against {args.opponent} {env.other} "
        f"(θ = {args.opponent_theta}, prior p0^{args.prior}); {args.timesteps} timesteps, "
        f"{args.action_type} actions, seed {args.seed}"
    )
    print(f"evaluation: deterministic learner on the {len(GRID)} initial states d1, d2 in 15..20 m, v = 18 m/s")
    game_theoretic = make_opponent(
        args.opponent,
        args.learner,
        args.learner_theta,
        args.opponent_theta,
        prior=args.prior,
        value_set=env.opponent.value_set,
        action_type=args.action_type,
    )
    report(f"reference: {args.opponent} car", evaluate(env, game_theoretic.act))
    shipped = shipped_marl_policy(args.learner, args.learner_theta, args.opponent_theta)
    if shipped is not None:
        grid = np.asarray(game_theoretic.grid)

        def marl_act(obs):
            u = shipped.act(obs)
            return int(np.abs(grid - u[0]).argmin()) if args.action_type == "discrete" else u

        report(f"reference: {shipped.config.algo} (learned)", evaluate(env, marl_act))

    # Rewards span 1e-3 (effort) to 500 per step (collision): normalise observations and returns for PPO.
    vec = VecNormalize(DummyVecEnv([lambda: env]))
    model = PPO(
        "MlpPolicy",
        vec,
        n_steps=600,  # ten episodes per rollout
        batch_size=100,
        n_epochs=10,
        learning_rate=1e-3,
        policy_kwargs={"log_std_init": 1.0} if args.action_type == "continuous" else None,
        seed=args.seed,  # reaches the env: DummyVecEnv passes it to SingleCarEnv.reset(seed=...)
        device="cpu",
        verbose=0,
    )

    def policy(obs):
        return model.predict(vec.normalize_obs(obs), deterministic=True)[0]

    report("PPO before training", evaluate(env, policy))
    start = time.perf_counter()
    model.learn(total_timesteps=args.timesteps)
    elapsed = time.perf_counter() - start
    vec.training = False  # freeze the observation statistics for evaluation
    report("PPO after training", evaluate(env, policy))
    print(f"trained {model.num_timesteps} timesteps in {elapsed:.1f} s ({model.num_timesteps / elapsed:,.0f} steps/s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
