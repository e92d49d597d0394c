"""The θ-conditioned value network, one for every θ pair: ``python -m training train-conditioned-value``.

Points: every θ pair stored in a lattice data set (the pairs θ1 <= θ2; each case's mirror image, cars and θ
swapped, stands for (θ2, θ1), and for θ1 = θ2 is one more case of the pair), its splits but the test split, each
case's points at a time stride, targets the values and the value gradients ∇ₓV (``python -m training gradients``;
``--no-value-gradient``: the co-states);
per pair a seeded share of the cases is kept for validation. Weights, loss and optimiser are the per-pair value
networks' (:mod:`training.value_nets.loss`, :func:`training.value_nets.fit.fit_values`: case balance, split
weights, each point's own branch head, Adam with a cosine schedule), with θ as two more inputs.
``conditioned-report --kind value`` measures it per lattice pair, on the held-out pairs and beside the per-pair
networks on the paper's four pairs.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.value_net import ArchConfig, Normalisation, ValueNetwork
from agents.value_net.conditioned import (
    CONDITIONED_VALUE_FILE,
    ConditionedValueSet,
    load_conditioned_value_model,
    save_conditioned_value_network,
)
from intersection_env.game import free_value, symmetric_tie
from intersection_env.params import (
    DEFAULT_PARAMS,
    HELD_OUT_THETA_PAIRS,
    THETA_LATTICE,
    THETA_PAIRS,
    GameParams,
    mirror_theta_pair,
    theta_pair,
)
from training.cli import add_config_arguments, config_from_args, option, positive_float, positive_int
from training.dataset.format import certified_pairs, lattice_data_dir, load_manifest
from training.io import train_into
from training.value_nets.accuracy import accuracy
from training.value_nets.config import _split_weight_word
from training.value_nets.fit import fit_values
from training.value_nets.points import (
    case_branches,
    drop_resolved,
    load_training_data,
    mirror,
    split_cases,
    stored_test_split,
    subset_points,
)

__all__ = [
    "CONDITIONED_VALUE_TARGETS",
    "ConditionedValueTrainConfig",
    "conditioned_value_points",
    "conditioned_value_report",
    "train_conditioned_value_network",
]


@dataclass(frozen=True)
class ConditionedValueTrainConfig:
    """One θ-conditioned value network training run (saved in the model's metadata)."""

    data: str = option(str(lattice_data_dir()), "lattice data-set directory", shown="the repository's data/lattice")
    out: str = option("runs/conditioned_value", f"directory to write {CONDITIONED_VALUE_FILE} to")
    splits: tuple[str, ...] = option(("train", "train_other", "wide"), "splits fitted (never test)", type=str)
    seed: int = option(0, "seed of the weights, the validation cases and the minibatch order")
    hidden: int = option(64, "hidden width", type=positive_int)
    depth: int = option(3, "hidden tanh layers", type=positive_int)
    epochs: int = option(16000, "Adam steps (minibatches)", type=positive_int)
    batch_size: int = option(4096, "points per minibatch", type=positive_int)
    lr: float = option(5e-3, "Adam learning rate at the start", type=positive_float)
    lr_final_fraction: float = option(0.01, "the cosine schedule ends at the learning rate times this")
    costate_weight: float = option(0.1, "C: weight of the gradient term against the value term")
    own_costate_weight: float = option(5.0, "extra weight of each car's own-speed gradient entry", type=positive_float)
    case_balance: float = option(0.5, "p: weight each case by (m_c + m̃)^−p, m_c its mean ΣV² (1: by relative error)")
    split_weights: dict[str, float] = option(
        help="extra weight of every point of a split's cases, on top of the case balance (1 for splits not named)",
        default_factory=lambda: {"train": 10.0, "train_other": 10.0},
        type=_split_weight_word,
        flag="--split-weight",
        metavar="SPLIT=W",
    )
    time_stride: int = option(3, "every this many points of a case", type=positive_int)
    value_gradient: bool = option(True, "fit ∇V̂ to the value gradients (`gradients` makes them), not the co-states")
    val_fraction: float = option(0.1, "share of each pair's cases kept for validation and the kept state")
    val_every: int = option(250, "validate every this many steps", type=positive_int)
    max_minutes: float = option(29.0, "wall-clock budget [min]", type=positive_float)
    threads: int = option(1, "torch CPU threads (the shipped seeds trained two at a time)", type=positive_int)
    lbfgs_steps: int = 0
    """No full-batch L-BFGS after Adam (the lattice's points are too many for it to pay)."""

    theta = "conditioned"
    """What the progress bars name the run."""

    @property
    def patience(self) -> int:
        """No early stopping: the schedule runs out (the kept state is the best validation one)."""
        return self.epochs

    def __post_init__(self) -> None:
        if "test" in self.splits or not self.splits:
            raise ValueError(f"splits must be at least one split and not test (got {list(self.splits)})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1) (got {self.val_fraction})")
        for name in ("costate_weight", "case_balance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {value})")


def conditioned_value_points(
    config: ConditionedValueTrainConfig, params: GameParams = DEFAULT_PARAMS
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None, tuple[float, float], dict[str, Any]]:
    """(training points, validation points, (s_V², s_λ²), counts) of ``config`` (the module docstring): each set
    maps ``x`` (N, 4), ``t``, ``theta`` (N, 2), ``value`` (N, 2), ``costate`` (N, 2, 4) = ∇ₓV, ``branch``,
    ``selected`` and ``w`` (mean 1 over the training points) to tensors, the resolved points left out."""
    manifest = load_manifest(config.data, params)
    stored: dict[str, set[str]] = {}
    for e in manifest["cases"].values():
        if e.get("certified") and e["split"] in config.splits:
            stored.setdefault(e["theta"], set()).add(e["split"])
    pairs = sorted(stored, key=theta_pair)
    if not pairs:
        raise ValueError(f"data set at {config.data} has no certified cases of splits {list(config.splits)}")
    train, val = [], []
    counts: dict[str, Any] = {"pairs": len(pairs), "train_cases": 0, "val_cases": 0}
    for k, theta in enumerate(pairs):
        splits = tuple(s for s in config.splits if s in stored[theta])
        data = load_training_data(config.data, theta, splits, params, value_gradient=config.value_gradient)
        fit, held = split_cases(len(data.case_ids), config.val_fraction, config.seed * 1000 + k)
        th = theta_pair(theta)
        for image, pair in ((data, th), (mirror(data), th[::-1])):
            branches = case_branches(image, params)
            for keep, out in ((fit, train), (held, val)):
                if len(keep):
                    pts = subset_points(image, keep, config.time_stride, config.split_weights, branches)
                    pts["theta"] = torch.tensor(pair, dtype=torch.float32).expand(len(pts["t"]), 2).clone()
                    out.append(pts)
        counts["train_cases"] += 2 * len(fit)
        counts["val_cases"] += 2 * len(held)
    cat = {key: torch.cat([p[key] for p in train]) for key in train[0]}
    vcat = {key: torch.cat([p[key] for p in val]) for key in val[0]} if val else None
    floor = float(cat["case_v2"].median())

    def weight(b: dict[str, torch.Tensor]) -> torch.Tensor:
        return (b.pop("case_v2") + floor) ** -config.case_balance * b.pop("split_w")

    w = weight(cat)
    mean = float(w.mean())
    cat["w"] = (w / mean).float()
    if vcat is not None:
        vcat["w"] = (weight(vcat) / mean).float()
    s_v2 = float(((cat["value"] ** 2).sum(-1) * cat["w"]).mean())
    s_l2 = float(((cat["costate"] ** 2).sum((-1, -2)) * cat["w"]).mean())
    cat = drop_resolved(cat, params)
    vcat = drop_resolved(vcat, params) if vcat is not None else None
    counts |= {"theta_pairs": pairs, "n_fit_points": int(cat["t"].shape[0])}
    return cat, vcat, (max(s_v2, 1e-12), max(s_l2, 1e-12)), counts


def train_conditioned_value_network(
    config: ConditionedValueTrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True
) -> tuple[ValueNetwork, dict[str, Any]]:
    """Train the θ-conditioned value network; returns it (its best validation state) and its metrics."""
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    train, val, scales, counts = conditioned_value_points(config, params)
    x, t = train["x"].double().numpy(), train["t"].double().numpy()
    penalty = free_value(x, t, params) - train["value"].double().numpy()
    norm = Normalisation.fit(x, t, penalty, train["w"].double().numpy())
    gen = torch.Generator().manual_seed(config.seed)
    net = ValueNetwork(None, params, ArchConfig(hidden=config.hidden, depth=config.depth), norm, gen)
    metrics = fit_values(net, train, val, scales, config, gen, start + 60.0 * config.max_minutes, progress)
    metrics |= counts | {"loss_scales": {"s_v2": scales[0], "s_lambda2": scales[1]}}
    metrics["train_seconds"] = time.perf_counter() - start
    if val is not None:
        metrics["val"] = _accuracy(ConditionedValueSet(net.eval()), val)
    return net, metrics


def _accuracy(value_set: ConditionedValueSet, b: dict[str, torch.Tensor]) -> dict[str, float]:
    """Value and gradient errors of the network on points of several θ pairs (``b["theta"]``): each pair's relative
    error, averaged with the pairs' point counts as weights."""
    parts = []
    for pair in torch.unique(b["theta"], dim=0):
        sel = (b["theta"] == pair).all(-1)
        model = _PairModel(value_set, (pair[0].item(), pair[1].item()))
        arrays = (b[k][sel].numpy() for k in ("x", "t", "value", "costate"))
        parts.append(accuracy(model, *arrays) | {"n_points": int(sel.sum())})
    n = sum(p["n_points"] for p in parts)
    return {k: sum(p[k] * p["n_points"] for p in parts) / n for k in ("value_rel_mae", "costate_rel_err")}


class _PairModel:
    """One θ pair of a conditioned value set as a per-pair model: ``model(x, t)`` and ``model.costate(x, t)``."""

    def __init__(self, value_set: ConditionedValueSet, theta: str | tuple[float, float]) -> None:
        self.net = value_set.network
        self.theta = torch.tensor(theta_pair(theta) if isinstance(theta, str) else theta, dtype=torch.float32)

    def __call__(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        xt, tt = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)
        with torch.inference_mode():
            return self.net(xt, tt, self.theta.expand(len(tt), 2)).double().numpy()

    def costate(self, x: np.ndarray, t: np.ndarray) -> np.ndarray:
        xt, tt = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)
        _, lam = self.net.value_and_costate(xt, tt, theta=self.theta.expand(len(tt), 2))
        return lam.detach().double().numpy()


