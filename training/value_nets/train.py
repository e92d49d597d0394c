"""Training of the value networks (docs/value_networks.md): ``python -m training train``.

Fits one network per θ pair on the certified training split of a Nash data set; the run's
:class:`TrainConfig` and metrics are saved beside the model (``<out>/<theta>.json``). The default
``--out`` is ``runs/value_nets`` under the current directory, never the shipped ``agents/models``;
a directory that already holds a model of the θ pair is refused unless ``--force`` is given. The
accuracy report and the closed-loop check are in :mod:`training.value_nets.report`.

Loss (the paper's Σ‖V̂ − V‖² + C·‖∇ₓV̂ − λ‖², made dimensionless)::

    L = mean_points Σᵢ (V̂ᵢ − Vᵢ)² / s_V²  +  C · mean_points Σᵢ ‖∇ₓV̂ᵢ − λᵢ‖² / s_λ²

with s_V² = mean Σᵢ Vᵢ² and s_λ² = mean Σᵢ ‖λᵢ‖² over the training points: without the scales
C = 1 would mean something different for every θ pair and unit choice. Optimiser: Adam (lr 0.01,
cosine decay, seeded minibatches) and then full-batch L-BFGS (strong-Wolfe line search) until the
step or wall-clock budget is spent; validation on held-out training *cases* (never points of a
case seen in training) decides early stopping and which state is kept. The training split of the
mirror θ pair, with the cars swapped (:func:`mirror`), is added by default. Points where a car has
already passed are left out of the fit (``drop_resolved``): the default network is the closed-form
free value there whatever its weights, so they only cost time (about two thirds of every trajectory).
C = 1 is the default (the paper's); the shipped models use C = 0.1 and weight the own-velocity co-states
5× (:data:`SHIPPED_SETTINGS`).

With the ``branched`` architecture each point fits the head of its own equilibrium branch (who reaches the
zone first on its trajectory, :func:`case_branches`), and a squared hinge, relu(S_own − S_other + margin)²
on the two heads' social penalties (scaled like the value term), makes that head the one the network selects.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from agents.value_net import (
    ARCH_PRESETS,
    MODEL_DIR,
    ArchConfig,
    Normalisation,
    ValueModel,
    ValueNetwork,
    free_value,
    gate_sharpness,
    model_path,
    swap_twin,
)
from intersection_env.game import first_to_zone, swap_state
from intersection_env.game import free_value as free_value_bound
from intersection_env.params import DEFAULT_PARAMS, GameParams, mirror_theta_pair, parse_theta_pair, theta_pair
from intersection_env.rewards import collision_term
from training.dataset.format import TrajectoryData, default_data_dir, load_splits
from training.errors import CLIError
from training.value_nets.report import _cli_thetas, accuracy

__all__ = [
    "DEFAULT_OUT",
    "SHIPPED_OVERRIDES",
    "SHIPPED_SETTINGS",
    "SHIPPED_TWINS",
    "TrainConfig",
    "TrainResult",
    "balanced_split_weights",
    "case_branches",
    "collocation_points",
    "hji_residual",
    "load_training_data",
    "mirror",
    "register",
    "run_train",
    "split_cases",
    "train_value_model",
]

DEFAULT_OUT = "runs/value_nets"
"""Default output directory of ``train`` (relative to the current directory; never the package's models)."""

SHIPPED_SETTINGS: dict[str, Any] = {
    "arch": "branched",
    "splits": ("train", "wide", "agg1", "agg2", "train_other"),
    "costate_weight": 0.1,
    "own_costate_weight": 5.0,
    "lbfgs_steps": 9000,
    "max_minutes": 9.5,
    "threads": 2,
    "case_balance": 0.5,
    "split_weights": {"train": 10.0, "train_other": 10.0},
    "time_stride": 3,
    "value_gradient": True,
}
"""How the shipped networks differ from the default :class:`TrainConfig` (``python -m training train --arch
branched --splits train wide agg1 agg2 train_other --value-gradient --costate-weight 0.1 --own-costate-weight 5
--lbfgs-steps 9000 --max-minutes 9.5 --threads 2 --case-balance 0.5 --split-weight train=10 train_other=10
--time-stride 3``, seeds 0, 1, 2; a_a and na_na use ``--arch branched_mirror``, a_na ``--swap-twin``,
:data:`SHIPPED_OVERRIDES`): the ``branched`` architecture (one head per equilibrium branch, so the value can jump
where the first car changes), the t = 0 grid, the wide split, two aggregation rounds (states the agents reach,
docs/value_networks.md) and the t = 0 grid's other-order equilibria next to the "who goes first" switch (``generate
--other-order train``: each head is fitted on both sides of the switch instead of extrapolating across it; weighted
like the grid). The gradients are fitted to the equilibria's value gradients ∇ₓV (``python -m training
gradients``), not their co-states: where the cars interact the other car's plan reacts to the state, so λ ≠ ∇ₓV,
and decisions compare values at neighbouring states; with these targets the value and gradient data agree, and
every error fell severalfold. C = 0.1, and each car's own-speed entry weighted 5× (what a one-step decision hinges
on); case balance 0.5 keeps the t = 0 grid's small values from being drowned by the aggregated ones, and the t = 0
grid's cases weigh 10× on top; every third point of each trajectory (0.03 s apart) makes each L-BFGS iteration 3×
cheaper. One run at a time on 2 threads, stopped by its 9.5-minute clock (the networks are still improving there:
compute is what they are short of), so retraining on another machine gives other weights of the same quality when
it is as fast, better ones when it is faster."""

SHIPPED_OVERRIDES: dict[str, dict[str, Any]] = {
    "a_a": {"arch": "branched_mirror"},
    "na_na": {
        "arch": "branched_mirror",
        "splits": ("train", "wide", "agg1", "agg2"),
        "split_weights": {"train": 10.0},
        "costate_weight": 1.0,
    },
    "a_na": {"swap_twin": True, "max_minutes": 19.0, "lbfgs_steps": 20000},
}
"""Per θ pair departures from :data:`SHIPPED_SETTINGS`: the pairs with θ1 = θ2 use the swap-symmetric
``branched_mirror`` architecture (with the 8-minute recipe before: test value a_a 2.8–3.0 % against 5.8–6.2 % with
``branched``, fresh x0 3.9–4.8 % against 7.0–9.2 %); a_na's run also writes na_a as its swap twin
(:data:`SHIPPED_TWINS`). ``--split-balance 1`` instead of the case balance and the 10× t = 0 grid gives the mixed
pairs better t = 0 values and worse decisions at the visited states, so they keep this recipe
(docs/value_networks.md). The a_na run writes two models, so it gets the clock of two: 19 minutes, 9.5 per model
(11 720–12 100 L-BFGS iterations; with 9.5 minutes test value 3.04–3.24 % against 2.81–3.16 %). na_na keeps its
networks trained without ``train_other``: with them (seed 0, measured) its test value 0.49 -> 0.50 %, fresh x0 1.04 ->
1.18 %, finer-set Q agreement 97.6 -> 95.2 %, i.e. no gain where its errors were the smallest already. na_na fits
the gradients with C = 1 instead of 0.1 (value-gradient targets agree with the values, so a larger weight no longer
pulls them apart): decisions at the visited states as good or better in every seed; a_a lost with it (seed 0,
docs/value_networks.md)."""

SHIPPED_TWINS: dict[str, str] = {"na_a": "a_na"}
"""Shipped models that are another pair's network read with the cars swapped (``swap_twin``), by the pair trained."""


@dataclass
class TrainConfig:
    """Hyper-parameters of one value-network training run (saved beside the model)."""

    theta: str = "a_a"
    """θ pair to train: any spelling :func:`~intersection_env.params.parse_theta_pair` accepts, kept as its name."""
    data: str = str(default_data_dir())
    """Directory of the Nash data set."""
    out: str = DEFAULT_OUT
    """Directory to write ``<theta>.pt`` and ``<theta>.json`` to."""
    arch: str = "bounded"
    """Architecture preset: ``bounded`` (V̂ ≤ V_free by construction), ``branched`` (bounded, one head per
    equilibrium branch: the shipped models'), ``default`` (the earlier shipped models') or ``paper`` (see
    agents.value_net.ARCH_PRESETS)."""
    hidden: int | None = None
    """Override the preset's hidden width (None: keep the preset)."""
    costate_weight: float = 1.0
    """C: weight of the normalised co-state error against the normalised value error (the paper's 1; the
    shipped models use 0.1, see :data:`SHIPPED_SETTINGS`)."""
    own_costate_weight: float = 1.0
    """Extra weight of each car's own-velocity co-state λ1[v1], λ2[v2] in the co-state error (1 = the paper's
    plain ‖∇ₓV̂ − λ‖²): the controls are made of exactly these, u_i = λ_i[v_i]/2, so argmax-Q play hinges on them."""
    value_gradient: bool = False
    """Fit ∇ₓV̂ to the equilibria's value gradients ∇ₓV (``python -m training gradients``) instead of their
    co-states λ: in this game they differ where the cars interact (the other car's plan reacts to the state),
    and decisions compare values at neighbouring states, i.e. use ∇ₓV (docs/value_networks.md)."""
    lr: float = 0.01
    """Adam learning rate at the start."""
    lr_final_fraction: float = 0.01
    """The cosine schedule ends at lr · this."""
    epochs: int = 1000
    """Maximum number of Adam steps (minibatches of ``batch_size`` points)."""
    lbfgs_steps: int = 1500
    """L-BFGS iterations (strong-Wolfe line search, full batch) after Adam, to polish the fit; 0 = none."""
    batch_size: int = 4096
    """Points per Adam minibatch (drawn with the seeded generator); 0 = full batch."""
    val_fraction: float = 0.15
    """Fraction of the training *cases* held out for validation and early stopping."""
    val_every: int = 20
    """Evaluate the validation loss every this many steps."""
    patience: int = 1000
    """Stop after this many steps without a better validation loss."""
    max_minutes: float = 4.5
    """Wall-clock budget of Adam + L-BFGS [min]; whichever limit comes first ends the run."""
    seed: int = 0
    """Seed of the weight initialisation, validation split and minibatch order."""
    threads: int = 1
    """torch CPU threads: 1 when runs share the machine (aggregation rounds, benchmarks run side by side); the
    shipped runs use 2 on 2 idle cores, one at a time (one full L-BFGS evaluation 1.7× faster)."""
    certified_only: bool = True
    """Train only on cases certified as equilibria."""
    mirror: bool = True
    """Add the training cases of the mirror θ pair (θ2, θ1) with the cars swapped (:func:`mirror`): exact
    equilibria of this pair that fill in the other side of the offset training grid (never the test split)."""
    time_stride: int = 1
    """Fit every this-many-th point of each trajectory (the data step is 0.01 s: neighbours are nearly the same
    point, so a stride of 2–3 loses little and makes every step faster); ``value-report`` uses every test
    point."""
    splits: tuple[str, ...] = ("train",)
    """Splits of the data set to train on, concatenated (:func:`load_training_data`); the mirror cases are added
    for every one of them."""
    case_balance: float = 0.0
    """p: weight every point by (m_c + m̃)^−p, m_c the mean ΣV² of its case and m̃ the median over the cases,
    normalised to mean 1. p = 1 makes each trajectory count by its relative error, so the t = 0 grid's cases
    (|V| ~ 6) are not drowned by the wide and aggregated starts (|V| ~ 60, up to 3000 with both cars in the
    zone); 0 (default) weighs every point the same (the shipped networks' loss)."""
    split_weights: dict[str, float] = field(default_factory=dict)
    """Extra weight of every point of a split's cases, by split name (``{"train": 10}``: the t = 0 grid's
    trajectories count ten times; 1 for splits not named), on top of ``case_balance``; weights are normalised to
    mean 1 over the training points, and validation points are weighted alike."""
    split_balance: float = 0.0
    """q: weight every point of a split by (m_s)^−q on top of ``split_weights``, m_s the mean ΣV² over the
    split's training points. q = 1 makes each split count by its own relative error: the t = 0 grid (mean V²
    ~ 10²) and the wide and aggregated starts (~10⁵, where the visited states' large values are) then weigh
    alike, while within a split every point weighs the same (what a pooled error over a set of states asks
    for); 0 (default): no split factor."""
    swap_twin: bool = False
    """(θ1 ≠ θ2) also write the model of the mirror pair (θ2, θ1): the same network read with the cars swapped
    (:func:`agents.value_net.swap_twin`). Swapping the cars maps one pair's game onto the other's, so with
    ``mirror`` both pairs' networks would be fitted to the same points; one run then serves both, and they agree
    exactly (V̂_(θ2,θ1)(x) = swap V̂_(θ1,θ2)(swap x))."""
    hji_weight: float = 0.0
    """W: weight of the normalised HJI residual on collocation points (:func:`hji_residual`; 0 = none)."""
    weight_decay: float = 0.0
    """λ: adds λ·Σ w² over the network's weight matrices (not its biases) to the training loss (0 = none); the
    validation loss that picks the kept state is the supervised one."""
    collocation: int = 2048
    """Number of collocation points of the HJI term (:func:`collocation_points`, drawn once, seeded)."""
    drop_resolved: bool = True
    """With ``unresolved`` gating, leave out points where the learnt part's gate
    (1 − p1)(1 − p2) is below 1e-6: there V̂ is the closed-form free value (or its shift) whatever the
    weights, so those points add cost to every step but nothing to the gradient (about two thirds of each
    trajectory, after a car has passed)."""

    def __post_init__(self) -> None:
        self.theta = parse_theta_pair(self.theta)[0]
        if self.arch not in ARCH_PRESETS:
            raise ValueError(f"unknown arch {self.arch!r}; accepted: {', '.join(ARCH_PRESETS)}")
        th = theta_pair(self.theta)
        if self.swap_twin and th[0] == th[1]:
            raise ValueError(f"swap_twin needs a θ pair with θ1 ≠ θ2 (a_na, na_a); {self.theta} is its own mirror pair")
        if ARCH_PRESETS[self.arch].mirror and th[0] != th[1]:
            raise ValueError(
                f"arch {self.arch!r} is swap-symmetric and needs a θ pair with θ1 = θ2 (a_a, na_na); got {self.theta}"
            )
        for name in ("case_balance", "split_balance"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {getattr(self, name)})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1) (got {self.val_fraction})")
        for name in ("epochs", "val_every", "patience", "threads", "time_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 (got {getattr(self, name)})")
        if self.batch_size < 0 or self.lr <= 0 or self.costate_weight < 0 or self.max_minutes <= 0:
            raise ValueError("batch_size >= 0, lr > 0, costate_weight >= 0 and max_minutes > 0 are required")
        if not (math.isfinite(self.own_costate_weight) and self.own_costate_weight > 0):
            raise ValueError(f"own_costate_weight must be a finite number > 0 (got {self.own_costate_weight})")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be a finite number >= 0 (got {self.weight_decay})")
        if not (math.isfinite(self.hji_weight) and self.hji_weight >= 0) or self.collocation < 1:
            raise ValueError(
                f"hji_weight must be a finite number >= 0 and collocation >= 1 (got {self.hji_weight}, "
                f"{self.collocation})"
            )
        self.splits = (self.splits,) if isinstance(self.splits, str) else tuple(self.splits)
        if not self.splits:
            raise ValueError("splits must name at least one split of the data set (e.g. train)")
        self.split_weights = _split_weights(self.split_weights)

    def arch_config(self) -> ArchConfig:
        """The architecture this run trains."""
        preset = ARCH_PRESETS[self.arch]
        if self.hidden is None:
            return preset
        return ArchConfig(**{**preset.to_dict(), "hidden": int(self.hidden)})


