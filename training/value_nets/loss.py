"""The training loss of a value network (the paper's Σ‖V̂ − V‖² + C·‖∇ₓV̂ − λ‖², made dimensionless).

::

    L = mean_points w Σᵢ (V̂ᵢ − Vᵢ)² / s_V²  +  C · mean_points w Σᵢ ‖∇ₓV̂ᵢ − λᵢ‖²_W / s_λ²  +  hinge

with s_V² = mean w Σᵢ Vᵢ² and s_λ² = mean w Σᵢ ‖λᵢ‖² over the training points (without the scales C would mean
something different for every θ pair and unit choice), w the point weights, ‖·‖_W counting each car's own-speed
entry W times. Each point fits the head of its own equilibrium branch, and a squared hinge
relu(S_own − S_other + margin)² on the two heads' social penalties (scaled like the value term) makes that head
the one the network selects.
"""

from __future__ import annotations

import torch

from agents.value_net import ValueNetwork
from training.value_nets.config import TrainConfig

__all__ = ["BRANCH_MARGIN", "branch_fit", "costate_weights", "objective", "supervised_loss"]

BRANCH_MARGIN = 10.0
"""The other branch's social penalty must exceed the data's branch by this many ``branch_width``s (w ≥ 0.99995)."""


def costate_weights(own: float) -> torch.Tensor:
    """Weights (2, 4) of the squared co-state errors: ``own`` on λ1[v1] and λ2[v2], 1 elsewhere."""
    w = torch.ones(2, 4)
    w[0, 1] = w[1, 3] = own
    return w


def branch_fit(net: ValueNetwork, batch: dict[str, torch.Tensor], create_graph: bool):
    """Values (N, 2) and co-states (N, 2, 4) of each point's own branch (``batch["branch"]``), and the squared hinge
    (N,) that makes that branch the one the network selects: relu(S_own − S_other + margin)², S the social penalty
    (0 at points of equilibria the game does not select, ``batch["selected"]``); a θ-conditioned network reads each
    point's ``batch["theta"]`` (N, 2)."""
    idx = batch["branch"]
    v, lam, social = net.branch_value_and_costate(batch["x"], batch["t"], idx, create_graph, batch.get("theta"))
    rows = torch.arange(idx.shape[0])
    hinge = torch.relu(social[rows, idx] - social[rows, 1 - idx] + BRANCH_MARGIN * net.arch.branch_width) ** 2
    if "selected" in batch:
        hinge = hinge * batch["selected"]
    return v, lam, hinge


def supervised_loss(
    net: ValueNetwork,
    batch: dict[str, torch.Tensor],
    s_v2: float,
    s_l2: float,
    c: float,
    create_graph: bool,
    own_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(L, value term, co-state term) on ``batch`` (``x``, ``t``, ``value``, ``costate``, ``branch``, optional
    ``selected`` and point weights ``w``, mean 1 over the training points); ``create_graph`` to train through it."""
    w = batch.get("w")
    v, lam, hinge = branch_fit(net, batch, create_graph)
    ev = ((v - batch["value"]) ** 2).sum(-1)
    sq = (lam - batch["costate"]) ** 2
    if own_weight != 1.0:
        sq = sq * costate_weights(own_weight)
    el = sq.sum((-1, -2))
    if w is not None:
        ev, el = ev * w, el * w
    lv = ev.mean() / s_v2
    ll = el.mean() / s_l2
    lb = (hinge * w if w is not None else hinge).mean() / s_v2
    return lv + c * ll + lb, lv, ll


def objective(
    net: ValueNetwork, batch: dict[str, torch.Tensor], scales: tuple[float, float], config: TrainConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What both optimisers minimise on ``batch``: :func:`supervised_loss` with graph, ``scales`` = (s_V², s_λ²)."""
    return supervised_loss(net, batch, scales[0], scales[1], config.costate_weight, True, config.own_costate_weight)
