"""How well value networks do at the visited states: value, co-state and one-step-Q agreement with the equilibria."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.protocols import ValueSet
from agents.q_values import action_values
from intersection_env.game import free_value
from intersection_env.params import THETA_PAIRS, GameParams
from training.dataset.visited_store import load_visited_sets, shipped_visited_dir

__all__ = ["Q_GAP", "visited_accuracy"]

Q_GAP = 0.1
"""Q agreement counts only triples whose exact best and second-best Q differ by more than this."""


def _costates(value_set: ValueSet, theta: str, x: NDArray, t: NDArray) -> NDArray[np.float64]:
    """∇ₓV̂ of θ pair ``theta`` (N, 2, 4) by the value model's autograd API; NaN if the set has none."""
    try:
        model = value_set[theta]  # type: ignore[index]
        return np.asarray(model.costate(x, t), dtype=np.float64)
    except (TypeError, KeyError, AttributeError):
        return np.full((x.shape[0], 2, 4), np.nan)


def _pair_values(value_set: ValueSet, p: int, x: NDArray, t: NDArray) -> NDArray[np.float64]:
    """V̂ (N, 2) of the value set's θ pair number ``p`` at states x (N, 4), times t (N,) (one batched call)."""
    n_pairs = len(value_set.theta_pairs)
    x_all = np.ascontiguousarray(np.broadcast_to(x, (n_pairs, *x.shape)))
    t_all = np.ascontiguousarray(np.broadcast_to(t, (n_pairs, *t.shape)))
    return np.asarray(value_set.values(x_all, t_all), dtype=np.float64)[p]


def _rel(err: float, norm: float) -> float:
    return err / norm if norm > 0 else math.nan


def visited_accuracy(
    value_set: ValueSet,
    data_dir: str | os.PathLike | Sequence[str | os.PathLike] | None = None,
    params: GameParams | None = None,
) -> dict[str, dict[str, float]]:
    """Errors of ``value_set`` on the visited-state test set in ``data_dir``, keyed by θ pair; with several
    directories, on their pooled states and triples (:func:`load_visited_sets`), and each set's Q agreement
    beside (``visited_q_agreement_by_set``, ``n_q_triples_by_set``, keyed by directory name, or by path when
    two names coincide).

    Per θ pair (only certified solves are ground truth):

    - ``visited_value_rel_mae``: mean|V̂ − V| / mean|V| at the rollout states, pooled over both cars;
    - ``visited_costate_rel_err``: mean‖∇ₓV̂ − λ‖ / mean‖λ‖ there (NaN without a co-state API);
    - ``visited_free_value_violations``: share of (rollout state, car) pairs with V̂ᵢ > V_free,i
      (:func:`intersection_env.game.free_value`; no equilibrium value exceeds it);
    - ``visited_q_agreement``: share of (state, car) pairs whose network argmax over the grid
      (:func:`agents.q_values.action_values`) equals the exact argmax, over pairs with every
      exact Q certified and exact best − second best > :data:`Q_GAP`;
    - ``visited_q_regret_mean`` / ``visited_q_regret_max``: exact Q lost by the network's choice,
      Q(exact argmax) − Q(network argmax), over the same pairs (0 where they agree);
    - ``x0_value_rel_mae``: value relative MAE at the fresh initial states (t = 0);
    - counts ``n_states``, ``n_x0``, ``n_q_triples``.

    ``data_dir`` None: the shipped set (:func:`training.dataset.visited_store.shipped_visited_dir`).
    """
    params = params or value_set.params
    names = tuple(value_set.theta_pairs)
    if data_dir is None:
        data_dir = shipped_visited_dir()
    dirs = [data_dir] if isinstance(data_dir, (str, os.PathLike)) else list(data_dir)
    unique = len({Path(d).name for d in dirs}) == len(dirs)
    set_names = [Path(d).name if unique else str(d) for d in dirs]
    out: dict[str, dict[str, Any]] = {}
    for theta in THETA_PAIRS:
        if theta not in names or not all((Path(d) / f"{theta}.npz").is_file() for d in dirs):
            continue
        d = load_visited_sets(dirs, theta)
        p = names.index(theta)
        x, t, ok = d["x"], d["t"], d["certified"]
        v_hat = _pair_values(value_set, p, x, t)
        lam_hat = _costates(value_set, theta, x[ok], t[ok])
        lam = d["costate"][ok]
        x0, ok0 = d["x0"][d["x0_certified"]], d["x0_certified"]
        v0_hat = _pair_values(value_set, p, x0, np.zeros(len(x0))) if len(x0) else np.zeros((0, 2))

        rows = d["q_rows"]
        exact = d["q"]
        usable = d["q_certified"].all(axis=-1)  # (K, 2)
        srt = np.sort(exact, axis=-1)
        usable &= (srt[..., -1] - srt[..., -2]) > Q_GAP
        if rows.size:
            q_hat = action_values(value_set, x[rows], t[rows], d["prev_u"][rows], d["grid"], params)[:, p]
            chosen = np.argmax(q_hat, axis=-1)
            agree = chosen == np.argmax(exact, axis=-1)
            regret = exact.max(axis=-1) - np.take_along_axis(exact, chosen[..., None], axis=-1)[..., 0]
        else:
            agree = np.zeros((0, 2), dtype=bool)
            regret = np.zeros((0, 2))
        out[theta] = {
            "visited_value_rel_mae": _rel(
                float(np.abs(v_hat[ok] - d["value"][ok]).sum()), float(np.abs(d["value"][ok]).sum())
            ),
            "visited_costate_rel_err": _rel(
                float(np.linalg.norm(lam_hat - lam, axis=-1).sum()), float(np.linalg.norm(lam, axis=-1).sum())
            ),
            "visited_free_value_violations": float((v_hat > free_value(x, t, params)).mean()),
            "visited_q_agreement": float(agree[usable].mean()) if usable.any() else math.nan,
            "visited_q_regret_mean": float(regret[usable].mean()) if usable.any() else math.nan,
            "visited_q_regret_max": float(regret[usable].max()) if usable.any() else math.nan,
            "x0_value_rel_mae": _rel(
                float(np.abs(v0_hat - d["x0_value"][ok0]).sum()), float(np.abs(d["x0_value"][ok0]).sum())
            ),
            "n_states": int(ok.sum()),
            "n_x0": int(ok0.sum()),
            "n_q_triples": int(usable.sum()),
        }
        if len(dirs) > 1:
            in_set = [usable & (d["q_set"] == k)[:, None] for k in range(len(dirs))]
            out[theta]["visited_q_agreement_by_set"] = {
                name: float(agree[m].mean()) if m.any() else math.nan for name, m in zip(set_names, in_set, strict=True)
            }
            out[theta]["n_q_triples_by_set"] = {name: int(m.sum()) for name, m in zip(set_names, in_set, strict=True)}
    return out
