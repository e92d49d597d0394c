"""Training, accuracy report and closed-loop check of the value networks (SPEC §5).

Subcommands (``python -m training <cmd> --help``):

- ``train``: fit one network per θ pair on the certified training split of a Nash data
  set; the run's :class:`TrainConfig` and metrics are saved beside the model
  (``<out>/<theta>.json``).
- ``value-report``: value relative MAE and co-state relative error on the test split
  (SPEC §5 definitions, pooled over both players and all trajectory points), with the
  paper's numbers beside them.
- ``closed-loop``: both cars act by argmax Q with the true θ pair from every test x0;
  the closed-loop social value and the first car through the crossing are compared with the
  BVP equilibrium of the data set.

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

With ``--arch branches`` one smooth expert is fitted per equilibrium branch ("car 1 passes first" /
"car 2 first", the label of each training case) and a selector by logistic regression on the same
labels; the three are stacked into one model (see :mod:`agents.value_net`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from agents.q_values import DEFAULT_GRID
from agents.value_net import (
    ARCH_PRESETS,
    MODEL_DIR,
    ArchConfig,
    Normalisation,
    ValueModel,
    ValueNetwork,
    free_value,
    load_value_model,
)
from intersection_env.nash import first_to_zone, replay_return
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair, theta_pair_name
from training.dataset import TrajectoryData, load_split

__all__ = [
    "PAPER_NUMBERS",
    "SHIPPED_SETTINGS",
    "TrainConfig",
    "TrainResult",
    "accuracy",
    "closed_loop_report",
    "mirror",
    "register",
    "split_cases",
    "train_value_model",
    "value_report",
]

PAPER_NUMBERS = {
    "value_rel_mae_na": 0.1564,
    "value_rel_mae_a": 0.1217,
    "costate_rel_err_hardest": 0.8373,
}
"""The paper's reported test errors (non-aggressive / aggressive values, hardest co-states)."""

TARGETS = {"value_rel_mae": 0.03, "costate_rel_err": 0.25}
"""Issue targets per θ pair."""

SHIPPED_SETTINGS: dict[str, Any] = {"costate_weight": 0.1, "own_costate_weight": 5.0, "lbfgs_steps": 500}
"""How the shipped models differ from the default :class:`TrainConfig` (``python -m training train
--costate-weight 0.1 --own-costate-weight 5 --lbfgs-steps 500``): C = 0.1 halves the test value error of
C = 1 for a few points of co-state error; weighting each car's own-velocity co-state 5× (what its control
is made of) makes argmax-Q play follow the equilibria more closely; 500 L-BFGS iterations end inside the
time budget (so the run stops on its iteration count, not on the clock: the same weights on any machine
at least as fast as ours)."""


@dataclass
class TrainConfig:
    """Hyper-parameters of one value-network training run (saved beside the model)."""

    theta: str = "a_a"
    """θ pair to train (one of THETA_PAIRS)."""
    data: str = "data/nash"
    """Directory of the Nash data set."""
    out: str = "agents/models"
    """Directory to write ``<theta>.pt`` and ``<theta>.json`` to."""
    arch: str = "default"
    """Architecture preset: ``paper`` or ``default`` (see agents.value_net.ARCH_PRESETS)."""
    hidden: int | None = None
    """Override the preset's hidden width (None: keep the preset)."""
    costate_weight: float = 1.0
    """C: weight of the normalised co-state error against the normalised value error (the paper's 1; the
    shipped models use 0.1, see :data:`SHIPPED_SETTINGS`)."""
    own_costate_weight: float = 1.0
    """Extra weight of each car's own-velocity co-state λ1[v1], λ2[v2] in the co-state error (1 = the paper's
    plain ‖∇ₓV̂ − λ‖²): the controls are made of exactly these, u_i = λ_i[v_i]/2, so argmax-Q play hinges on them."""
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
    """torch CPU threads (1 is fastest for these small networks, and robust on a shared machine)."""
    certified_only: bool = True
    """Train only on cases certified as equilibria."""
    mirror: bool = True
    """Add the training cases of the mirror θ pair (θ2, θ1) with the cars swapped (:func:`mirror`): exact
    equilibria of this pair that fill in the other side of the offset training grid (never the test split)."""
    time_stride: int = 1
    """Fit every this-many-th point of each trajectory (the data step is 0.01 s: neighbours are nearly the same
    point, so a stride of 2–3 loses little and makes every step faster); ``value-report`` uses every test
    point."""
    drop_resolved: bool = True
    """With ``unresolved`` or ``branches`` gating, leave out points where the learnt part's gate
    (1 − p1)(1 − p2) is below 1e-6: there V̂ is the closed-form free value (or its shift) whatever the
    weights, so those points add cost to every step but nothing to the gradient (about two thirds of each
    trajectory, after a car has passed)."""

    def __post_init__(self) -> None:
        if self.theta not in THETA_PAIRS:
            raise ValueError(f"unknown theta pair {self.theta!r}; accepted: {', '.join(THETA_PAIRS)}")
        if self.arch not in ARCH_PRESETS:
            raise ValueError(f"unknown arch {self.arch!r}; accepted: {', '.join(ARCH_PRESETS)}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1) (got {self.val_fraction})")
        for name in ("epochs", "val_every", "patience", "threads", "time_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 (got {getattr(self, name)})")
        if self.batch_size < 0 or self.lr <= 0 or self.costate_weight < 0 or self.max_minutes <= 0:
            raise ValueError("batch_size >= 0, lr > 0, costate_weight >= 0 and max_minutes > 0 are required")
        if not (math.isfinite(self.own_costate_weight) and self.own_costate_weight > 0):
            raise ValueError(f"own_costate_weight must be a finite number > 0 (got {self.own_costate_weight})")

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