@dataclass
class TrainResult:
    """Outcome of :func:`train_value_model`."""

    model: ValueModel
    metrics: dict[str, Any] = field(default_factory=dict)


def split_cases(n_cases: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random partition of case indices 0..n_cases−1 into (train, validation), by case.

    At least one case stays in training; validation is empty when ``val_fraction`` is 0.
    """
    rng = np.random.default_rng(seed)
    order = rng.permutation(n_cases)
    n_val = min(round(val_fraction * n_cases), n_cases - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def _split_weights(value: Any) -> dict[str, float]:
    """Validate ``TrainConfig.split_weights``: split name → finite weight > 0."""
    items = dict(value).items() if value else ()
    out = {}
    for name, w in items:
        w = float(w)
        if not isinstance(name, str) or not name or not (math.isfinite(w) and w > 0):
            raise ValueError(f"split_weights must map split names to finite weights > 0 (got {name!r}: {w})")
        out[name] = w
    return out


def case_split(case_id: str) -> str:
    """The split a case belongs to, from its id (``a_na/train_007`` → ``train``)."""
    return case_id.rsplit("/", 1)[-1].rsplit("_", 1)[0]


def _case_runs(case: np.ndarray) -> np.ndarray:
    """Start index of each case's run of points (the points of a case are contiguous), (K,)."""
    return np.flatnonzero(np.r_[True, case[1:] != case[:-1]])


def _subset(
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
    # each case's mean squared value (its scale), for balance_cases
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


def balanced_split_weights(
    data: TrajectoryData, cases: np.ndarray, split_weights: dict[str, float], power: float
) -> dict[str, float]:
    """``split_weights`` (split name → weight) times (m_s)^−power for every split of ``cases``, m_s the mean ΣV²
    over the split's points of those cases (:attr:`TrainConfig.split_balance`); unchanged when ``power`` is 0.

    The factors are divided by the largest one (the split with the smallest m_s keeps its weight).
    """
    if power == 0:
        return dict(split_weights)
    names = np.array([case_split(c) for c in data.case_ids])
    v2 = (data.value.astype(np.float64) ** 2).sum(-1)
    in_cases = np.isin(data.case, cases)
    scale = {s: float(v2[in_cases & (names[data.case] == s)].mean()) for s in sorted(set(names[cases]))}
    low = min(scale.values())
    return {s: float(split_weights.get(s, 1.0)) * (m / low) ** -power for s, m in scale.items()}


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


def costate_weights(own: float) -> torch.Tensor:
    """Weights (2, 4) of the squared co-state errors: ``own`` on λ1[v1] and λ2[v2], 1 elsewhere."""
    w = torch.ones(2, 4)
    w[0, 1] = w[1, 3] = own
    return w


def weight_penalty(net: ValueNetwork, weight_decay: float) -> torch.Tensor | float:
    """weight_decay · Σ w² over ``net``'s weight matrices (biases are free); 0.0 when weight_decay is 0."""
    if not weight_decay:
        return 0.0
    return weight_decay * sum((w * w).sum() for w in net.weights)


def _loss(
    net: ValueNetwork,
    batch: dict[str, torch.Tensor],
    s_v2: float,
    s_l2: float,
    c: float,
    create_graph: bool,
    own_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    w = batch.get("w")  # per-point weights (case_balance), mean 1 over the training points
    hinge = None
    if net.arch.branches:
        v, lam, hinge = _branch_fit(net, batch, create_graph)
    else:
        v, lam = net.value_and_costate(batch["x"], batch["t"], create_graph=create_graph)
    ev = ((v - batch["value"]) ** 2).sum(-1)
    sq = (lam - batch["costate"]) ** 2
    if own_weight != 1.0:
        sq = sq * costate_weights(own_weight)
    el = sq.sum((-1, -2))
    if w is not None:
        ev, el = ev * w, el * w
    lv = ev.mean() / s_v2
    ll = el.mean() / s_l2
    if hinge is None:
        return lv + c * ll, lv, ll
    lb = (hinge * w if w is not None else hinge).mean() / s_v2
    return lv + c * ll + lb, lv, ll


def _objective(net, batch, scales, config, hji=None):
    """What both optimisers minimise on ``batch``: the supervised loss (:func:`_loss`, with graph), the weight
    penalty and W·HJI; returns (total, value loss, co-state loss, HJI loss or None)."""
    loss, lv, ll = _loss(net, batch, scales[0], scales[1], config.costate_weight, True, config.own_costate_weight)
    loss = loss + weight_penalty(net, config.weight_decay)
    lh = hji(net) if hji is not None else None
    if lh is not None:
        loss = loss + hji.weight * lh
    return loss, lv, ll, lh


BRANCH_MARGIN = 10.0
"""The other branch's social penalty must exceed the data's branch by this many ``branch_width``s (w ≥ 0.99995)."""


def _branch_fit(net: ValueNetwork, batch: dict[str, torch.Tensor], create_graph: bool):
    """Values (N, 2) and co-states (N, 2, 4) of each point's own branch (``batch["branch"]``), and the squared hinge
    (N,) that makes that branch the one the network selects: relu(S_own − S_other + margin)², S the social penalty
    (0 at points of equilibria the game does not select, ``batch["selected"]``)."""
    idx = batch["branch"]
    v, lam, social = net.branch_value_and_costate(batch["x"], batch["t"], idx, create_graph)
    rows = torch.arange(idx.shape[0])
    hinge = torch.relu(social[rows, idx] - social[rows, 1 - idx] + BRANCH_MARGIN * net.arch.branch_width) ** 2
    if "selected" in batch:
        hinge = hinge * batch["selected"]
    return v, lam, hinge


# ------------------------------------------------------------------------ HJI residual
def hji_residual(
    value_fn,
    x: torch.Tensor,
    t: torch.Tensor,
    theta,
    params: GameParams = DEFAULT_PARAMS,
    create_graph: bool = False,
    collision: torch.Tensor | None = None,
) -> torch.Tensor:
    """Residual of the HJI equation of both cars at states x (N, 4) [m, m/s] and times t (N,) [s], (N, 2).

    rᵢ = ∂Vᵢ/∂t + λᵢ[d1]·v1 + λᵢ[v1]·u1* + λᵢ[d2]·v2 + λᵢ[v2]·u2* − (uᵢ*)² − b·C(x; θ),
    u_k* = clip(λ_k[v_k]/2, u_min, u_max), λ_k = ∇ₓV_k (autograd; ``create_graph`` to train through it),
    for ``value_fn(x, t) -> (N, 2)`` any differentiable torch function (a :class:`ValueNetwork`). Zero where
    the value is the game's and differentiable (docs/value_networks.md, "HJI"); across the "who goes first"
    switch the value jumps and the equation holds on each side only. ``collision`` (N,): b·C precomputed
    (it does not depend on the network), default from :func:`intersection_env.rewards.collision_term`.
    """
    if collision is None:
        bc = params.collision_weight * collision_term(x.detach().cpu().double().numpy(), np.asarray(theta), params)
        collision = torch.as_tensor(bc, dtype=x.dtype)
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        t = t.detach().requires_grad_(True)
        v = value_fn(x, t)
        grads = [
            torch.autograd.grad(v[:, i].sum(), (x, t), create_graph=create_graph, retain_graph=True) for i in (0, 1)
        ]
    lam = torch.stack([g[0] for g in grads], dim=1)  # (N, 2, 4)
    v_t = torch.stack([g[1] for g in grads], dim=1)  # (N, 2)
    u = torch.clamp(torch.stack([lam[:, 0, 1], lam[:, 1, 3]], dim=-1) / 2.0, params.u_min, params.u_max)
    drift = torch.stack([x[:, 1], u[:, 0], x[:, 3], u[:, 1]], dim=-1)  # ẋ = (v1, u1, v2, u2)
    return v_t + (lam * drift[:, None, :]).sum(-1) - u * u - collision[:, None]


COLLOCATION_SPEEDS = (15.0, 25.0)
"""Speed range of the collocation points [m/s] (what the evaluation rollouts reach)."""
COLLOCATION_PAST_EXIT = 5.0
"""Collocation positions run from 15 m to this far past the zone exit [m]."""


def collocation_points(
    n: int, generator: torch.Generator, params: GameParams = DEFAULT_PARAMS
) -> tuple[torch.Tensor, torch.Tensor]:
    """n uniform collocation points over the domain the agents look at: (x (n, 4), t (n,)), float32.

    Positions in [15 m, zone exit + :data:`COLLOCATION_PAST_EXIT`], speeds in :data:`COLLOCATION_SPEEDS`,
    t in [0, T]; drawn from ``generator`` only.
    """
    lo = torch.tensor([15.0, COLLOCATION_SPEEDS[0], 15.0, COLLOCATION_SPEEDS[0]])
    hi = torch.tensor([params.zone_exit + COLLOCATION_PAST_EXIT, COLLOCATION_SPEEDS[1]] * 2)
    x = lo + (hi - lo) * torch.rand(n, 4, generator=generator)
    t = params.horizon * torch.rand(n, generator=generator)
    return x, t


class _HJITerm:
    """The HJI loss term W · mean Σᵢ rᵢ² / s_r² on a fixed collocation set, s_r² = s_V²/T² (dimensionless)."""

    def __init__(self, config: TrainConfig, params: GameParams, s_v2: float) -> None:
        self.weight = config.hji_weight
        self.params = params
        self.theta = theta_pair(config.theta)
        gen = torch.Generator().manual_seed(config.seed)
        self.x, self.t = collocation_points(config.collocation, gen, params)
        bc = params.collision_weight * collision_term(self.x.double().numpy(), np.asarray(self.theta), params)
        self.collision = torch.as_tensor(bc, dtype=torch.float32)
        self.scale = max(s_v2 / params.horizon**2, 1e-12)

    def __call__(self, net: ValueNetwork, create_graph: bool = True) -> torch.Tensor:
        r = hji_residual(net, self.x, self.t, self.theta, self.params, create_graph, self.collision)
        return (r * r).sum(-1).mean() / self.scale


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


RESOLVED_GATE = 1e-6
"""Below this gate weight a point is "resolved" (see ``TrainConfig.drop_resolved``)."""


def _drop_resolved(batch: dict[str, torch.Tensor], params: GameParams, arch: ArchConfig) -> dict[str, torch.Tensor]:
    """The points of ``batch`` where the ``unresolved`` gate (1 − p1)(1 − p2) is at least ``RESOLVED_GATE``."""
    kappa = gate_sharpness(arch, params)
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


def train_value_model(
    config: TrainConfig,
    params: GameParams = DEFAULT_PARAMS,
    data: TrajectoryData | None = None,
    progress: bool = True,
    mirror_data: TrajectoryData | None = None,
) -> TrainResult:
    """Fit the value network of ``config.theta`` (does not save; see :func:`run_train`).

    Parameters
    ----------
    config : TrainConfig
        The run's hyper-parameters.
    params : GameParams
        Game constants; the data set must have been made under them.
    data : TrajectoryData, optional
        Training points; default the points of ``config.splits`` (:func:`load_training_data`).
    mirror_data : TrajectoryData, optional
        Extra training cases already mirrored into this θ pair (see :func:`mirror`); default, when
        ``config.mirror``, the mirrored training split of the mirror θ pair (θ2, θ1) from ``config.data``.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    TrainResult
        The model (best validation state) and metrics: losses, the test metrics of
        docs/value_networks.md on the training and validation points, steps, seconds.
    """
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    if data is None:
        data = load_training_data(
            config.data, config.theta, config.splits, params, config.certified_only, config.value_gradient
        )
    arch = config.arch_config()
    train_cases, val_cases = split_cases(len(data.case_ids), config.val_fraction, config.seed)
    branches = case_branches(data, params) if arch.branches else None
    split_weights = balanced_split_weights(data, train_cases, config.split_weights, config.split_balance)
    train = _subset(data, train_cases, config.time_stride, split_weights, branches)
    val = _subset(data, val_cases, config.time_stride, split_weights, branches) if len(val_cases) else None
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
        mirror_branches = case_branches(mirror_data, params) if arch.branches else None
        extra = _subset(mirror_data, keep, config.time_stride, split_weights, mirror_branches)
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
    scales = (max(s_v2, 1e-12), max(s_l2, 1e-12))
    train_full, val_full = train, val
    if config.drop_resolved and arch.gating == "unresolved":
        train = _drop_resolved(train, params, arch)
        val = _drop_resolved(val, params, arch) if val is not None else None
    target = train["value"].numpy().astype(np.float64)
    if arch.bounded:  # the experts fit the penalty V_free − V ≥ 0; scale their outputs to it
        target = free_value_bound(train["x"].numpy(), train["t"].numpy(), params) - target
    elif arch.baseline:  # the experts fit the residual; scale their outputs to it
        target = target - free_value(train["x"].numpy(), train["t"].numpy(), params)
    weights = train["w"].numpy() if "w" in train else None
    norm = Normalisation.fit(train["x"].numpy(), train["t"].numpy(), target, arch.output, arch.bounded, weights)
    gen = torch.Generator().manual_seed(config.seed)
    theta = theta_pair(config.theta)
    budget = 60.0 * config.max_minutes
    n = int(train["t"].shape[0])
    net = ValueNetwork(theta, params, arch, norm, generator=gen)
    hji = _HJITerm(config, params, scales[0]) if config.hji_weight > 0 else None
    metrics: dict[str, Any] = _fit_values(
        net, train, val, scales, config, gen, start + budget, config.theta, progress, hji
    )
    model = ValueModel(config.theta, net)
    metrics |= {
        "train_seconds": time.perf_counter() - start,
        "n_train_cases": len(train_cases),
        "n_val_cases": len(val_cases),
        "n_mirror_cases": n_mirror,
        "n_train_points": int(train_full["t"].shape[0]),
        "n_fit_points": n,
        "loss_scales": {"s_v2": scales[0], "s_lambda2": scales[1]},
        "train": _accuracy_tensors(model, train_full),
    }
    if val_full is not None:
        metrics["val"] = _accuracy_tensors(model, val_full)
    model.metadata = {"train_config": asdict(config), "metrics": metrics}
    return TrainResult(model, metrics)


def _fit_values(net, train, val, scales, config, gen, deadline, desc, progress, hji=None) -> dict[str, Any]:
    """Adam (cosine lr, seeded minibatches) then full-batch L-BFGS on the value + C·co-state (+ W·HJI) loss,
    until ``config`` limits or the wall-clock ``deadline``; leaves ``net`` at its best validation state (the
    validation loss is the supervised one: the PDE term shapes the fit, the data decide which state is kept)."""
    s_v2, s_l2 = scales
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    lr_min = config.lr * config.lr_final_fraction
    n = train["t"].shape[0]
    best = (math.inf, None, 0)
    history: list[dict[str, float]] = []
    bar = tqdm(range(config.epochs), desc=f"train {desc}", disable=not progress, file=sys.stderr)
    step = 0
    stop_reason = "epochs"
    for step in bar:
        frac = step / max(config.epochs - 1, 1)
        for group in opt.param_groups:
            group["lr"] = lr_min + 0.5 * (config.lr - lr_min) * (1.0 + math.cos(math.pi * frac))
        if config.batch_size and config.batch_size < n:
            idx = torch.randint(0, n, (config.batch_size,), generator=gen)
            batch = {k: v[idx] for k, v in train.items()}
        else:
            batch = train
        opt.zero_grad(set_to_none=True)
        loss, lv, ll, lh = _objective(net, batch, scales, config, hji)
        if torch.isfinite(loss):  # a minibatch whose loss or gradient is not finite is skipped, never applied
            loss.backward()
            if _finite_grads(net):
                opt.step()
        last = step % config.val_every == 0 or step == config.epochs - 1
        if last:
            if val is not None:
                vl = _loss(net, val, s_v2, s_l2, config.costate_weight, False, config.own_costate_weight)[0]
                vloss = float(vl.detach())
            else:
                vloss = float(loss.detach())
            history.append(
                {
                    "step": step,
                    "loss": float(loss.detach()),
                    "value_loss": float(lv.detach()),
                    "costate_loss": float(ll.detach()),
                    **({"hji_loss": float(lh.detach())} if lh is not None else {}),
                    "val_loss": vloss,
                }
            )
            if vloss < best[0]:
                best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()}, step)
            bar.set_postfix(loss=f"{float(loss.detach()):.2e}", val=f"{vloss:.2e}", best=f"{best[0]:.2e}")
            if step - best[2] >= config.patience:
                stop_reason = "early stopping"
                break
        if time.perf_counter() > deadline:
            stop_reason = "time budget"
            break
    bar.close()
    if best[1] is not None:
        net.load_state_dict(best[1])
    lbfgs_done = 0
    if config.lbfgs_steps and stop_reason != "time budget":
        best, lbfgs_done, lbfgs_stop = _polish_lbfgs(
            net, train, val, scales, config, best, deadline, history, progress, hji
        )
        if lbfgs_stop is not None:
            stop_reason = lbfgs_stop
    if best[1] is not None:
        net.load_state_dict(best[1])
    return {
        "steps": step + 1,
        "lbfgs_steps": lbfgs_done,
        "best_step": best[2],  # Adam step of the kept state; negative: after that many L-BFGS iterations
        "best_val_loss": best[0],
        "stop_reason": stop_reason,
        "history": history[-50:],
    }


LBFGS_RESTARTS = 3
"""How often L-BFGS restarts from the best state, with its step halved, after a chunk ends non-finite."""
LBFGS_OVERFLOW_LOSS = 1e30
"""What the L-BFGS closure reports for a trial point whose loss is not finite."""


def _finite_grads(net: torch.nn.Module) -> bool:
    return all(bool(torch.isfinite(p.grad).all()) for p in net.parameters() if p.grad is not None)


def _polish_lbfgs(net, train, val, scales, config, best, deadline, history, progress, hji=None):
    """Full-batch L-BFGS after Adam, in chunks of ``val_every`` iterations with a validation check each.

    A trial point whose loss or gradient is not finite is reported to the line search as
    :data:`LBFGS_OVERFLOW_LOSS` without slope, so the search shrinks the step. A chunk that still ends with
    a non-finite loss or non-finite weights is undone: the net goes back to the best state so far and L-BFGS
    starts afresh with half the step, at most :data:`LBFGS_RESTARTS` times. Returns ``(best, iterations,
    reason)``, ``reason`` None when the iterations ran out as configured.
    """
    s_v2, s_l2 = scales
    c = config.costate_weight

    def new_optimiser(lr: float) -> torch.optim.LBFGS:
        return torch.optim.LBFGS(
            net.parameters(), lr=lr, max_iter=config.val_every, history_size=50, line_search_fn="strong_wolfe"
        )

    def closure():
        opt.zero_grad(set_to_none=True)
        loss = _objective(net, train, scales, config, hji)[0]
        if torch.isfinite(loss):
            loss.backward()
            if _finite_grads(net):
                return loss
        # a trial point of the line search whose loss or gradient is not finite: a huge loss with no slope makes
        # the strong-Wolfe search shrink the step (its sufficient-decrease test fails) instead of taking NaN
        opt.zero_grad(set_to_none=True)
        return loss.new_tensor(LBFGS_OVERFLOW_LOSS)

    lr, restarts, reason = 1.0, 0, None
    opt = new_optimiser(lr)
    done = 0
    bar = tqdm(total=config.lbfgs_steps, desc=f"L-BFGS {config.theta}", disable=not progress, file=sys.stderr)
    while done < config.lbfgs_steps:
        if time.perf_counter() >= deadline:
            reason = f"time budget after {done} L-BFGS iterations"
            break
        loss = float(opt.step(closure).detach())
        done += config.val_every
        bar.update(config.val_every)
        weights_ok = all(bool(torch.isfinite(p).all()) for p in net.parameters())
        if not (math.isfinite(loss) and weights_ok):
            if best[1] is not None:
                net.load_state_dict(best[1])
            if restarts == LBFGS_RESTARTS:
                what = "weights" if math.isfinite(loss) else "loss"
                reason = f"L-BFGS non-finite {what} after {done} iterations ({restarts} restarts)"
                break
            restarts += 1
            lr *= 0.5
            opt = new_optimiser(lr)
            history.append({"step": -done, "loss": None, "val_loss": None, "lbfgs_restart_lr": lr})
            continue
        if val is not None:
            vloss = float(_loss(net, val, s_v2, s_l2, c, False, config.own_costate_weight)[0].detach())
        else:
            vloss = loss
        history.append({"step": -done, "loss": loss, "val_loss": vloss})
        bar.set_postfix(loss=f"{loss:.2e}", val=f"{vloss:.2e}", best=f"{best[0]:.2e}")
        if vloss < best[0]:
            best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()}, -done)
    bar.close()
    return best, done, reason


