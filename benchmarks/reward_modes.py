"""The two reward modes of the game core: per-step accuracy and what the env pays certified equilibria.

    python benchmarks/reward_modes.py            # ~5 s
    python benchmarks/reward_modes.py --states 100

1. Per step: the collision term of ``reward_mode="integrated"`` (composite Gauss–Legendre, 64
   nodes) and of ``"sampled"`` (left point, dt·f(x_k)) against scipy's adaptive quadrature of
   −b·∫C ds (break points at the times a car crosses a zone edge) on random states whose steps
   touch the danger zones. Errors are in units of the step's collision penalty b·dt.
   Target: integrated within 0.1 % of b·dt at every state.
2. Replay: every certified equilibrium of the test split (data/nash) replayed with its own
   controls held over each 0.05 s step (:func:`intersection_env.nash.replay_return`); the share
   of test x0 whose replayed social value is within 5 % of the equilibrium's V1 + V2, per θ pair
   and reward mode. Target: integrated ≥ 95 %.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.integrate import quad

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

from intersection_env import DEFAULT_PARAMS, game, rewards  # noqa: E402
from intersection_env.nash import replay_return  # noqa: E402
from intersection_env.params import THETA_PAIRS, theta_pair  # noqa: E402
from training.dataset.format import load_split  # noqa: E402


def reference_collision(x, u, theta, params=DEFAULT_PARAMS) -> float:
    """−b·∫₀^dt C(d1(s), d2(s)) ds by scipy.integrate.quad with break points at the zone edges."""
    d1, v1, d2, v2 = x
    dt = params.dt

    def f(s: float) -> float:
        p1 = d1 + v1 * s + 0.5 * u[0] * s * s
        p2 = d2 + v2 * s + 0.5 * u[1] * s * s
        return rewards.collision_term_scalar(p1, p2, theta[0], theta[1], params)

    points = []
    for d, v, a, th in ((d1, v1, u[0], theta[0]), (d2, v2, u[1], theta[1])):
        for edge in (params.zone_entry(th), params.zone_exit):
            roots = np.roots([0.5 * a, v, d - edge]) if a else ([(edge - d) / v] if v else [])
            points += [float(r.real) for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and 0 < r.real < dt]
    val, _ = quad(f, 0.0, dt, points=sorted(points) or None, limit=500, epsabs=1e-13, epsrel=1e-12)
    return -params.collision_weight * val


def per_step(n: int, seed: int) -> None:
    p = DEFAULT_PARAMS
    rng = np.random.default_rng(seed)
    b_dt = p.collision_weight * p.dt
    err = {m: [] for m in game.REWARD_MODES}
    kept = 0
    start = time.perf_counter()
    while kept < n:
        x = (rng.uniform(29, 40), rng.uniform(0, 30), rng.uniform(29, 40), rng.uniform(0, 30))
        u = (rng.uniform(p.u_min, p.u_max), rng.uniform(p.u_min, p.u_max))
        theta = (float(rng.choice([1.0, 5.0])), float(rng.choice([1.0, 5.0])))
        ref = reference_collision(x, u, theta)
        if abs(ref) < 1e-4 * b_dt:  # the step does not touch both zones: nothing to measure
            continue
        kept += 1
        for mode in game.REWARD_MODES:
            got = game.step_scalar(x, u[0], u[1], theta, p, False, mode).collision
            err[mode].append(abs(got - ref) / b_dt)
    took = time.perf_counter() - start
    print(f"1. per-step collision term vs scipy quad, {n} random states touching the zones ({took:.1f} s)")
    print("   mode        | max |err| / (b·dt) | median      | within 0.1 %")
    for mode, e in err.items():
        e = np.asarray(e)
        print(f"   {mode:<11} | {e.max():18.3e} | {np.median(e):11.3e} | {np.mean(e <= 1e-3):.1%}")


def replay(data: Path, tolerance: float) -> None:
    p = DEFAULT_PARAMS
    print(f"\n2. certified test equilibria replayed with their own controls held over each {p.dt:g} s step")
    head = f"within {tolerance:.0%} of V1 + V2: sampled | integrated | median |gap| sampled | integrated"
    print(f"   θ pair | cases | {head}")
    for name in THETA_PAIRS:
        test = load_split(data, name, "test", p)
        gaps = {m: [] for m in game.REWARD_MODES}
        for k in range(len(test.case_ids)):
            pts = test.case_points(k)
            if pts["t"][0] > 1e-6 or pts["t"][-1] < p.horizon - 1e-6:
                continue
            v0 = pts["value"][0].sum()
            for mode in game.REWARD_MODES:
                ret, _ = replay_return(pts["t"], pts["costate"], pts["x"][0], theta_pair(name), p, reward_mode=mode)
                gaps[mode].append(abs(ret.sum() - v0) / abs(v0))
        s, i = np.asarray(gaps["sampled"]), np.asarray(gaps["integrated"])
        print(
            f"   {name:<6} | {s.size:5d} | {np.mean(s <= tolerance):26.1%} | {np.mean(i <= tolerance):10.1%} "
            f"| {np.median(s):20.2%} | {np.median(i):10.2%}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=2000, help="random states of the per-step comparison")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "nash", help="Nash data set directory")
    parser.add_argument("--tolerance", type=float, default=0.05, help="relative social-value tolerance")
    args = parser.parse_args()
    per_step(args.states, args.seed)
    replay(args.data, args.tolerance)


if __name__ == "__main__":
    main()
