"""How far Pontryagin's co-states are from the value gradients in the Nash data set, per θ pair.

    python -m training gradients            # once: the value-gradient files (about 5 minutes)
    python benchmarks/value_gradient_gap.py [--data DIR]

Prints, pooled over every certified case of every split, Σ‖∇ₓV − λ‖ / Σ‖∇ₓV‖ over all points and over
the points before either car has left the zone, the same for the own-speed entries ∂V_i/∂v_i against
λ_i[v_i] (what a one-step decision hinges on), and the median ratio λ_i[v_i] / ∂V_i/∂v_i at the cases'
starts (docs/nash.md, "The value gradient is not the co-state").
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS
from training.dataset import default_data_dir, load_manifest, load_splits
from training.value_gradients import load_gradients


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Σ|a − b| / Σ|b| over the last axis' norms."""
    return float(np.linalg.norm(a - b, axis=-1).sum() / np.linalg.norm(b, axis=-1).sum())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(default_data_dir()), help="data set (default data/nash)")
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