def _cmd_train(args: argparse.Namespace) -> int:
    config = config_from_args(ConditionedValueTrainConfig, args)
    path, metrics = train_into(
        config.out,
        CONDITIONED_VALUE_FILE,
        "train-conditioned-value",
        args.force,
        lambda: train_conditioned_value_network(config, progress=not args.no_progress),
        lambda net, path, metrics: save_conditioned_value_network(
            net, path, {"train_config": asdict(config), "metrics": metrics}
        ),
    )
    val = metrics.get("val", {})
    print(
        f"{metrics['pairs']} stored pairs (and their mirror images), {metrics['n_fit_points']} points: "
        f"{metrics['train_seconds']:.0f} s, {metrics['steps']} steps ({metrics['stop_reason']}), validation value "
        f"rel MAE {100 * val.get('value_rel_mae', math.nan):.2f} %, gradient rel err "
        f"{100 * val.get('costate_rel_err', math.nan):.2f} % -> {path}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-conditioned-value``."""
    p = subparsers.add_parser(
        "train-conditioned-value", help="train the θ-conditioned value network on a lattice data set"
    )
    add_config_arguments(p, ConditionedValueTrainConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help=f"replace the {CONDITIONED_VALUE_FILE} that exists in --out")
    p.set_defaults(func=_cmd_train)


# ------------------------------------------------------------------------ accuracy
CONDITIONED_VALUE_TARGETS = {"held_out_rel_err": 0.05, "paper_ratio": 1.5}
"""Targets of the θ-conditioned value network: on the held-out pairs' test x0 the value and gradient relative
errors; on the paper's four pairs at most this many times the per-pair networks' test errors."""


def _test_with_gradients(data: str | Path, theta: str, params: GameParams):
    """(test split, its value gradients or None) of ``theta`` from ``data``, or of its mirror pair, mirrored."""
    from training.dataset.gradients import load_gradients

    test, swapped = stored_test_split(data, theta, params)
    try:
        gradient = load_gradients(data, test)
    except ValueError:  # no gradient files for this pair
        gradient = None
    if swapped:  # mirror() swaps the cars of the gradients as of the co-states
        if gradient is not None:
            gradient = mirror(replace(test, costate=gradient)).costate
        test = mirror(test)
    return test, gradient


def _row(model: Any, theta: str, test, gradient) -> dict[str, Any]:
    acc = accuracy(model, test.x, test.t, test.value, test.costate, gradient=gradient)
    keep = ~symmetric_tie(test.x0, theta_pair(theta))[test.case]
    grad = None if gradient is None else gradient[keep]
    sub = accuracy(model, test.x[keep], test.t[keep], test.value[keep], test.costate[keep], gradient=grad)
    return acc | {f"{k}_excl_ties": v for k, v in sub.items() if k != "n_points"} | {"n_cases": len(test.case_ids)}


def conditioned_value_report(
    model: str | Path | None = None,
    lattice: str | Path | None = None,
    nash: str | Path | None = None,
    per_pair: str | Path | None = None,
    params: GameParams = DEFAULT_PARAMS,
) -> dict[str, Any]:
    """Accuracy of the θ-conditioned value network (``model``: a file or directory; default the shipped one) on the
    test splits: per θ pair of ``lattice`` (both orders) and the held-out pairs, and on the paper's four pairs of
    ``nash`` beside the per-pair networks ``per_pair``. Each row has ``value_rel_mae``, ``costate_rel_err`` (∇V̂
    against the co-states λ), ``gradient_rel_err`` (against ∇V, where the data set has gradient files) and counts.
    Returns ``{"lattice": {pair: row}, "held_out": {pair: row}, "paper": {pair: {conditioned, per_pair, ratio}}}``.
    """
    from agents.value_net import load_value_model
    from training.dataset.format import default_data_dir

    lattice = lattice_data_dir() if lattice is None else Path(lattice)
    nash = default_data_dir() if nash is None else Path(nash)
    vs = load_conditioned_value_model(model, THETA_PAIRS, params)
    stored = set(certified_pairs(load_manifest(lattice, params), "test"))
    out: dict[str, Any] = {"lattice": {}, "held_out": {}, "paper": {}}
    for group, names in (("lattice", THETA_LATTICE), ("held_out", HELD_OUT_THETA_PAIRS)):
        for theta in names:
            if theta in stored or mirror_theta_pair(theta) in stored:
                test, gradient = _test_with_gradients(lattice, theta, params)
                out[group][theta] = _row(_PairModel(vs, theta), theta, test, gradient)
    for theta in THETA_PAIRS:
        test, gradient = _test_with_gradients(nash, theta, params)
        cond = _row(_PairModel(vs, theta), theta, test, gradient)
        per = _row(load_value_model(theta, per_pair, params), theta, test, gradient)
        key = "gradient_rel_err" if "gradient_rel_err" in per else "costate_rel_err"
        out["paper"][theta] = {
            "conditioned": cond,
            "per_pair": per,
            "value_ratio": cond["value_rel_mae"] / per["value_rel_mae"],
            "gradient_ratio": cond[key] / per[key],
        }
    return out


def print_value_report(report: dict[str, Any]) -> None:
    """The table of :func:`conditioned_value_report`."""
    print("θ-conditioned value network: test split of each θ pair, relative errors of V̂ (mean |V̂ − V| / mean |V|)")
    print("and of ∇V̂ against the value gradients ∇V (and the co-states λ); pairs θ1 > θ2 are their mirror pairs' data")
    print(f"{'theta':9s} {'points':>7s} {'value':>7s} {'no ties':>8s} {'∇V':>7s} {'no ties':>8s} {'λ':>7s}")
    for group in ("lattice", "held_out"):
        if group == "held_out":
            print(f"held out (target: errors <= {100 * CONDITIONED_VALUE_TARGETS['held_out_rel_err']:.0f} %):")
        for theta, r in report[group].items():
            grad, grad_nt = r.get("gradient_rel_err", math.nan), r.get("gradient_rel_err_excl_ties", math.nan)
            print(
                f"{theta:9s} {r['n_points']:7d} {100 * r['value_rel_mae']:6.2f}% "
                f"{100 * r['value_rel_mae_excl_ties']:7.2f}% {100 * grad:6.2f}% {100 * grad_nt:7.2f}% "
                f"{100 * r['costate_rel_err']:6.2f}%"
            )
    print()
    ratio = CONDITIONED_VALUE_TARGETS["paper_ratio"]
    print(f"The paper's four pairs: conditioned against per-pair networks, test split (target: ratio <= {ratio:g}x)")
    head = f"{'value cond':>10s} {'per-pair':>9s} {'ratio':>6s} {'∇V cond':>8s} {'per-pair':>9s} {'ratio':>6s}"
    print(f"{'theta':7s} {head}")
    for theta, r in report["paper"].items():
        c, p = r["conditioned"], r["per_pair"]
        key = "gradient_rel_err" if "gradient_rel_err" in p else "costate_rel_err"
        print(
            f"{theta:7s} {100 * c['value_rel_mae']:9.2f}% {100 * p['value_rel_mae']:8.2f}% {r['value_ratio']:6.2f} "
            f"{100 * c[key]:7.2f}% {100 * p[key]:8.2f}% {r['gradient_ratio']:6.2f}"
        )