def _subset(data: TrajectoryData, cases: np.ndarray, stride: int = 1) -> dict[str, torch.Tensor]:
    """Points of ``cases`` as float32 tensors; with ``stride`` > 1 only every stride-th point of each case."""
    mask = np.isin(data.case, cases)
    if stride > 1:
        starts = np.flatnonzero(np.r_[True, data.case[1:] != data.case[:-1]])  # cases are contiguous
        within = np.arange(len(data.case)) - np.repeat(starts, np.diff(np.r_[starts, len(data.case)]))
        mask &= within % stride == 0
    first = np.array(
        [first_to_zone(data.t[data.case == k].astype(float), data.x[data.case == k].astype(float)) for k in cases]
    )
    label = np.zeros(len(data.case_ids), dtype=np.int64)
    label[np.asarray(cases, dtype=np.int64)] = first
    return {
        "first": torch.as_tensor(label[data.case[mask]]),
        "x": torch.as_tensor(data.x[mask], dtype=torch.float32),
        "t": torch.as_tensor(data.t[mask], dtype=torch.float32),
        "value": torch.as_tensor(data.value[mask], dtype=torch.float32),
        "costate": torch.as_tensor(data.costate[mask], dtype=torch.float32),
    }


def costate_weights(own: float) -> torch.Tensor:
    """Weights (2, 4) of the squared co-state errors: ``own`` on λ1[v1] and λ2[v2], 1 elsewhere."""
    w = torch.ones(2, 4)
    w[0, 1] = w[1, 3] = own
    return w


