"""The points a value network is fitted to: splits, mirror cases, validation cases, weights and loss scales."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from intersection_env.game import first_to_zone, swap_state
from intersection_env.params import DEFAULT_PARAMS, GameParams, mirror_theta_pair, theta_pair
from training.dataset.format import TrajectoryData, load_splits
from training.value_nets.config import TrainConfig

__all__ = [
    "RESOLVED_GATE",
    "FitPoints",
    "case_branches",
    "case_split",
    "drop_resolved",
    "fit_points",
    "load_training_data",
    "mirror",
    "split_cases",
    "stored_test_split",
    "subset_points",
]

RESOLVED_GATE = 1e-6
"""Below this gate weight a point is "resolved" (see ``TrainConfig.drop_resolved``)."""


def split_cases(n_cases: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random partition of case indices 0..n_cases−1 into (train, validation), by case.

    At least one case stays in training; validation is empty when ``val_fraction`` is 0.
    """
    rng = np.random.default_rng(seed)
    order = rng.permutation(n_cases)
    n_val = min(round(val_fraction * n_cases), n_cases - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def case_split(case_id: str) -> str:
    """The split a case belongs to, from its id (``a_na/train_007`` → ``train``)."""
    return case_id.rsplit("/", 1)[-1].rsplit("_", 1)[0]


def _case_runs(case: np.ndarray) -> np.ndarray:
    """Start index of each case's run of points (the points of a case are contiguous), (K,)."""
    return np.flatnonzero(np.r_[True, case[1:] != case[:-1]])


def subset_points(
    data: TrajectoryData,
    cases: np.ndarray,
    stride: int = 1,
    split_weights: dict[str, float] | None = None,
    branches: np.ndarray | None = None,
) -> dict[str, torch.Tensor]:
    """Points of ``cases`` as float32 tensors; with ``stride`` > 1 only every stride-th point of each case.

    ``case_v2`` (float64) is each point's case scale (its mean ΣV²); ``split_w`` the weight of its case's split
    (``split_weights``, 1 for splits not named); with ``branches`` (per case, :func:`case_branches`) ``branch``
    its case's equilibrium branch and ``selected`` whether that equilibrium is the game's selection (a case solved
    for the other order, :attr:`~training.dataset.format.TrajectoryData.order`, fits its branch but is not selected).
    """
    mask = np.isin(data.case, cases)
    if stride > 1:
        starts = _case_runs(data.case)
        within = np.arange(len(data.case)) - np.repeat(starts, np.diff(np.r_[starts, len(data.case)]))
        mask &= within % stride == 0
    # each case's mean squared value (its scale), for the case balance
    counts = np.bincount(data.case, minlength=len(data.case_ids)).astype(np.float64)
    case_v2 = np.bincount(data.case, weights=(data.value.astype(np.float64) ** 2).sum(-1)) / np.maximum(counts, 1)
    weights = split_weights or {}
    by_case = np.array([float(weights.get(case_split(c), 1.0)) for c in data.case_ids])
    out = {
        "x": torch.as_tensor(data.x[mask], dtype=torch.float32),
        "t": torch.as_tensor(data.t[mask], dtype=torch.float32),
        "value": torch.as_tensor(data.value[mask], dtype=torch.float32),
        "costate": torch.as_tensor(data.costate[mask], dtype=torch.float32),
        "case_v2": torch.as_tensor(case_v2[data.case[mask]], dtype=torch.float64),
        "split_w": torch.as_tensor(by_case[data.case[mask]], dtype=torch.float64),
    }
    if branches is not None:
        out["branch"] = torch.as_tensor(branches[data.case[mask]], dtype=torch.int64)
        out["selected"] = torch.as_tensor(data.order[data.case[mask]] == 0)
    return out


def case_branches(data: TrajectoryData, params: GameParams = DEFAULT_PARAMS) -> np.ndarray:
    """The equilibrium branch of every case, (K,) int64: 0 when car 1 reaches the zone first, 1 when car 2 does.

    Read from the case's own trajectory (:func:`~intersection_env.game.first_to_zone`), so mirrored cases get the
    swapped branch.
    """
    out = np.zeros(len(data.case_ids), dtype=np.int64)
    starts = _case_runs(data.case)
    for lo, hi in zip(starts, np.r_[starts[1:], len(data.case)], strict=True):
        order = np.argsort(data.t[lo:hi], kind="stable")
        t, x = data.t[lo:hi][order].astype(np.float64), data.x[lo:hi][order].astype(np.float64)
        out[data.case[lo]] = int(first_to_zone(t, x, params)) - 1
    return out


def load_training_data(
    directory: str,
    theta: str,
    splits: tuple[str, ...],
    params: GameParams,
    certified_only: bool = True,
    value_gradient: bool = False,
) -> TrajectoryData:
    """The points of ``splits`` of θ pair ``theta``, in the order given (:func:`training.dataset.format.load_splits`);
    with ``value_gradient`` their ``costate`` holds the value gradients ∇ₓV
    (:func:`training.dataset.gradients.load_gradients`) instead of the co-states."""
    data = load_splits(directory, theta, splits, params, certified_only=certified_only)
    if value_gradient:
        from training.dataset.gradients import load_gradients

        data = replace(data, costate=load_gradients(directory, data))
    return data


def drop_resolved(batch: dict[str, torch.Tensor], params: GameParams) -> dict[str, torch.Tensor]:
    """The points of ``batch`` where the gate (1 − p1)(1 − p2) is at least :data:`RESOLVED_GATE`."""
    kappa = params.sigmoid_sharpness
    d = batch["x"][:, 0::2].double()
    gate = torch.sigmoid(-kappa * (d - params.zone_exit)).prod(-1)
    keep = gate >= RESOLVED_GATE
    return {k: v[keep] for k, v in batch.items()}


def mirror(data: TrajectoryData) -> TrajectoryData:
    """The same equilibria with the cars' names swapped: data of θ pair (θ1, θ2) become data of (θ2, θ1).

    x' = Px, V' = (V2, V1), λ'₁ = P λ₂, λ'₂ = P λ₁ with P the swap of the cars' state entries
    (:func:`~intersection_env.game.swap_state`; ∇ of V'ᵢ(x') = V_j(P x') is P ∇V_j: P is a permutation).
    The game is symmetric under this swap (same dynamics, rewards and zones per car), so these are exact
    equilibria too. Arrays keep their dtypes.
    """

    def swap(a: np.ndarray) -> np.ndarray:
        return swap_state(a).astype(a.dtype)

    return TrajectoryData(
        t=data.t,
        x=swap(data.x),
        costate=swap(data.costate[:, ::-1]),
        value=data.value[:, ::-1].copy(),
        case=data.case,
        case_ids=tuple(f"mirror:{c}" for c in data.case_ids),
        x0=swap(data.x0),
        certified=data.certified,
        t0=data.t0,
        order=np.where(data.order > 0, 3 - data.order, 0),
    )


@dataclass
class FitPoints:
    """The points of one run (:func:`fit_points`); each set maps ``x`` (N, 4), ``t``, ``value`` (N, 2),
    ``costate`` (N, 2, 4), ``branch``, ``selected`` and, when points are weighted, ``w`` to tensors."""

    train: dict[str, torch.Tensor]
    """Training points that are fitted (without the resolved ones when ``drop_resolved``)."""
    val: dict[str, torch.Tensor] | None
    """Validation points that decide which state is kept, likewise (None without validation cases)."""
    train_all: dict[str, torch.Tensor]
    """Every training point (the reported training accuracy)."""
    val_all: dict[str, torch.Tensor] | None
    """Every validation point."""
    scales: tuple[float, float]
    """(s_V², s_λ²): the weighted mean ΣV² and Σ‖λ‖² of the training points (each at least 1e-12)."""
    n_train_cases: int
    n_val_cases: int
    n_mirror_cases: int


def fit_points(
    config: TrainConfig,
    params: GameParams = DEFAULT_PARAMS,
    data: TrajectoryData | None = None,
    mirror_data: TrajectoryData | None = None,
) -> FitPoints:
    """The points :func:`training.value_nets.fit.train_value_model` fits for ``config``.

    ``data``: default the points of ``config.splits`` (:func:`load_training_data`). ``mirror_data``: extra
    training cases already mirrored into this θ pair; default, with ``config.mirror`` and an architecture that is
    not swap-symmetric, the mirrored splits of the mirror θ pair from ``config.data``.
    """
    if data is None:
        data = load_training_data(
            config.data, config.theta, config.splits, params, config.certified_only, config.value_gradient
        )
    arch = config.arch_config()
    train_cases, val_cases = split_cases(len(data.case_ids), config.val_fraction, config.seed)
    branches = case_branches(data, params)
    split_weights = config.split_weights
    train = subset_points(data, train_cases, config.time_stride, split_weights, branches)
    val = subset_points(data, val_cases, config.time_stride, split_weights, branches) if len(val_cases) else None
    n_mirror = 0
    # a mirror-symmetric network learns each case's mirror image from the case itself
    use_mirror = config.mirror and not arch.mirror
    if use_mirror and mirror_data is None and config.data:
        mirror_data = mirror(
            load_training_data(
                config.data,
                mirror_theta_pair(config.theta),
                config.splits,
                params,
                config.certified_only,
                config.value_gradient,
            )
        )
    if use_mirror and mirror_data is not None:
        # a self-mirror pair (a_a, na_na) would see its validation cases' mirror images: keep those out
        keep = np.arange(len(mirror_data.case_ids))
        if theta_pair(config.theta)[0] == theta_pair(config.theta)[1]:
            keep = train_cases
        extra = subset_points(mirror_data, keep, config.time_stride, split_weights, case_branches(mirror_data, params))
        train = {k: torch.cat([train[k], extra[k]]) for k in train}
        n_mirror = len(keep)
    case_v2, split_w = train.pop("case_v2"), train.pop("split_w")
    if val is not None:
        val_case_v2, val_split_w = val.pop("case_v2"), val.pop("split_w")
    if config.case_balance > 0 or split_weights:  # cases weigh by their own value scale and their split
        floor = float(case_v2.median())

        def raw_weight(v2: torch.Tensor, sw: torch.Tensor) -> torch.Tensor:
            return (v2 + floor) ** -config.case_balance * sw

        mean_inv = float(raw_weight(case_v2, split_w).mean())  # validation is weighted on the training scale
        train["w"] = (raw_weight(case_v2, split_w) / mean_inv).float()
        if val is not None:
            val["w"] = (raw_weight(val_case_v2, val_split_w) / mean_inv).float()
    w = train.get("w", torch.ones(train["t"].shape[0]))
    s_v2 = float(((train["value"] ** 2).sum(-1) * w).mean())
    s_l2 = float(((train["costate"] ** 2).sum((-1, -2)) * w).mean())
    train_all, val_all = train, val
    if config.drop_resolved:
        train = drop_resolved(train, params)
        val = drop_resolved(val, params) if val is not None else None
    return FitPoints(
        train=train,
        val=val,
        train_all=train_all,
        val_all=val_all,
        scales=(max(s_v2, 1e-12), max(s_l2, 1e-12)),
        n_train_cases=len(train_cases),
        n_val_cases=len(val_cases),
        n_mirror_cases=n_mirror,
    )


def stored_test_split(data: str | Path, theta: str, params: GameParams):
    """(test split, swapped): that of ``theta`` in ``data``, else its mirror pair's, ``swapped`` True (the lattice
    stores θ1 <= θ2; :func:`mirror` turns it into ``theta``'s)."""
    try:
        return load_splits(data, theta, ["test"], params), False
    except ValueError:
        return load_splits(data, mirror_theta_pair(theta), ["test"], params), True
