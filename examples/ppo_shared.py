"""Multi-agent PPO with one policy for both cars on the native vector env, measured against the equilibria.

Usage::

    pip install -e ".[marl]"
    python examples/ppo_shared.py [--theta a_na] [--algo ippo|mappo] [--steps 300000] [--seed 0] [--out DIR]

The recipe of ``python -m training marl`` (training/marl/train.py; docs/marl.md): PPO through TorchRL on
:class:`intersection_env.vector.VectorIntersectionEnv`, one actor shared by both cars (each reads its
own ego-first observation and both θ), a per-car critic (IPPO) or a global-state critic (MAPPO),
rewards divided by 100 for the critic, advantages normalised per game. The trained policy is then
measured by the yardstick of ``python -m training marl-report`` on the data set's test x0 of the θ
pair (ties left out): collisions, the same first car as the certified equilibrium, and the share of
the equilibrium's social value lost.

The former route, SuperSuit's ``pettingzoo_env_to_vec_env_v1`` + Stable-Baselines3 on the PettingZoo
env, is still documented in docs/marl.md ("Alternatives"); it runs ~13x slower per game step.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--theta", default="a_na", help="θ pair (a_a, a_na, na_a, na_na)")
    parser.add_argument("--algo", default="ippo", choices=("ippo", "mappo"))
    parser.add_argument("--steps", type=int, default=300_000, help="game steps (one step of one game)")
    parser.add_argument("--num-envs", type=int, default=250, help="games collected together")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="run directory to keep (default: a temporary one)")
    args = parser.parse_args(argv)
    try:
        import torch

        from training.marl.train import MARLTrainConfig, train
        from training.marl.yardstick import format_report, marl_report
    except ImportError as err:
        print(f'this example needs the MARL extras ({err}): pip install -e ".[marl]"')
        return 1

    torch.set_num_threads(1)  # tiny networks: more threads only add synchronisation on small CPUs
    settings = MARLTrainConfig(
        theta=args.theta, algo=args.algo, steps=args.steps, seed=args.seed, num_envs=args.num_envs
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "run"
        print(f"{settings.algo} on {settings.theta}: {settings.iterations} iterations of {settings.num_envs} games")
        start = time.perf_counter()
        train(settings, out, progress=False)
        elapsed = time.perf_counter() - start
        steps = settings.iterations * settings.num_envs * 60
        print(
            f"trained {steps:,} game steps in {elapsed:.1f} s "
            f"({steps / elapsed:,.0f} game steps/s, collection + updates)"
        )
        report = marl_report([out], [settings.theta], best_response="none", baselines=False, cross_play=False)
        print(format_report(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