def _loss(
    net: ValueNetwork,
    batch: dict[str, torch.Tensor],
    s_v2: float,
    s_l2: float,
    c: float,
    create_graph: bool,
    own_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    v, lam = net.value_and_costate(batch["x"], batch["t"], create_graph=create_graph)
    lv = ((v - batch["value"]) ** 2).sum(-1).mean() / s_v2
    sq = (lam - batch["costate"]) ** 2
    if own_weight != 1.0:
        sq = sq * costate_weights(own_weight)
    ll = sq.sum((-1, -2)).mean() / s_l2
    return lv + c * ll, lv, ll


RESOLVED_GATE = 1e-6
"""Below this gate weight a point is "resolved" (see ``TrainConfig.drop_resolved``)."""


def _drop_resolved(batch: dict[str, torch.Tensor], params: GameParams, arch: ArchConfig) -> dict[str, torch.Tensor]:
    """The points of ``batch`` where the ``unresolved`` gate (1 − p1)(1 − p2) is at least ``RESOLVED_GATE``."""
    kappa = params.sigmoid_sharpness if arch.gate_sharpness is None else arch.gate_sharpness
    d = batch["x"][:, 0::2].double()
    gate = torch.sigmoid(-kappa * (d - params.zone_exit)).prod(-1)
    keep = gate >= RESOLVED_GATE
    return {k: v[keep] for k, v in batch.items()}


def mirror(data: TrajectoryData) -> TrajectoryData:
    """The same equilibria with the cars' names swapped: data of θ pair (θ1, θ2) become data of (θ2, θ1).

    x' = (d2, v2, d1, v1), V' = (V2, V1), λ'₁ = P λ₂, λ'₂ = P λ₁ with P the same swap of state
    entries (∇ of V'ᵢ(x') = V_j(P x') is P ∇V_j: P is a permutation). The game is symmetric under
    this swap (same dynamics, rewards and zones per car), so these are exact equilibria too.
    """
    perm = [2, 3, 0, 1]
    return TrajectoryData(
        t=data.t,
        x=data.x[:, perm],
        costate=data.costate[:, ::-1][:, :, perm].copy(),
        value=data.value[:, ::-1].copy(),
        case=data.case,
        case_ids=tuple(f"mirror:{c}" for c in data.case_ids),
        x0=data.x0[:, perm],
        certified=data.certified,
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
        Training points; default ``load_split(config.data, config.theta, "train")``.
    mirror_data : TrajectoryData, optional
        Extra training cases already mirrored into this θ pair (see :func:`mirror`); default, when
        ``config.mirror``, the mirrored training split of the mirror θ pair (θ2, θ1) from ``config.data``.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    TrainResult
        The model (best validation state) and metrics: losses, SPEC §5 errors on the
        training and validation points, steps, seconds.
    """
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    if data is None:
        data = load_split(config.data, config.theta, "train", params, certified_only=config.certified_only)
    arch = config.arch_config()
    train_cases, val_cases = split_cases(len(data.case_ids), config.val_fraction, config.seed)
    train = _subset(data, train_cases, config.time_stride)
    val = _subset(data, val_cases, config.time_stride) if len(val_cases) else None
    n_mirror = 0
    if config.mirror and mirror_data is None and config.data:
        th = theta_pair(config.theta)
        mirror_data = mirror(
            load_split(config.data, theta_pair_name(th[1], th[0]), "train", params, config.certified_only)
        )
    if config.mirror and mirror_data is not None:
        # a self-mirror pair (a_a, na_na) would see its validation cases' mirror images: keep those out
        keep = np.arange(len(mirror_data.case_ids))
        if theta_pair(config.theta)[0] == theta_pair(config.theta)[1]:
            keep = train_cases
        extra = _subset(mirror_data, keep, config.time_stride)
        train = {k: torch.cat([train[k], extra[k]]) for k in train}
        n_mirror = len(keep)
    s_v2 = float((train["value"] ** 2).sum(-1).mean())
    s_l2 = float((train["costate"] ** 2).sum((-1, -2)).mean())
    scales = (max(s_v2, 1e-12), max(s_l2, 1e-12))
    train_full, val_full = train, val
    if config.drop_resolved and arch.gating in ("unresolved", "branches"):
        train = _drop_resolved(train, params, arch)
        val = _drop_resolved(val, params, arch) if val is not None else None
    target = train["value"].numpy().astype(np.float64)
    if arch.baseline:  # the experts fit the residual; scale their outputs to it
        target = target - free_value(train["x"].numpy(), train["t"].numpy(), params)
    norm = Normalisation.fit(train["x"].numpy(), train["t"].numpy(), target, arch.output)
    gen = torch.Generator().manual_seed(config.seed)
    theta = theta_pair(config.theta)
    budget = 60.0 * config.max_minutes
    n = int(train["t"].shape[0])
    metrics: dict[str, Any] = {}
    if arch.gating != "branches":
        net = ValueNetwork(theta, params, arch, norm, generator=gen)
        fit = _fit_values(net, train, val, scales, config, gen, start + budget, config.theta, progress)
        metrics |= fit
    else:
        # one smooth expert per equilibrium branch, each fitted on the cases of its branch only, then a selector
        single = ArchConfig(**{**arch.to_dict(), "gating": "unresolved"})
        branch_nets, fits = [], {}
        n_branch = [int((train["first"] == b).sum()) for b in (1, 2)]
        t0 = time.perf_counter()
        for b in (1, 2):
            net_b = ValueNetwork(theta, params, single, norm, generator=gen)
            tr_b = {k: v[train["first"] == b] for k, v in train.items()}
            va_b = {k: v[val["first"] == b] for k, v in val.items()} if val is not None else None
            if va_b is not None and va_b["t"].shape[0] == 0:
                va_b = None
            # half the time in equal parts (Adam costs the same per branch), half in proportion to the points
            share = (1.0 - SELECTOR_BUDGET) * (0.25 + 0.5 * n_branch[0] / max(sum(n_branch), 1))
            deadline = t0 + (budget - (t0 - start)) * (share if b == 1 else 1.0 - SELECTOR_BUDGET)
            if tr_b["t"].shape[0] == 0:
                raise ValueError(f"no training case of {config.theta} has car {b} passing first: cannot fit branch {b}")
            fits[f"branch_{b}"] = _fit_values(
                net_b, tr_b, va_b, scales, config, gen, deadline, f"{config.theta} car {b} first", progress
            )
            branch_nets.append(net_b)
        sel = ValueNetwork(theta, params, single, norm, generator=gen)
        fits["selector"] = _fit_selector(sel, train, val, config, gen, start + budget, progress)
        net = ValueNetwork(theta, params, arch, norm)
        with torch.no_grad():
            for k in range(len(net.weights)):
                net.weights[k].copy_(torch.cat([m.weights[k] for m in (*branch_nets, sel)]))
                net.biases[k].copy_(torch.cat([m.biases[k] for m in (*branch_nets, sel)]))
        metrics |= {
            "steps": sum(f["steps"] for k, f in fits.items() if k != "selector"),
            "lbfgs_steps": sum(f["lbfgs_steps"] for k, f in fits.items() if k != "selector"),
            "best_step": fits["branch_1"]["best_step"],
            "best_val_loss": sum(f["best_val_loss"] for k, f in fits.items() if k != "selector"),
            "stop_reason": "; ".join(f"{k}: {f['stop_reason']}" for k, f in fits.items()),
            "history": fits["branch_1"]["history"][-25:] + fits["branch_2"]["history"][-25:],
            "parts": {k: {m: v for m, v in f.items() if m != "history"} for k, f in fits.items()},
        }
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


SELECTOR_BUDGET = 0.1
"""Fraction of the time budget kept for the ``branches`` selector (it needs no co-states: cheap)."""


def _fit_values(net, train, val, scales, config, gen, deadline, desc, progress) -> dict[str, Any]:
    """Adam (cosine lr, seeded minibatches) then full-batch L-BFGS on the value + C·co-state loss, until
    ``config`` limits or the wall-clock ``deadline``; leaves ``net`` at its best validation state."""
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
        loss, lv, ll = _loss(net, batch, s_v2, s_l2, config.costate_weight, True, config.own_costate_weight)
        loss.backward()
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
        best, lbfgs_done = _polish_lbfgs(net, train, val, scales, config, best, deadline, history, progress)
        if lbfgs_done < config.lbfgs_steps:
            stop_reason = f"time budget after {lbfgs_done} L-BFGS iterations"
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


def _selector_loss(net, batch) -> torch.Tensor:
    out = net.expert_outputs(batch["x"], batch["t"])[0]
    logit = out[:, 0] - out[:, 1]
    return torch.nn.functional.binary_cross_entropy_with_logits(logit, (batch["first"] == 1).float())


def _fit_selector(net, train, val, config, gen, deadline, progress, adam_steps: int = 500) -> dict[str, Any]:
    """Logistic regression of "car 1 passes first" (the branch of each training case) with the selector
    expert: full-batch Adam then L-BFGS, best validation loss kept; reports validation point accuracy."""
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    best = (math.inf, None)
    val_batch = val if val is not None else train
    for k in tqdm(range(adam_steps), desc="selector", disable=not progress, file=sys.stderr):
        opt.zero_grad(set_to_none=True)
        loss = _selector_loss(net, train)
        loss.backward()
        opt.step()
        if k % config.val_every == 0 or k == adam_steps - 1:
            with torch.no_grad():
                vloss = float(_selector_loss(net, val_batch))
            if vloss < best[0]:
                best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()})
        if time.perf_counter() > deadline:
            break
    lbfgs = torch.optim.LBFGS(net.parameters(), lr=1.0, max_iter=config.val_every, line_search_fn="strong_wolfe")

    def closure():
        lbfgs.zero_grad(set_to_none=True)
        loss = _selector_loss(net, train)
        loss.backward()
        return loss

    for _ in range(10):
        if time.perf_counter() > deadline:
            break
        lbfgs.step(closure)
        with torch.no_grad():
            vloss = float(_selector_loss(net, val_batch))
        if vloss < best[0]:
            best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()})
    if best[1] is not None:
        net.load_state_dict(best[1])
    with torch.no_grad():
        out = net.expert_outputs(val_batch["x"], val_batch["t"])[0]
        acc = float(((out[:, 0] - out[:, 1] >= 0) == (val_batch["first"] == 1)).float().mean())
    return {
        "best_val_loss": best[0],
        "val_point_accuracy": acc,
        "steps": adam_steps,
        "lbfgs_steps": 0,
        "stop_reason": "done",
    }


def _polish_lbfgs(net, train, val, scales, config, best, deadline, history, progress):
    """Full-batch L-BFGS after Adam, in chunks of ``val_every`` iterations with a validation check each."""
    s_v2, s_l2 = scales
    c = config.costate_weight
    opt = torch.optim.LBFGS(
        net.parameters(), lr=1.0, max_iter=config.val_every, history_size=50, line_search_fn="strong_wolfe"
    )

    def closure():
        opt.zero_grad(set_to_none=True)
        loss = _loss(net, train, s_v2, s_l2, c, True, config.own_costate_weight)[0]
        loss.backward()
        return loss

    done = 0
    bar = tqdm(total=config.lbfgs_steps, desc=f"L-BFGS {config.theta}", disable=not progress, file=sys.stderr)
    while done < config.lbfgs_steps and time.perf_counter() < deadline:
        loss = float(opt.step(closure).detach())
        done += config.val_every
        bar.update(config.val_every)
        if not math.isfinite(loss):
            break
        if val is not None:
            vloss = float(_loss(net, val, s_v2, s_l2, c, False, config.own_costate_weight)[0].detach())
        else:
            vloss = loss
        history.append({"step": -done, "loss": loss, "val_loss": vloss})
        bar.set_postfix(loss=f"{loss:.2e}", val=f"{vloss:.2e}", best=f"{best[0]:.2e}")
        if vloss < best[0]:
            best = (vloss, {k: v.detach().clone() for k, v in net.state_dict().items()}, -done)
    bar.close()
    return best, done


def _accuracy_tensors(model: ValueModel, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    return accuracy(model, batch["x"].numpy(), batch["t"].numpy(), batch["value"].numpy(), batch["costate"].numpy())


def accuracy(
    model: ValueModel,
    x: np.ndarray,
    t: np.ndarray,
    value: np.ndarray,
    costate: np.ndarray,
    chunk: int = 65536,
) -> dict[str, float]:
    """SPEC §5 errors of ``model`` on points (x (M, 4), t (M,)) with targets value (M, 2), costate (M, 2, 4).

    Returns ``value_rel_mae`` = mean|V̂ − V| / mean|V| and ``costate_rel_err`` =
    mean‖∇V̂ − λ‖ / mean‖λ‖, both pooled over both players and all points.
    """
    v_err = lam_err = 0.0
    for s in range(0, len(t), chunk):
        sl = slice(s, s + chunk)
        v_err += float(np.abs(model(x[sl], t[sl]) - value[sl]).sum())
        lam_err += float(np.linalg.norm(model.costate(x[sl], t[sl]) - costate[sl], axis=-1).sum())
    v_norm = float(np.abs(value).astype(np.float64).sum())
    lam_norm = float(np.linalg.norm(costate.astype(np.float64), axis=-1).sum())
    return {
        "value_rel_mae": v_err / max(v_norm, 1e-300),
        "costate_rel_err": lam_err / max(lam_norm, 1e-300),
        "n_points": len(t),
    }


def run_train(config: TrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True) -> TrainResult:
    """Train and save ``<config.out>/<theta>.pt`` (+ ``.json`` with config and metrics)."""
    result = train_value_model(config, params, progress=progress)
    path = Path(config.out) / f"{config.theta}.pt"
    result.model.save(path)
    return result


def value_report(
    data: str | Path = "data/nash",
    models: str | Path | None = None,
    thetas: tuple[str, ...] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
) -> dict[str, dict[str, float]]:
    """SPEC §5 test-split errors of the models in ``models`` (default: shipped), keyed by θ pair."""
    out = {}
    for theta in thetas:
        model = load_value_model(theta, models, params)
        test = load_split(data, theta, "test", params)
        acc = accuracy(model, test.x, test.t, test.value, test.costate)
        acc["n_cases"] = len(test.case_ids)
        # Diagnostic beside the SPEC metric: with θ1 = θ2 and d1 = d2 the game is symmetric and the two
        # mirror-image equilibria (car 1 first / car 2 first) have the same social value. The data set holds
        # the car-1-first one by convention (SolverSettings.symmetric_tie), but the training grid has no such
        # x0 (d1 − d2 = 0.1 + 0.5k): these test trajectories sit on the edge of each branch's data.
        tie_case = np.zeros(len(test.case_ids), dtype=bool)
        if theta_pair(theta)[0] == theta_pair(theta)[1]:
            tie_case = np.isclose(test.x0[:, 0], test.x0[:, 2]) & np.isclose(test.x0[:, 1], test.x0[:, 3])
        keep = ~tie_case[test.case]
        acc["n_tie_cases"] = int(tie_case.sum())
        if tie_case.any() and keep.any():
            sub = accuracy(model, test.x[keep], test.t[keep], test.value[keep], test.costate[keep])
            acc["value_rel_mae_excl_ties"] = sub["value_rel_mae"]
            acc["costate_rel_err_excl_ties"] = sub["costate_rel_err"]
        out[theta] = acc
    return out


def _replay_social(data: TrajectoryData, k: int, theta: tuple[float, float], params: GameParams) -> float:
    """Social value the env pays the equilibrium of case ``k`` (:func:`replay_return`); NaN if the case's
    trajectory does not span the horizon (test data sets may hold partial trajectories)."""
    p = data.case_points(k)
    if p["t"][0] > 1e-6 or p["t"][-1] < params.horizon - 1e-6:
        return math.nan
    returns, _ = replay_return(p["t"], p["costate"], p["x"][0], theta, params)
    return float(returns.sum())


def _nan_mean(flags: np.ndarray, keep: np.ndarray) -> float:
    """Mean of ``flags[keep]``; NaN when nothing is kept."""
    return float(flags[keep].mean()) if keep.any() else math.nan


def closed_loop_report(
    data: str | Path = "data/nash",
    models: str | Path | None = None,
    thetas: tuple[str, ...] = THETA_PAIRS,
    params: GameParams = DEFAULT_PARAMS,
    tolerance: float = 0.05,
    grid: tuple[float, ...] = DEFAULT_GRID,
) -> dict[str, dict[str, Any]]:
    """Closed-loop argmax-Q play vs the BVP equilibria of the test split (the paper's Fig. 4e,f).

    Per θ pair: for every certified test x0, the relative social-value gap
    (v1 + v2 − (V1 + V2)) / |V1 + V2| against the equilibrium's values at t = 0, and whether the
    same car reaches the physical zone start R/2 − W/2 first (the manifest's ``first``). The cars
    decide every ``params.dt`` (a finer step than the env's separates the networks' error from the
    env's discretisation: the networks are continuous-time values).

    Beside it (``*_env``, ``replay_*``): the equilibrium's own controls replayed with the same step and
    rewards (:func:`~intersection_env.nash.replay_return`). Its gap to V1 + V2 is the discretisation
    floor: the env sums the collision term at the step starts only, and its sigmoid edges (~6 ms) are
    far shorter than 0.05 s, so even the exact equilibrium is paid a few per cent more or less.
    """
    from agents.value_net import load_value_models
    from training.dataset import load_manifest
    from training.rollout import Scenario, run_scenarios

    manifest = load_manifest(data, params)
    value_set = load_value_models(thetas, models, params)
    times = np.arange(params.n_steps + 1) * params.dt
    out: dict[str, dict[str, Any]] = {}
    for theta in thetas:
        test = load_split(data, theta, "test", params)
        first0 = test.case == np.arange(len(test.case_ids))[:, None]
        bvp_social = np.array([test.value[m][np.argmin(test.t[m])].sum() for m in first0], dtype=np.float64)
        th = theta_pair(theta)
        replay_social = np.array([_replay_social(test, k, th, params) for k in range(len(test.case_ids))])
        bvp_first = np.array([int(manifest["cases"][cid]["first"]) for cid in test.case_ids])
        th1, th2 = theta.split("_")
        scenarios = [Scenario(tuple(x0), theta=(th1, th2), empathy=("complete", "complete")) for x0 in test.x0]
        # the cars see exact states: this checks the networks, not the env's float32 observations
        batch = run_scenarios(scenarios, value_set, grid, params=params, observation_dtype=np.float64)
        states, ret = batch.states, batch.values
        cl_first = np.array([first_to_zone(times, s, params) for s in states])
        gap = (ret.sum(-1) - bvp_social) / np.abs(bvp_social)
        gap_env = (ret.sum(-1) - replay_social) / np.abs(replay_social)
        floor = (replay_social - bvp_social) / np.abs(bvp_social)
        same = cl_first == bvp_first
        close = np.abs(gap) <= tolerance
        close_env = np.abs(gap_env) <= tolerance
        replayed = np.isfinite(replay_social)
        # symmetric ties (θ1 = θ2, d1 = d2): both mirror equilibria are equally valid, see value_report
        tie = np.zeros(len(test.case_ids), dtype=bool)
        if theta_pair(theta)[0] == theta_pair(theta)[1]:
            tie = np.isclose(test.x0[:, 0], test.x0[:, 2]) & np.isclose(test.x0[:, 1], test.x0[:, 3])
        out[theta] = {
            "n_cases": len(test.case_ids),
            "same_first": float(same.mean()),
            "within_tolerance": float(close.mean()),
            "both": float((same & close).mean()),
            "mean_abs_gap": float(np.abs(gap).mean()),
            "median_abs_gap": float(np.median(np.abs(gap))),
            "max_abs_gap": float(np.abs(gap).max()),
            "median_abs_diff": float(np.median(np.abs(ret.sum(-1) - bvp_social))),
            # like-for-like reference: the equilibrium's own controls replayed in the env
            # (NaN when no case spans the horizon)
            "within_tolerance_env": _nan_mean(close_env, replayed),
            "both_env": _nan_mean(same & close_env, replayed),
            "median_abs_gap_env": float(np.median(np.abs(gap_env[replayed]))) if replayed.any() else math.nan,
            "replay_within_tolerance": _nan_mean(np.abs(floor) <= tolerance, replayed),
            "replay_median_abs_gap": float(np.median(np.abs(floor[replayed]))) if replayed.any() else math.nan,
            "n_tie_cases": int(tie.sum()),
            "both_excl_ties": float((same & close)[~tie].mean()) if (~tie).any() else float("nan"),
            "cases": [
                {
                    "case": cid,
                    "x0": [float(v) for v in test.x0[k]],
                    "bvp_social_value": float(bvp_social[k]),
                    "closed_loop_social_value": float(ret[k].sum()),
                    "rel_gap": float(gap[k]),
                    "replay_social_value": float(replay_social[k]),
                    "rel_gap_env": float(gap_env[k]),
                    "bvp_first": int(bvp_first[k]),
                    "closed_loop_first": int(cl_first[k]),
                    "symmetric_tie": bool(tie[k]),
                }
                for k, cid in enumerate(test.case_ids)
            ],
        }
    return out


# ------------------------------------------------------------------------ command line
def _cmd_train(args: argparse.Namespace) -> int:
    thetas = args.theta or list(THETA_PAIRS)
    summary = {}
    for theta in thetas:
        if args.skip_existing and (Path(args.out) / f"{theta}.pt").is_file():
            print(f"{theta}: {Path(args.out) / (theta + '.pt')} exists, skipped (--skip-existing)")
            continue
        overrides = {
            f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name, None) is not None
        }
        overrides["theta"] = theta
        try:
            config = TrainConfig(**overrides)
            result = run_train(config, progress=not args.no_progress)
        except (ValueError, FileNotFoundError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        m = result.metrics
        summary[theta] = {
            "seconds": round(m["train_seconds"], 1),
            "steps": m["steps"],
            "val_value_rel_mae": m.get("val", m["train"])["value_rel_mae"],
            "val_costate_rel_err": m.get("val", m["train"])["costate_rel_err"],
        }
        print(
            f"{theta}: {m['train_seconds']:.0f} s, {m['steps']} steps ({m['stop_reason']}), validation "
            f"value rel MAE {100 * summary[theta]['val_value_rel_mae']:.2f} %, co-state rel err "
            f"{100 * summary[theta]['val_costate_rel_err']:.2f} % -> {Path(config.out) / (theta + '.pt')}"
        )
    return 0


def _cmd_value_report(args: argparse.Namespace) -> int:
    try:
        report = value_report(args.data, args.models, tuple(args.theta or THETA_PAIRS))
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(
            json.dumps(
                {
                    k: {"value_rel_mae": v["value_rel_mae"], "costate_rel_err": v["costate_rel_err"]}
                    for k, v in report.items()
                },
                indent=1,
            )
        )
        return 0
    print(f"Value-network accuracy on the test split of {args.data} (SPEC §5; pooled over both cars and all points)")
    print(
        f"{'theta':7s} {'cases':>5s} {'points':>7s} {'value rel MAE':>14s} {'co-state rel err':>17s}  target   "
        "| without symmetric-tie x0 (θ1 = θ2, d1 = d2): ties, value, co-state"
    )
    for theta, r in report.items():
        ok = r["value_rel_mae"] <= TARGETS["value_rel_mae"] and r["costate_rel_err"] <= TARGETS["costate_rel_err"]
        extra = "| -"
        if "value_rel_mae_excl_ties" in r:
            extra = (
                f"| {r['n_tie_cases']} ties, {100 * r['value_rel_mae_excl_ties']:.2f}%, "
                f"{100 * r['costate_rel_err_excl_ties']:.2f}%"
            )
        print(
            f"{theta:7s} {r['n_cases']:5d} {r['n_points']:7d} {100 * r['value_rel_mae']:13.2f}% "
            f"{100 * r['costate_rel_err']:16.2f}%  {'met   ' if ok else 'MISSED'}   {extra}"
        )
    print(
        f"paper: value rel MAE {100 * PAPER_NUMBERS['value_rel_mae_na']:.2f} % (non-aggressive), "
        f"{100 * PAPER_NUMBERS['value_rel_mae_a']:.2f} % (aggressive); co-state rel err "
        f"{100 * PAPER_NUMBERS['costate_rel_err_hardest']:.2f} % (hardest case). "
        f"Targets: <= {100 * TARGETS['value_rel_mae']:.0f} % / <= {100 * TARGETS['costate_rel_err']:.0f} %."
    )
    return 0


def _cmd_closed_loop(args: argparse.Namespace) -> int:
    try:
        grid = tuple(args.grid) if args.grid else DEFAULT_GRID
        params = DEFAULT_PARAMS if args.dt is None else replace(DEFAULT_PARAMS, dt=args.dt)
        report = closed_loop_report(
            args.data, args.models, tuple(args.theta or THETA_PAIRS), params, tolerance=args.tolerance, grid=grid
        )
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=1))
        return 0
    tol = 100 * args.tolerance
    values = args.grid or DEFAULT_GRID
    grid = ",".join(f"{g:g}" for g in values)
    if len(values) > 8:
        grid = f"{len(values)} values {min(values):g}…{max(values):g}"
    dt = DEFAULT_PARAMS.dt if args.dt is None else args.dt
    print(
        f"Closed loop (both cars argmax Q every {dt:g} s, true θ, grid {grid}) vs BVP equilibria, "
        f"test split of {args.data}"
    )
    print(
        f"{'theta':7s} {'cases':>5s} {'same first':>10s} {f'|gap|<={tol:g}%':>11s} {'both':>6s} "
        f"{'mean|gap|':>9s} {'median':>7s} {'max|gap|':>8s} {'median|ΔSV|':>11s}  target (both >= 90%) "
        f"| both, no ties | replay <={tol:g}%"
    )
    for theta, r in report.items():
        print(
            f"{theta:7s} {r['n_cases']:5d} {100 * r['same_first']:9.1f}% {100 * r['within_tolerance']:10.1f}% "
            f"{100 * r['both']:5.1f}% {100 * r['mean_abs_gap']:8.2f}% {100 * r['median_abs_gap']:6.2f}% "
            f"{100 * r['max_abs_gap']:7.2f}% {r['median_abs_diff']:11.2f}  {'met   ' if r['both'] >= 0.9 else 'MISSED'}"
            f"               | {100 * r['both_excl_ties']:5.1f}% ({r['n_tie_cases']})"
            f" | {100 * r['replay_within_tolerance']:5.1f}%"
        )
    print(
        f"replay: the equilibrium's own controls held over each {dt:g} s step and scored like the env; the share "
        f"within {tol:g}% of the BVP value is what the step alone does to the exact equilibrium "
        "(left-point sums of the collision term, whose edges last ~6 ms)"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train``, ``value-report`` and ``closed-loop``."""
    p = subparsers.add_parser("train", help="train the value networks on a Nash data set")
    p.add_argument("--theta", action="append", choices=THETA_PAIRS, help="θ pair (repeatable; default all four)")
    p.add_argument("--data", default="data/nash", help="Nash data-set directory (default data/nash)")
    p.add_argument("--out", default=str(MODEL_DIR), help="output directory (default: the package's agents/models)")
    p.add_argument("--arch", choices=tuple(ARCH_PRESETS), default="default", help="architecture preset")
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
        "--batch-size", dest="batch_size", type=int, help=f"Adam minibatch (default {TrainConfig.batch_size})"
    )
    p.add_argument(
        "--max-minutes", dest="max_minutes", type=float, help=f"time budget (default {TrainConfig.max_minutes})"
    )
    p.add_argument("--seed", type=int, help="seed (default 0)")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--skip-existing", action="store_true", help="resume: leave θ pairs whose model already exists in --out"
    )
    p.set_defaults(func=_cmd_train)

    p = subparsers.add_parser("value-report", help="value / co-state errors of the value networks on the test split")
    p.add_argument("--data", default="data/nash", help="Nash data-set directory (default data/nash)")
    p.add_argument("--models", default=None, help="model directory (default: the shipped agents/models)")
    p.add_argument("--theta", action="append", choices=THETA_PAIRS, help="θ pair (repeatable; default all four)")
    p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair")
    p.set_defaults(func=_cmd_value_report)

    p = subparsers.add_parser("closed-loop", help="argmax-Q play with the value networks vs the BVP equilibria")
    p.add_argument("--data", default="data/nash", help="Nash data-set directory (default data/nash)")
    p.add_argument("--models", default=None, help="model directory (default: the shipped agents/models)")
    p.add_argument("--theta", action="append", choices=THETA_PAIRS, help="θ pair (repeatable; default all four)")
    p.add_argument("--tolerance", type=float, default=0.05, help="relative social-value tolerance (default 0.05)")
    p.add_argument("--grid", nargs="+", type=float, help="acceleration grid [m/s²] (default the paper's -5 0 3 7 10)")
    p.add_argument(
        "--dt",
        type=float,
        help="decision step [s] of the closed loop (default the env's 0.05; must divide T = 3 s): a finer step "
        "separates the networks' error from the env's discretisation",
    )
    p.add_argument("--json", action="store_true", help="print a JSON object keyed by θ pair")
    p.set_defaults(func=_cmd_closed_loop)
