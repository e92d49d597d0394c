"""Training of the value networks: ``python -m training train``.

Fits one network per θ pair on a Nash data set (:mod:`training.value_nets.points`, loss
:mod:`training.value_nets.loss`) with the run's :class:`~training.value_nets.config.TrainConfig`; without flags a
run is the recipe of the shipped network of its θ pair. The config and metrics are saved beside the model
(``<out>/<theta>.json``). The default ``--out`` is ``runs/value_nets`` under the current directory, never the
shipped ``agents/models``; a directory that already holds a model of the θ pair is refused unless ``--force``.

Optimiser: Adam (cosine decay, seeded minibatches) and then full-batch L-BFGS (strong-Wolfe line search) until the
step or wall-clock budget is spent; validation on held-out training *cases* (never points of a case seen in
training) decides early stopping and which state is kept.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from agents.value_net import Normalisation, ValueModel, ValueNetwork, model_path, swap_twin
from intersection_env.game import free_value
from intersection_env.params import DEFAULT_PARAMS, GameParams, mirror_theta_pair, theta_pair
from training.cli import add_config_arguments, add_theta_argument, config_from_args, parse_thetas
from training.dataset.format import TrajectoryData
from training.errors import CLIError
from training.value_nets.accuracy import accuracy
from training.value_nets.config import DEFAULT_OUT, RECIPES, TrainConfig
from training.value_nets.lbfgs import finite_grads, polish_lbfgs
from training.value_nets.loss import objective, supervised_loss
from training.value_nets.points import fit_points

__all__ = [
    "TrainResult",
    "register",
    "run_model_paths",
    "run_train",
    "selected_accuracy",
    "train_value_model",
]


@dataclass
class TrainResult:
    """Outcome of :func:`train_value_model`."""

    model: ValueModel
    metrics: dict[str, Any] = field(default_factory=dict)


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
        Training points; default the points of ``config.splits``
        (:func:`~training.value_nets.points.load_training_data`).
    mirror_data : TrajectoryData, optional
        Extra training cases already mirrored into this θ pair (:func:`~training.value_nets.points.mirror`);
        default, when ``config.mirror``, the mirrored splits of the mirror θ pair (θ2, θ1) from ``config.data``.
    progress : bool
        Show a tqdm bar.

    Returns
    -------
    TrainResult
        The model (best validation state) and metrics: losses, the accuracy of :func:`selected_accuracy` on the
        training and validation points, steps, seconds.
    """
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    points = fit_points(config, params, data, mirror_data)
    train, val, scales = points.train, points.val, points.scales
    arch = config.arch_config()
    # the MLP fits the penalty V_free − V ≥ 0; scale its outputs to it
    target = free_value(train["x"].numpy(), train["t"].numpy(), params) - train["value"].numpy().astype(np.float64)
    weights = train["w"].numpy() if "w" in train else None
    norm = Normalisation.fit(train["x"].numpy(), train["t"].numpy(), target, weights)
    gen = torch.Generator().manual_seed(config.seed)
    budget = 60.0 * config.max_minutes
    n = int(train["t"].shape[0])
    net = ValueNetwork(theta_pair(config.theta), params, arch, norm, generator=gen)
    metrics: dict[str, Any] = fit_values(net, train, val, scales, config, gen, start + budget, progress)
    model = ValueModel(config.theta, net)
    metrics |= {
        "train_seconds": time.perf_counter() - start,
        "n_train_cases": points.n_train_cases,
        "n_val_cases": points.n_val_cases,
        "n_mirror_cases": points.n_mirror_cases,
        "n_train_points": int(points.train_all["t"].shape[0]),
        "n_fit_points": n,
        "loss_scales": {"s_v2": scales[0], "s_lambda2": scales[1]},
        "train": selected_accuracy(model, points.train_all),
    }
    if points.val_all is not None:
        metrics["val"] = selected_accuracy(model, points.val_all)
    model.metadata = {"train_config": asdict(config), "metrics": metrics}
    return TrainResult(model, metrics)