def _accuracy_tensors(model: ValueModel, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    if "selected" in batch:  # the network's value is the selected equilibrium's: compare it with those only
        batch = {k: v[batch["selected"]] for k, v in batch.items()}
    return accuracy(model, batch["x"].numpy(), batch["t"].numpy(), batch["value"].numpy(), batch["costate"].numpy())


def run_model_paths(theta: str, out: str | Path, twin: bool) -> list[Path]:
    """The model files a training run of θ pair ``theta`` writes into ``out``: ``<theta>.pt``, and with ``twin``
    (``TrainConfig.swap_twin``) its mirror pair's after it (:func:`agents.value_net.model_path`)."""
    names = [theta] + ([mirror_theta_pair(theta)] if twin else [])
    return [model_path(name, out) for name in names]


def run_train(
    config: TrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True, force: bool = False
) -> TrainResult:
    """Train and save ``<config.out>/<theta>.pt`` (+ ``.json`` with config and metrics), and with
    ``config.swap_twin`` the mirror pair's ``<twin>.pt`` beside it (:func:`~intersection_env.params.mirror_theta_pair`).

    An existing file is replaced only with ``force``; otherwise ``FileExistsError`` before training.
    """
    paths = run_model_paths(config.theta, config.out, config.swap_twin)
    for path in paths:
        if path.exists() and not force:
            raise FileExistsError(f"{path} already holds a model of {path.stem}; pass force=True to replace it")
    result = train_value_model(config, params, progress=progress)
    result.model.save(paths[0])
    if config.swap_twin:
        swap_twin(result.model).save(paths[1])
    return result


# ------------------------------------------------------------------------ command line
def _split_weight_arg(text: str) -> tuple[str, float]:
    """``SPLIT=W`` → (name, W); which weights are accepted is :class:`TrainConfig`'s to say."""
    name, sep, weight = text.partition("=")
    try:
        if sep and name:
            return name, float(weight)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected SPLIT=W with W a number, e.g. train=10 (got {text!r})")


def _cmd_train(args: argparse.Namespace) -> int:
    thetas = _cli_thetas(args.theta)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file; give a directory for the <theta>.pt models")
    twins = bool(args.swap_twin)
    overrides = {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name, None) is not None}
    todo: list[TrainConfig] = []
    for theta in thetas:  # every refusal before any training
        if twins and mirror_theta_pair(theta) in [c.theta for c in todo]:
            continue  # one run writes both
        try:
            config = TrainConfig(**{**overrides, "theta": theta})
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        paths = run_model_paths(config.theta, out, twins)
        there = [p for p in paths if p.exists()]
        if there and args.skip_existing and len(there) == len(paths):
            print(f"{config.theta}: {', '.join(map(str, there))} exist(s), skipped (--skip-existing)")
        elif there and not args.force:
            raise CLIError(
                f"{there[0]} already holds a model; pass --force to replace it"
                + ("" if twins else ", --skip-existing to keep it")
                + ", or another --out"
            )
        else:
            todo.append(config)
    for config in todo:
        try:
            result = run_train(config, progress=not args.no_progress, force=True)
        except (ValueError, FileNotFoundError) as exc:
            raise CLIError(str(exc)) from None
        m = result.metrics
        val = m.get("val", m["train"])
        paths = run_model_paths(config.theta, config.out, twins)
        twin = f" and {paths[1]} (its swap twin)" if twins else ""
        print(
            f"{config.theta}: {m['train_seconds']:.0f} s, {m['steps']} steps ({m['stop_reason']}), validation "
            f"value rel MAE {100 * val['value_rel_mae']:.2f} %, co-state rel err "
            f"{100 * val['costate_rel_err']:.2f} % -> {paths[0]}{twin}"
        )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train``."""
    p = subparsers.add_parser("train", help="train the value networks on a Nash data set")
    p.add_argument(
        "--theta",
        action="append",
        help="θ pair: a name (a_na), two names (a,na) or two numbers (1,5); repeatable; default all four",
    )
    p.add_argument(
        "--data", default=str(default_data_dir()), help="Nash data-set directory (default: the shipped data/nash)"
    )
    p.add_argument(
        "--out",
        default=DEFAULT_OUT,
        help=f"output directory (default {DEFAULT_OUT}; the shipped models are in {MODEL_DIR})",
    )
    p.add_argument(
        "--arch",
        choices=tuple(ARCH_PRESETS),
        default=TrainConfig.arch,
        help=f"architecture preset (default {TrainConfig.arch}; the shipped models: 'branched', for a_a and na_na "
        "'branched_mirror')",
    )
    p.add_argument("--hidden", type=int, help="override the preset's hidden width")
    p.add_argument("--epochs", type=int, help=f"max Adam steps (default {TrainConfig.epochs})")
    p.add_argument(
        "--lbfgs-steps",
        dest="lbfgs_steps",
        type=int,
        help=f"L-BFGS iterations after Adam (default {TrainConfig.lbfgs_steps})",
    )
    p.add_argument("--lr", type=float, help=f"Adam learning rate (default {TrainConfig.lr})")
    p.add_argument("--costate-weight", dest="costate_weight", type=float, help="C (default 1)")
    p.add_argument(
        "--own-costate-weight",
        dest="own_costate_weight",
        type=float,
        help="extra weight of λ1[v1], λ2[v2] (what the controls are made of) in the co-state error (default 1)",
    )
    p.add_argument(
        "--value-gradient",
        dest="value_gradient",
        action="store_true",
        default=None,
        help="fit the gradients to the equilibria's value gradients (`python -m training gradients`), not λ",
    )
    p.add_argument(
        "--case-balance",
        dest="case_balance",
        type=float,
        help="p: weight each case's points by (its mean V² + the median)^-p (default 0: every point the same)",
    )
    p.add_argument(
        "--split-balance",
        dest="split_balance",
        type=float,
        help="q: weight each split's points by (its mean V²)^-q, on top of --split-weight (default 0: none)",
    )
    p.add_argument(
        "--split-weight",
        dest="split_weights",
        type=_split_weight_arg,
        nargs="+",
        metavar="SPLIT=W",
        help="extra weight of a split's cases, e.g. train=10 (default 1 for every split)",
    )
    p.add_argument(
        "--batch-size", dest="batch_size", type=int, help=f"Adam minibatch (default {TrainConfig.batch_size})"
    )
    p.add_argument(
        "--max-minutes", dest="max_minutes", type=float, help=f"time budget (default {TrainConfig.max_minutes})"
    )
    p.add_argument("--seed", type=int, help="seed of weights, validation split, minibatches, collocation (default 0)")
    p.add_argument(
        "--threads", type=int, help=f"torch CPU threads of the run (default {TrainConfig.threads}; shipped: 2, alone)"
    )
    p.add_argument(
        "--splits",
        nargs="+",
        help=f"data-set splits to train on, concatenated (default {' '.join(TrainConfig.splits)})",
    )
    p.add_argument(
        "--weight-decay",
        dest="weight_decay",
        type=float,
        help=f"λ of λ·Σ w² over the weight matrices (default {TrainConfig.weight_decay}: off)",
    )
    p.add_argument(
        "--hji-weight",
        dest="hji_weight",
        type=float,
        help=f"weight W of the HJI residual on collocation points (default {TrainConfig.hji_weight}: off)",
    )
    p.add_argument(
        "--collocation",
        type=int,
        help=f"number of HJI collocation points (default {TrainConfig.collocation})",
    )
    p.add_argument(
        "--time-stride",
        dest="time_stride",
        type=int,
        help=f"fit every n-th point of each trajectory (default {TrainConfig.time_stride})",
    )
    p.add_argument(
        "--keep-resolved",
        dest="drop_resolved",
        action="store_false",
        default=None,
        help="also fit the points where a car has passed (the learnt part is gated off there)",
    )
    p.add_argument(
        "--no-mirror", dest="mirror", action="store_false", default=None, help="no car-swapped cases of the mirror pair"
    )
    p.add_argument(
        "--swap-twin",
        dest="swap_twin",
        action="store_true",
        default=None,
        help="(a_na, na_a) train one network and write the mirror pair's model as it with the cars swapped",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    existing = p.add_mutually_exclusive_group()
    existing.add_argument(
        "--skip-existing", action="store_true", help="resume: leave θ pairs whose model already exists in --out"
    )
    existing.add_argument("--force", action="store_true", help="replace models that already exist in --out")
    p.set_defaults(func=_cmd_train)
