"""How far Pontryagin's co-states are from the value gradients in the Nash data set, per θ pair.

    python -m training gradients            # once: the value-gradient files (about 5 minutes)
    python benchmarks/value_gradient_gap.py [--data DIR] [--visited DIR]

Prints, pooled over every certified case of every split, Σ‖∇ₓV − λ‖ / Σ‖∇ₓV‖ over all points and over
the points before either car has left the zone, the same for the own-speed entries ∂V_i/∂v_i against
λ_i[v_i] (what a one-step decision hinges on), and the median ratio λ_i[v_i] / ∂V_i/∂v_i at the cases'
starts (docs/nash.md, "The value gradient is not the co-state"). Then, on a visited-state set (certified solves
only, no network), the share of Q triples (exact best − second best > 0.1) whose exact argmax-Q grid action
differs from the argmax of the co-state linearisation r_i + λ_i·(x⁺ − x): the decisions an open-loop equilibrium
player (best response to the other's plan held fixed) and an exact one-step Q player make differently.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.q_values import action_values
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS
from training.dataset.format import default_data_dir, load_manifest, load_splits, shipped_data_root
from training.dataset.gradients import load_gradients
from training.dataset.visited import Q_GAP, _q_successors, load_visited


class _Zero:
    """V̂ ≡ 0: action_values then returns the step rewards r_i alone."""

    theta_pairs = THETA_PAIRS
    params = DEFAULT_PARAMS

    def values(self, x, t):
        return np.zeros((*np.shape(t), 2))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Σ|a − b| / Σ|b| over the last axis' norms."""
    return float(np.linalg.norm(a - b, axis=-1).sum() / np.linalg.norm(b, axis=-1).sum())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(default_data_dir()), help="data set (default data/nash)")
    visited = str(shipped_data_root() / "visited")
    parser.add_argument("--visited", default=visited, help="visited-state set (default data/visited)")
    args = parser.parse_args()
    manifest = load_manifest(args.data)
    p = DEFAULT_PARAMS
    print("θ pair | points | all | before a car left | own speed, before | own speed, starts | median λ/∂V at starts")
    for theta in THETA_PAIRS:
        splits = sorted({e["split"] for e in manifest["cases"].values() if e["theta"] == theta and e["certified"]})
        d = load_splits(args.data, theta, splits)
        grad, lam = load_gradients(args.data, d).astype(np.float64), d.costate.astype(np.float64)
        before = (d.x[:, 0] <= p.zone_exit) & (d.x[:, 2] <= p.zone_exit)
        start = np.isclose(d.t, d.t0[d.case], atol=1e-6)
        own_g = np.stack([grad[:, 0, 1], grad[:, 1, 3]], axis=-1)[..., None]
        own_l = np.stack([lam[:, 0, 1], lam[:, 1, 3]], axis=-1)[..., None]
        ratio = np.median(own_l[start] / own_g[start])
        print(
            f"{theta} | {len(d)} | {100 * _rel(lam, grad):.1f} % | {100 * _rel(lam[before], grad[before]):.1f} % | "
            f"{100 * _rel(own_l[before], own_g[before]):.1f} % | {100 * _rel(own_l[start], own_g[start]):.1f} % | "
            f"{ratio:.2f}"
        )
    print(f"\nexact argmax Q vs argmax of r + λ·(x⁺ − x), visited-state set {args.visited}:")
    for p_idx, theta in enumerate(THETA_PAIRS):
        v = load_visited(args.visited, theta)
        rows, exact, grid = v["q_rows"], v["q"], v["grid"]
        x, t, prev = v["x"][rows], v["t"][rows], v["prev_u"][rows]
        r = action_values(_Zero(), x, t, prev, grid)[:, p_idx]  # (K, 2, A)
        x_next = np.stack([_q_successors(xk, uk, grid, p.dt)[1] for xk, uk in zip(x, prev, strict=True)])
        dx = x_next - x[:, None, None, :]  # (K, 2, A, 4): the successors the exact Q was solved at
        lin = r + np.einsum("kiaj,kij->kia", dx, v["costate"][rows])
        srt = np.sort(exact, axis=-1)
        usable = v["q_certified"].all(axis=-1) & ((srt[..., -1] - srt[..., -2]) > Q_GAP)
        differ = (lin.argmax(-1) != exact.argmax(-1))[usable]
        print(f"{theta}: {100 * differ.mean():.1f} % of {usable.sum()} triples")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