def fit_values(
    net: ValueNetwork,
    train: dict[str, torch.Tensor],
    val: dict[str, torch.Tensor] | None,
    scales: tuple[float, float],
    config: TrainConfig,
    gen: torch.Generator,
    deadline: float,
    progress: bool,
) -> dict[str, Any]:
    """Adam (cosine lr, minibatches drawn from ``gen``) then full-batch L-BFGS (:func:`polish_lbfgs`) on the loss,
    until ``config`` limits or the ``time.perf_counter`` ``deadline`` [s]; leaves ``net`` at its best validation
    state. Returns the step counts, the kept state's step and validation loss, the stop reason and the history."""
    s_v2, s_l2 = scales
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    lr_min = config.lr * config.lr_final_fraction
    n = train["t"].shape[0]
    best = (math.inf, None, 0)
    history: list[dict[str, float]] = []
    bar = tqdm(range(config.epochs), desc=f"train {config.theta}", disable=not progress, file=sys.stderr)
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
        loss, lv, ll = objective(net, batch, scales, config)
        if torch.isfinite(loss):  # a minibatch whose loss or gradient is not finite is skipped, never applied
            loss.backward()
            if finite_grads(net):
                opt.step()
        last = step % config.val_every == 0 or step == config.epochs - 1
        if last:
            if val is not None:
                vl = supervised_loss(net, val, s_v2, s_l2, config.costate_weight, False, config.own_costate_weight)[0]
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
        c, own = config.costate_weight, config.own_costate_weight
        best, lbfgs_done, lbfgs_stop = polish_lbfgs(
            net,
            lambda: objective(net, train, scales, config)[0],
            None if val is None else lambda: float(supervised_loss(net, val, s_v2, s_l2, c, False, own)[0].detach()),
            config.lbfgs_steps,
            config.val_every,
            best,
            deadline,
            history,
            f"L-BFGS {config.theta}",
            progress,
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


def selected_accuracy(model: ValueModel, batch: dict[str, torch.Tensor]) -> dict[str, float]:
    """:func:`~training.value_nets.accuracy.accuracy` of ``model`` on the points of ``batch`` whose equilibrium is
    the game's selection (``batch["selected"]``; all points without it): the network's value is that one's."""
    if "selected" in batch:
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
def _written(config: TrainConfig) -> set[str]:
    """The θ pairs whose model ``config``'s run writes."""
    return {config.theta} | ({mirror_theta_pair(config.theta)} if config.swap_twin else set())


def _cmd_train(args: argparse.Namespace) -> int:
    thetas = parse_thetas(args.theta)
    out = Path(DEFAULT_OUT if args.out is None else args.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file; give a directory for the <theta>.pt models")
    todo: list[TrainConfig] = []
    for theta in thetas:  # every refusal before any training
        if any(theta in _written(c) for c in todo):
            continue  # a run already planned writes it
        config = config_from_args(TrainConfig, args, theta=theta)
        trainer = RECIPES[config.recipe].twins.get(theta)
        if trainer is not None:  # the recipe makes this model as another pair's swap twin
            by_trainer = config_from_args(TrainConfig, args, theta=trainer)
            if by_trainer.swap_twin:
                print(f"{theta}: written by the {trainer} run as its swap twin")
                config = by_trainer
        if any(_written(config) & _written(c) for c in todo):
            continue
        paths = run_model_paths(config.theta, out, config.swap_twin)
        there = [p for p in paths if p.exists()]
        if there and args.skip_existing and len(there) == len(paths):
            print(f"{config.theta}: {', '.join(map(str, there))} exist(s), skipped (--skip-existing)")
        elif there and not args.force:
            raise CLIError(
                f"{there[0]} already holds a model; pass --force to replace it"
                + ("" if config.swap_twin else ", --skip-existing to keep it")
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
        paths = run_model_paths(config.theta, config.out, config.swap_twin)
        twin = f" and {paths[1]} (its swap twin)" if config.swap_twin else ""
        print(
            f"{config.theta}: {m['train_seconds']:.0f} s, {m['steps']} steps ({m['stop_reason']}), validation "
            f"value rel MAE {100 * val['value_rel_mae']:.2f} %, co-state rel err "
            f"{100 * val['costate_rel_err']:.2f} % -> {paths[0]}{twin}"
        )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train``: one flag per :class:`TrainConfig` option, ``--theta T [T ...]`` and the run's switches."""
    p = subparsers.add_parser(
        "train",
        help="train the value networks on a Nash data set",
        description="Train one value network per θ pair; every flag not given is the recipe's (by default the run "
        "that made the shipped network of the θ pair).",
    )
    add_theta_argument(p, help="θ pairs to train, car 1 first")
    add_config_arguments(p, TrainConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    existing = p.add_mutually_exclusive_group()
    existing.add_argument(
        "--skip-existing", action="store_true", help="resume: leave θ pairs whose model already exists in --out"
    )
    existing.add_argument("--force", action="store_true", help="replace models that already exist in --out")
    p.set_defaults(func=_cmd_train)
