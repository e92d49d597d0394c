"""Fit the co-state networks to the data set's PMP co-states: ``python -m training train-costate``.

Points: those of the value networks' ``shipped`` recipe for the θ pair (:func:`training.value_nets.points.fit_points`:
its splits, split weights, case balance and time stride, the mirror pair's cases with the cars swapped, the
resolved points left out, the same validation cases), with targets the certified equilibria's own-speed co-states
λ1[v1], λ2[v2]. Loss: each point's own branch head against its co-state, scaled by the residual scale, plus
``branch_weight`` times the cross-entropy of the branch logit against the point's branch (only at equilibria the
game selects). Adam on seeded minibatches with a cosine schedule; the state with the best validation error of the
blended output is kept.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from agents.costate_net import CostateNetwork
from intersection_env.game import free_costate_core
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, paper_theta_pair, theta_pair
from training.cli import (
    add_config_arguments,
    add_theta_argument,
    config_from_args,
    option,
    parse_thetas,
    positive_float,
    positive_int,
)
from training.dataset.format import default_data_dir
from training.errors import CLIError
from training.io import atomic_write_json, write_lock
from training.value_nets.lbfgs import polish_lbfgs

__all__ = [
    "CONTROL_TOLERANCE",
    "COSTATE_TARGETS",
    "DEFAULT_COSTATE_OUT",
    "CostateTrainConfig",
    "costate_accuracy",
    "costate_report",
    "fit_costate_network",
    "own_costates",
    "polish_costate_network",
    "polish_existing_costate_network",
    "relative_error",
    "train_costate_network",
    "visited_costates",
]

DEFAULT_COSTATE_OUT = "runs/costate_nets"
"""Default output directory of ``train-costate`` (relative to the current directory)."""


@dataclass(frozen=True)
class CostateTrainConfig:
    """One co-state network training run (saved in the model's metadata)."""

    theta: str = "a_a"
    """θ pair (a name; on the command line ``--theta``, which takes several)."""
    data: str = option(str(default_data_dir()), "Nash data-set directory", shown="the shipped data/nash")
    out: str = option(DEFAULT_COSTATE_OUT, "directory to write <theta>.pt to (never the installed package)")
    seed: int = option(0, "seed of the weights, the validation split and the minibatch order")
    hidden: int = option(64, "hidden width", type=positive_int)
    depth: int = option(3, "hidden tanh layers", type=positive_int)
    steps: int = option(12000, "Adam steps (minibatches)", type=positive_int)
    batch_size: int = option(4096, "points per minibatch", type=positive_int)
    lr: float = option(3e-3, "Adam learning rate at the start (cosine schedule to 1 %)", type=positive_float)
    branch_weight: float = option(0.1, "weight of the branch logit's cross-entropy against the co-state error")
    case_balance: float = option(0.0, "p: weight points by (m_c + m̃)^−p as `train --case-balance` does; 0: uniform")
    train_weight: float = option(1.0, "extra weight of the t = 0 grid's cases (split train)", type=positive_float)
    val_every: int = option(100, "validate every this many steps (and L-BFGS iterations)", type=positive_int)
    lbfgs_steps: int = option(1500, "full-batch L-BFGS iterations after Adam, per round, to polish the fit; 0: none")
    lbfgs_rounds: int = option(
        1, "L-BFGS rounds of lbfgs_steps iterations, each a fresh L-BFGS from the best state so far", type=positive_int
    )
    max_minutes: float = option(20.0, "wall-clock budget [min]", type=positive_float)
    threads: int = option(1, "torch CPU threads", type=positive_int)

    def __post_init__(self) -> None:
        object.__setattr__(self, "theta", paper_theta_pair(self.theta)[0])
        if not (isinstance(self.lbfgs_steps, int) and self.lbfgs_steps >= 0):
            raise ValueError(f"lbfgs_steps must be an integer >= 0 (got {self.lbfgs_steps!r})")
        if not (math.isfinite(self.branch_weight) and self.branch_weight >= 0):
            raise ValueError(f"branch_weight must be a finite number >= 0 (got {self.branch_weight})")


def own_costates(costate: Any) -> Any:
    """The own-speed entries (λ1[v1], λ2[v2]) of full co-states (..., 2, 4) -> (..., 2) (numpy or torch)."""
    return costate[..., [0, 1], [1, 3]]


def relative_error(pred: Any, target: Any, weights: Any = None) -> float:
    """Σ w |pred − target| / Σ w |target| over every point (N,) and car: the co-state networks' accuracy measure
    (the relative mean absolute error, pooled over both cars, as the value networks' errors are)."""
    pred, target = np.asarray(pred, dtype=np.float64), np.asarray(target, dtype=np.float64)
    w = np.ones(target.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    den = (w[:, None] * np.abs(target)).sum()
    return float((w[:, None] * np.abs(pred - target)).sum() / den) if den > 0 else math.nan


def _points(config: CostateTrainConfig, params: GameParams) -> tuple[dict, dict | None, dict[str, int]]:
    """Training and validation points of the shipped value recipe (see the module docstring)."""
    from training.value_nets.config import TrainConfig
    from training.value_nets.points import fit_points

    tc = TrainConfig(
        theta=config.theta,
        data=config.data,
        arch="branched",
        value_gradient=False,
        seed=config.seed,
        case_balance=config.case_balance,
        split_weights={"train": config.train_weight} if config.train_weight != 1.0 else {},
    )
    fp = fit_points(tc, params)

    def pick(batch: dict | None) -> dict | None:
        if batch is None:
            return None
        n = batch["t"].shape[0]
        return {
            "x": batch["x"],
            "t": batch["t"],
            "y": own_costates(batch["costate"]),
            "branch": batch["branch"],
            "selected": batch["selected"].float(),
            "w": batch.get("w", torch.ones(n)),
        }

    counts = {"train_cases": fp.n_train_cases, "val_cases": fp.n_val_cases, "mirror_cases": fp.n_mirror_cases}
    return pick(fp.train), pick(fp.val), counts


def _normalisation(train: dict, params: GameParams) -> dict[str, Any]:
    x, t = train["x"].double().numpy(), train["t"].double().numpy()
    tau = params.horizon - t
    free = np.stack(
        [free_costate_core(x[:, 1], tau, params, np.clip), free_costate_core(x[:, 3], tau, params, np.clip)], -1
    )
    resid = train["y"].double().numpy() - free
    return {
        "x_mean": x.mean(0).tolist(),
        "x_scale": np.maximum(x.std(0), 1e-3).tolist(),
        "t_mean": float(t.mean()),
        "t_scale": float(max(t.std(), 1e-3)),
        "lam_scale": np.maximum(np.sqrt((resid**2).mean(0)), 1e-3).tolist(),
    }


def _loss(net: CostateNetwork, b: dict, branch_weight: float) -> torch.Tensor:
    heads, logit = net.branch_costates(b["x"], b["t"], b.get("theta"))
    own = heads[torch.arange(b["t"].shape[0]), b["branch"]]
    err = torch.nn.functional.smooth_l1_loss(own / net.lam_scale, b["y"] / net.lam_scale, reduction="none", beta=0.01)
    fit = (err.sum(-1) * b["w"]).mean()
    if branch_weight == 0:
        return fit
    ce = torch.nn.functional.binary_cross_entropy_with_logits(
        logit, (b["branch"] == 0).float(), weight=b["w"] * b["selected"]
    )
    return fit + branch_weight * ce


def _blended_error(net: CostateNetwork, b: dict) -> float:
    """Validation error of the heads blended by σ(ℓ), the logit as fitted (what selects the kept state)."""
    with torch.no_grad():
        heads, logit = net.branch_costates(b["x"], b["t"], b.get("theta"))
        w = torch.sigmoid(logit)[:, None]
        pred = w * heads[:, 0] + (1.0 - w) * heads[:, 1]
        return relative_error(pred.numpy(), b["y"].numpy(), b["w"].numpy())


def train_costate_network(
    config: CostateTrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True
) -> tuple[CostateNetwork, dict[str, Any]]:
    """Train one θ pair's co-state network; returns it and its metrics (errors, steps, seconds)."""
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    train, val, counts = _points(config, params)
    gen = torch.Generator().manual_seed(config.seed)
    net = CostateNetwork(
        theta_pair(config.theta), params, config.hidden, config.depth, _normalisation(train, params), gen
    )
    return net, {
        **counts,
        **fit_costate_network(net, train, val, gen, config, start, f"train-costate {config.theta}", progress),
    }


def fit_costate_network(
    net: CostateNetwork,
    train: dict[str, torch.Tensor],
    val: dict[str, torch.Tensor] | None,
    gen: torch.Generator,
    config: Any,
    start: float,
    desc: str,
    progress: bool = True,
) -> dict[str, Any]:
    """Fit ``net`` (per-pair or θ-conditioned) to the points ``train`` with Adam on minibatches drawn from ``gen``
    and a cosine schedule, keeping the state with the best validation error; ``config`` gives ``steps``,
    ``batch_size``, ``lr``, ``branch_weight``, ``val_every`` and ``max_minutes`` (counted from ``start``, a
    ``time.perf_counter()``), and optionally ``lbfgs_steps``: full-batch L-BFGS on the same loss afterwards
    (:func:`~training.value_nets.lbfgs.polish_lbfgs`). Returns the run's metrics (steps, seconds, errors, points)."""
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps, eta_min=0.01 * config.lr)
    n = train["t"].shape[0]
    best, best_state, steps = math.inf, None, 0
    deadline = start + 60.0 * config.max_minutes
    bar = tqdm(range(config.steps), desc=desc, disable=not progress, unit="step")
    for step in bar:
        idx = torch.randint(n, (min(config.batch_size, n),), generator=gen)
        loss = _loss(net, {k: v[idx] for k, v in train.items()}, config.branch_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        steps = step + 1
        if steps % config.val_every == 0 or steps == config.steps:
            err = _blended_error(net, val if val is not None else train)
            if err < best:
                best, best_state = err, {k: v.detach().clone() for k, v in net.state_dict().items()}
            bar.set_postfix(val=f"{100 * err:.2f}%", best=f"{100 * best:.2f}%")
        if time.perf_counter() > deadline:
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    lbfgs_done, rounds_done, stop = polish_costate_network(
        net, train, val, config, (best, best_state, steps), deadline, desc, progress
    )
    net.eval()
    return {
        "steps": steps,
        "lbfgs_steps": lbfgs_done,
        "lbfgs_rounds": rounds_done,
        "lbfgs_stop": stop,
        "train_seconds": time.perf_counter() - start,
        "train_rel_err": _blended_error(net, train),
        "val_rel_err": _blended_error(net, val) if val is not None else math.nan,
        "n_train_points": int(n),
    }


def polish_costate_network(
    net: CostateNetwork,
    train: dict[str, torch.Tensor],
    val: dict[str, torch.Tensor] | None,
    config: Any,
    best: tuple[float, dict | None, int],
    deadline: float,
    desc: str,
    progress: bool = True,
    first_round: int = 0,
) -> tuple[int, int, str | None]:
    """Full-batch L-BFGS on ``net``'s training loss: rounds ``first_round`` … ``config.lbfgs_rounds`` − 1 (1 when
    absent) of ``config.lbfgs_steps`` iterations (none when absent or 0), each round a fresh L-BFGS (its curvature
    history dropped) from the state with the best validation error so far (``best`` = (error, state, step) before
    the first of them); ``deadline`` a ``time.perf_counter()`` [s]. Loads the kept state into ``net``; returns
    (iterations done, rounds done in all, why it stopped early or ``None``)."""
    iterations = getattr(config, "lbfgs_steps", 0)
    rounds = getattr(config, "lbfgs_rounds", 1) if iterations else 0
    check = val if val is not None else train
    total, reason, done_rounds = 0, None, first_round
    for r in range(first_round, rounds):
        if r > first_round:  # the next round starts where a polish of the saved file would: the kept state
            best = (_blended_error(net, check), {k: v.detach().clone() for k, v in net.state_dict().items()}, best[2])
        if time.perf_counter() >= deadline:
            reason = f"time budget spent before L-BFGS round {r + 1}"
            break
        best, done, reason = polish_lbfgs(
            net,
            lambda: _loss(net, train, config.branch_weight),
            lambda: _blended_error(net, check),
            iterations,
            config.val_every,
            best,
            deadline,
            [],
            f"{desc} L-BFGS {r + 1}/{rounds}",
            progress,
        )
        if best[1] is not None:
            net.load_state_dict(best[1])
        total += done
        if reason is not None:
            break
        done_rounds = r + 1
    return total, done_rounds, reason


def polish_existing_costate_network(
    path: Path, config: CostateTrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True
) -> tuple[CostateNetwork, dict[str, Any]]:
    """The L-BFGS rounds of ``config`` that the network saved at ``path`` has not had (all of them on an Adam-only
    file): what a fresh run of ``config`` gives, since the Adam stage is seeded and each round starts afresh from
    the kept state, without repeating what was done. ``ValueError`` when the file was trained otherwise than
    ``config`` says (other than in ``lbfgs_rounds``, the budget and the paths), when its last round stopped early,
    or when it has every round already. Returns the network and the metadata to save (its metrics, updated)."""
    torch.set_num_threads(config.threads)
    net, meta = CostateNetwork.load(path, params)
    saved, metrics = dict(meta.get("train_config", {})), dict(meta.get("metrics", {}))
    # a file of the one-round recipe has neither key; its rounds were 1 if it was polished at all
    done_rounds = int(metrics.get("lbfgs_rounds", 1 if metrics.get("lbfgs_steps", 0) else 0))
    free = {"lbfgs_rounds", "max_minutes", "threads", "out", "data"} | ({"lbfgs_steps"} if not done_rounds else set())
    wanted = {k: v for k, v in asdict(config).items() if k not in free}
    differ = sorted(k for k, v in wanted.items() if saved.get(k, v) != v)
    if differ:
        raise ValueError(f"{path} was trained with other {', '.join(differ)} than asked; retrain it instead")
    if metrics.get("lbfgs_stop"):
        raise ValueError(f"{path}'s L-BFGS stopped early ({metrics['lbfgs_stop']}); retrain it instead")
    if done_rounds >= config.lbfgs_rounds:
        raise ValueError(
            f"{path} is polished already ({metrics['lbfgs_steps']} L-BFGS iterations in {done_rounds} round(s))"
        )
    start = time.perf_counter()
    train, val, _ = _points(config, params)
    state = {k: v.detach().clone() for k, v in net.state_dict().items()}
    best = (_blended_error(net, val if val is not None else train), state, int(metrics.get("steps", 0)))
    deadline = start + 60.0 * config.max_minutes - float(metrics.get("train_seconds", 0.0))
    net.train()
    done, rounds, stop = polish_costate_network(
        net, train, val, config, best, deadline, f"polish {config.theta}", progress, first_round=done_rounds
    )
    net.eval()
    metrics.update(
        lbfgs_steps=int(metrics.get("lbfgs_steps", 0)) + done,
        lbfgs_rounds=rounds,
        lbfgs_stop=stop,
        lbfgs_seconds=float(metrics.get("lbfgs_seconds", 0.0)) + time.perf_counter() - start,
        train_seconds=float(metrics.get("train_seconds", 0.0)) + time.perf_counter() - start,
        train_rel_err=_blended_error(net, train),
        val_rel_err=_blended_error(net, val) if val is not None else math.nan,
    )
    return net, {"theta_pair": config.theta, "train_config": asdict(config), "metrics": metrics}


CONTROL_TOLERANCE = 0.25
"""[m/s²] How close the rule's action clip(λ̂[v]/2) must be to the certified equilibrium's clip(λ[v]/2)."""
COSTATE_TARGETS = {"test_rel_err": 0.05, "visited_rel_err": 0.10, "visited_control_share": 0.95}
"""Targets of the co-state networks: relative error on the test split and on the visited-state sets pooled, and
the share of visited (state, car) pairs whose action is within :data:`CONTROL_TOLERANCE`."""


def costate_accuracy(
    costate_set: Any, theta: str, x: Any, t: Any, costate: Any, params: GameParams = DEFAULT_PARAMS
) -> dict[str, float]:
    """Errors of θ pair ``theta``'s network of ``costate_set`` at states x (M, 4), t (M,) against full co-states
    (M, 2, 4): ``rel_err`` (:func:`relative_error` of λ̂ᵢ[vᵢ]), ``control_share`` (share of (state, car) pairs
    whose clip(λ̂/2) is within :data:`CONTROL_TOLERANCE` of clip(λ/2)), ``control_mae`` [m/s²] and ``n``."""
    from agents.decision import costate_control

    k = costate_set.theta_pairs.index(theta)
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if len(t) == 0:
        return {"rel_err": math.nan, "control_share": math.nan, "control_mae": math.nan, "n": 0}
    p = len(costate_set.theta_pairs)
    pred = costate_set.costates(np.broadcast_to(x, (p, *x.shape)), np.broadcast_to(t, (p, len(t))))[k]
    y = own_costates(np.asarray(costate, dtype=np.float64))
    du = np.abs(costate_control(pred, params) - costate_control(y, params))
    return {
        "rel_err": relative_error(pred, y),
        "control_share": float((du <= CONTROL_TOLERANCE + 1e-12).mean()),
        "control_mae": float(du.mean()),
        "n": len(t),
    }


def visited_costates(visited: list[Path], theta: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The certified states of θ pair ``theta`` in the visited-state sets ``visited`` pooled: x (M, 4), t (M,) and
    their co-states (M, 2, 4); None when no set has the pair."""
    xs, ts, lams = [], [], []
    for d in visited:
        f = Path(d) / f"{theta}.npz"
        if f.is_file():
            with np.load(f) as z:
                ok = z["certified"].astype(bool)
                xs.append(z["x"][ok])
                ts.append(z["t"][ok])
                lams.append(z["costate"][ok])
    return (np.concatenate(xs), np.concatenate(ts), np.concatenate(lams)) if xs else None


def costate_report(
    data: str | Path | None = None,
    costate_models: str | Path | None = None,
    thetas: Any = None,
    visited: list[Path] | None = None,
    params: GameParams = DEFAULT_PARAMS,
) -> dict[str, dict[str, Any]]:
    """Accuracy of the co-state networks per θ pair: on the test split (``test_*``, and without the symmetric-tie
    x0, ``test_excl_ties_*``) and on the certified states of the visited-state sets pooled (``visited_*``, and
    without the states of two alike cars, ``visited_excl_ties_*``). The targets count every point."""
    from agents.costate_net import load_costate_models
    from intersection_env.game import symmetric_tie
    from training.dataset.format import load_split

    data = default_data_dir() if data is None else data
    names = tuple(thetas) if thetas is not None else tuple(THETA_PAIRS)
    cs = load_costate_models(names, costate_models, params)
    out: dict[str, dict[str, Any]] = {}
    for theta in names:
        test = load_split(data, theta, "test", params)
        row = {f"test_{k}": v for k, v in costate_accuracy(cs, theta, test.x, test.t, test.costate, params).items()}
        keep = ~symmetric_tie(test.x0, theta_pair(theta))[test.case]
        sub = costate_accuracy(cs, theta, test.x[keep], test.t[keep], test.costate[keep], params)
        row.update({f"test_excl_ties_{k}": v for k, v in sub.items()})
        points = visited_costates(visited or [], theta)
        if points is not None:
            acc = costate_accuracy(cs, theta, *points, params)
            row.update({f"visited_{k}": v for k, v in acc.items()})
            keep = ~symmetric_tie(points[0], theta_pair(theta))  # a state whose cars are alike: either may go first
            acc = costate_accuracy(cs, theta, *(a[keep] for a in points), params)
            row.update({f"visited_excl_ties_{k}": v for k, v in acc.items()})
        row["meets_targets"] = bool(
            row["test_rel_err"] <= COSTATE_TARGETS["test_rel_err"]
            and row.get("visited_rel_err", math.inf) <= COSTATE_TARGETS["visited_rel_err"]
            and row.get("visited_control_share", 0.0) >= COSTATE_TARGETS["visited_control_share"]
        )
        out[theta] = row
    return out


def _cmd_train_costate(args: argparse.Namespace) -> int:
    thetas = parse_thetas(args.theta)
    base = config_from_args(CostateTrainConfig, args)
    out = Path(base.out)
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out} is a file; give a directory for the <theta>.pt networks")
    if args.polish_existing and not base.lbfgs_steps:
        raise CLIError("--polish-existing needs --lbfgs-steps N > 0")
    out.mkdir(parents=True, exist_ok=True)
    with write_lock(out, "train-costate"):
        for theta in thetas:
            path = out / f"{theta}.pt"
            config = CostateTrainConfig(**{**asdict(base), "theta": theta})
            if args.polish_existing:
                try:
                    net, meta = polish_existing_costate_network(path, config, progress=not args.no_progress)
                except (ValueError, FileNotFoundError) as exc:
                    raise CLIError(str(exc)) from None
                _save(net, meta, path)
                continue
            if path.exists() and args.skip_existing:
                print(f"{theta}: {path} exists, skipped (--skip-existing)")
                continue
            if path.exists() and not args.force:
                raise CLIError(f"{path} already holds a network; pass --force to replace it or --skip-existing")
            try:
                net, metrics = train_costate_network(config, progress=not args.no_progress)
            except (ValueError, FileNotFoundError) as exc:
                raise CLIError(str(exc)) from None
            _save(net, {"theta_pair": theta, "train_config": asdict(config), "metrics": metrics}, path)
    return 0


def _save(net: CostateNetwork, meta: dict[str, Any], path: Path) -> None:
    metrics = meta["metrics"]
    polish = f" + {metrics['lbfgs_steps']} L-BFGS" if metrics.get("lbfgs_steps") else ""
    if metrics.get("lbfgs_stop"):
        polish += f" (stopped: {metrics['lbfgs_stop']})"
    net.save(path, meta)
    atomic_write_json(path.with_suffix(".json"), meta, sort_keys=True)
    print(
        f"{meta['theta_pair']}: {metrics['train_seconds']:.0f} s, {metrics['steps']} steps{polish}, "
        f"validation co-state rel err {100 * metrics['val_rel_err']:.2f} % "
        f"(train {100 * metrics['train_rel_err']:.2f} %) -> {path}"
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-costate``: the :class:`CostateTrainConfig` flags, ``--theta T [T ...]`` and the run's switches."""
    p = subparsers.add_parser("train-costate", help="train the co-state networks on a Nash data set")
    add_theta_argument(p, help="θ pairs to train, car 1 first")
    add_config_arguments(p, CostateTrainConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    existing = p.add_mutually_exclusive_group()
    existing.add_argument("--skip-existing", action="store_true", help="resume: leave θ pairs already in --out")
    existing.add_argument("--force", action="store_true", help="replace networks that already exist in --out")
    existing.add_argument(
        "--polish-existing",
        action="store_true",
        help="run only the L-BFGS stage (--lbfgs-steps) on the Adam-only networks in --out, replacing them",
    )
    p.set_defaults(func=_cmd_train_costate)
