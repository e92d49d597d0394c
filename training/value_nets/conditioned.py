"""The θ-conditioned co-state network, one for every θ pair: ``python -m training train-conditioned``.

Points: every θ pair stored in a lattice data set (``generate --theta lattice``: the pairs θ1 <= θ2, the others
being their mirror images), its splits but the test split, each case's points at a time stride; per pair a
seeded share of the cases is kept for validation, and the training cases' mirror images (cars swapped, θ
swapped: :func:`training.value_nets.points.mirror`) stand for the pair (θ2, θ1). Targets, loss and kept state
are those of the per-pair co-state networks (:mod:`training.value_nets.costate`), with θ as two more inputs.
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

from agents.costate_net import CONDITIONED_FILE, CostateNetwork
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
from training.dataset.format import certified_pairs, lattice_data_dir, load_manifest, load_splits
from training.errors import CLIError
from training.io import atomic_write_json, train_into
from training.value_nets.costate import _normalisation, fit_costate_network, own_costates
from training.value_nets.points import case_branches, mirror, split_cases, stored_test_split, subset_points

__all__ = [
    "DEFAULT_LATTICE_DIR",
    "ConditionedTrainConfig",
    "lattice_pairs",
    "lattice_points",
    "train_conditioned_network",
]

DEFAULT_LATTICE_DIR = lattice_data_dir()
"""The lattice data set of the repository (``data/lattice``): the 15 pairs θ1 <= θ2 of {1, …, 5}² and the
held-out pairs' test split."""


@dataclass(frozen=True)
class ConditionedTrainConfig:
    """One θ-conditioned co-state network training run (saved in the model's metadata)."""

    data: str = option(str(DEFAULT_LATTICE_DIR), "lattice data-set directory", shown="the repository's data/lattice")
    out: str = option("runs/conditioned", f"directory to write {CONDITIONED_FILE} to (never the installed package)")
    splits: tuple[str, ...] = option(("train", "train_other", "wide"), "splits fitted (never test)", type=str)
    seed: int = option(0, "seed of the weights, the validation cases and the minibatch order")
    hidden: int = option(128, "hidden width", type=positive_int)
    depth: int = option(3, "hidden tanh layers", type=positive_int)
    steps: int = option(16000, "Adam steps (minibatches)", type=positive_int)
    batch_size: int = option(4096, "points per minibatch", type=positive_int)
    lr: float = option(3e-3, "Adam learning rate at the start (cosine schedule to 1 %)", type=positive_float)
    branch_weight: float = option(0.1, "weight of the branch logit's cross-entropy against the co-state error")
    time_stride: int = option(3, "every this many points of a case", type=positive_int)
    val_fraction: float = option(0.1, "share of each pair's cases kept for validation and the kept state")
    val_every: int = option(250, "validate every this many steps", type=positive_int)
    max_minutes: float = option(29.0, "wall-clock budget [min]", type=positive_float)
    threads: int = option(1, "torch CPU threads (the shipped seeds trained two at a time)", type=positive_int)

    def __post_init__(self) -> None:
        if "test" in self.splits or not self.splits:
            raise ValueError(f"splits must be at least one split and not test (got {list(self.splits)})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1) (got {self.val_fraction})")
        if not (math.isfinite(self.branch_weight) and self.branch_weight >= 0):
            raise ValueError(f"branch_weight must be a finite number >= 0 (got {self.branch_weight})")


def lattice_pairs(data: str | Path, split: str = "test", params: GameParams = DEFAULT_PARAMS) -> list[str]:
    """θ pairs with certified cases of ``split`` in the data set at ``data``, sorted by (θ1, θ2)."""
    return certified_pairs(load_manifest(data, params), split)


def _with_theta(batch: dict[str, torch.Tensor], theta: tuple[float, float]) -> dict[str, torch.Tensor]:
    n = batch["t"].shape[0]
    return {
        "x": batch["x"],
        "t": batch["t"],
        "theta": torch.tensor(theta, dtype=torch.float32).expand(n, 2).clone(),
        "y": own_costates(batch["costate"]),
        "branch": batch["branch"],
        "selected": batch["selected"].float(),
        "w": torch.ones(n),
    }


def lattice_points(
    config: ConditionedTrainConfig, params: GameParams = DEFAULT_PARAMS
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None, dict[str, Any]]:
    """(training points, validation points, counts) of ``config`` (see the module docstring). Each set maps ``x``
    (N, 4), ``t`` (N,), ``theta`` (N, 2), ``y`` (N, 2) = λ1[v1], λ2[v2], ``branch``, ``selected``, ``w``."""
    cases = load_manifest(config.data, params)["cases"].values()
    stored: dict[str, set[str]] = {}  # θ pair -> its splits among config.splits
    for e in cases:
        if e["split"] in config.splits:
            stored.setdefault(e["theta"], set()).add(e["split"])
    pairs = sorted(stored, key=theta_pair)
    if not pairs:
        raise ValueError(f"data set at {config.data} has no cases of splits {list(config.splits)}")
    train, val = [], []
    counts: dict[str, Any] = {"pairs": len(pairs), "train_cases": 0, "val_cases": 0, "mirror_cases": 0}
    for k, theta in enumerate(pairs):
        data = load_splits(config.data, theta, [s for s in config.splits if s in stored[theta]], params)
        fit, held = split_cases(len(data.case_ids), config.val_fraction, config.seed * 1000 + k)
        th = theta_pair(theta)
        branches = case_branches(data, params)
        train.append(_with_theta(subset_points(data, fit, config.time_stride, None, branches), th))
        if len(held):
            val.append(_with_theta(subset_points(data, held, config.time_stride, None, branches), th))
        image = mirror(data)
        image_branches = case_branches(image, params)
        train.append(_with_theta(subset_points(image, fit, config.time_stride, None, image_branches), th[::-1]))
        if len(held):
            val.append(_with_theta(subset_points(image, held, config.time_stride, None, image_branches), th[::-1]))
        counts["train_cases"] += len(fit)
        counts["val_cases"] += len(held)
        counts["mirror_cases"] += len(fit)

    def cat(parts: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor] | None:
        return {key: torch.cat([p[key] for p in parts]) for key in parts[0]} if parts else None

    counts["theta_pairs"] = pairs
    return cat(train), cat(val), counts  # type: ignore[return-value]


def train_conditioned_network(
    config: ConditionedTrainConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True
) -> tuple[CostateNetwork, dict[str, Any]]:
    """Train the θ-conditioned co-state network; returns it and its metrics (errors, steps, seconds)."""
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    train, val, counts = lattice_points(config, params)
    gen = torch.Generator().manual_seed(config.seed)
    net = CostateNetwork(None, params, config.hidden, config.depth, _normalisation(train, params), gen)
    return net, {**counts, **fit_costate_network(net, train, val, gen, config, start, "train-conditioned", progress)}


def _cmd_train_conditioned(args: argparse.Namespace) -> int:
    config = config_from_args(ConditionedTrainConfig, args)

    def save(net: CostateNetwork, path: Path, metrics: dict) -> None:
        meta = {"train_config": asdict(config), "metrics": metrics}
        net.save(path, meta)
        atomic_write_json(path.with_suffix(".json"), meta, sort_keys=True)

    path, metrics = train_into(
        config.out,
        CONDITIONED_FILE,
        "train-conditioned",
        args.force,
        lambda: train_conditioned_network(config, progress=not args.no_progress),
        save,
    )
    print(
        f"{metrics['pairs']} stored pairs (and their mirror images), {metrics['n_train_points']} points: "
        f"{metrics['train_seconds']:.0f} s, {metrics['steps']} steps, validation co-state rel err "
        f"{100 * metrics['val_rel_err']:.2f} % (train {100 * metrics['train_rel_err']:.2f} %) -> {path}"
    )
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-conditioned``: the :class:`ConditionedTrainConfig` flags and the run's switches."""
    p = subparsers.add_parser(
        "train-conditioned", help="train the θ-conditioned co-state network on a lattice data set"
    )
    add_config_arguments(p, ConditionedTrainConfig)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help=f"replace the {CONDITIONED_FILE} that exists in --out")
    p.set_defaults(func=_cmd_train_conditioned)
    register_report(subparsers)


CONDITIONED_TARGETS = {"held_out_rel_err": 0.05, "held_out_closed_loop": 0.90, "paper_ratio": 1.5}
"""Targets of the θ-conditioned network: on the held-out pairs' test x0 the co-state relative error and the share
of x0 (without symmetric ties) whose complete-information ``"costate"`` play has the equilibrium's first car and
social value within :data:`CLOSED_LOOP_TOLERANCE`; on the paper's four pairs at most this many times the per-pair
networks' test error."""
CLOSED_LOOP_TOLERANCE = 0.05
"""Relative social-value tolerance of the closed loop."""


def _pair_test_data(data: str | Path, theta: str, params: GameParams):
    """The test split of ``theta`` from ``data``, or its mirror pair's mirrored."""
    test, swapped = stored_test_split(data, theta, params)
    return mirror(test) if swapped else test


def conditioned_report(
    model: str | Path | None = None,
    lattice: str | Path | None = None,
    nash: str | Path | None = None,
    per_pair: str | Path | None = None,
    visited: list[Path] | None = None,
    params: GameParams = DEFAULT_PARAMS,
) -> dict[str, Any]:
    """Accuracy of the θ-conditioned co-state network (``model``: a file or directory; default the shipped one).

    ``lattice`` (default :data:`DEFAULT_LATTICE_DIR`): per θ pair of the lattice (both orders) and the held-out
    pairs, the test split's co-state relative error with and without symmetric-tie x0 and the share of (state,
    car) pairs whose action is within :data:`~training.value_nets.costate.CONTROL_TOLERANCE`. ``nash`` (default the
    shipped data set) and ``per_pair`` (default the shipped per-pair networks): on the paper's four pairs, both
    networks' test errors and, with ``visited`` (default the shipped visited-state sets), pooled visited errors.
    Returns ``{"lattice": {pair: row}, "held_out": {pair: row}, "paper": {pair: row}}``.
    """
    from agents.costate_net import load_conditioned_costate_model, load_costate_models
    from intersection_env.game import symmetric_tie
    from training.dataset.format import default_data_dir
    from training.value_nets.accuracy import default_visited_dirs
    from training.value_nets.closed_loop import summarise_play
    from training.value_nets.costate import costate_accuracy, visited_costates

    lattice = DEFAULT_LATTICE_DIR if lattice is None else Path(lattice)
    nash = default_data_dir() if nash is None else Path(nash)
    visited = default_visited_dirs() if visited is None else visited
    cs = load_conditioned_costate_model(model, THETA_PAIRS, params)
    out: dict[str, Any] = {"lattice": {}, "held_out": {}, "paper": {}}

    def test_row(set_, theta: str, test) -> dict[str, Any]:
        row = {f"test_{k}": v for k, v in costate_accuracy(set_, theta, test.x, test.t, test.costate, params).items()}
        keep = ~symmetric_tie(test.x0, theta_pair(theta))[test.case]
        sub = costate_accuracy(set_, theta, test.x[keep], test.t[keep], test.costate[keep], params)
        return row | {f"test_excl_ties_{k}": v for k, v in sub.items()}

    manifest = load_manifest(lattice, params)
    stored = set(certified_pairs(manifest, "test"))
    for group, names in (("lattice", THETA_LATTICE), ("held_out", HELD_OUT_THETA_PAIRS)):
        for theta in names:
            if theta not in stored and mirror_theta_pair(theta) not in stored:
                continue
            test = _pair_test_data(lattice, theta, params)
            out[group][theta] = test_row(cs.with_pairs([theta]), theta, test) | {"stored": theta in stored}
            if theta in stored:  # the closed loop needs the manifest's first car of each case
                states, returns = costate_play(cs.with_pairs([theta]), test.x0, theta, params)
                play = summarise_play(test, manifest, theta, states, returns, params, CLOSED_LOOP_TOLERANCE)
                for mode, report in play.items():
                    out[group][theta][f"closed_loop_{mode}"] = report.both_excl_ties
    per = load_costate_models(THETA_PAIRS, per_pair, params)
    for theta in THETA_PAIRS:
        test = load_splits(nash, theta, ["test"], params)
        row = {"conditioned": test_row(cs.with_pairs([theta]), theta, test), "per_pair": test_row(per, theta, test)}
        points = visited_costates(visited, theta)
        if points is not None:
            for key, set_ in (("conditioned", cs.with_pairs([theta])), ("per_pair", per)):
                acc = costate_accuracy(set_, theta, *points, params)
                row[key].update({f"visited_{k}": v for k, v in acc.items()})
        row["test_ratio"] = row["conditioned"]["test_rel_err"] / row["per_pair"]["test_rel_err"]
        out["paper"][theta] = row
    return out


def _cmd_conditioned_report(args: argparse.Namespace) -> int:
    from training.io import strict_json

    if args.kind == "value":
        from training.value_nets.conditioned_value import conditioned_value_report, print_value_report

        try:
            report = conditioned_value_report(args.model, args.lattice, args.data, args.value_models)
        except (ValueError, FileNotFoundError) as exc:
            raise CLIError(str(exc)) from None
        print(strict_json(report)) if args.json else print_value_report(report)
        return 0
    try:
        report = conditioned_report(args.model, args.lattice, args.data, args.costate_models)
    except (ValueError, FileNotFoundError) as exc:
        raise CLIError(str(exc)) from None
    if args.json:
        print(strict_json(report))
        return 0
    print("θ-conditioned co-state network: test split of each θ pair (relative error of λ̂ᵢ[vᵢ], share of actions")
    print("within 0.25 m/s² of the certified equilibrium's); pairs θ1 > θ2 are their mirror pairs' data, cars swapped")
    print("closed loop: complete-information play, same first car and social value within 5 % of the equilibrium,")
    print("share of test x0 without symmetric ties, rewards sampled / integrated over each 0.05 s step")
    print(f"{'theta':9s} {'points':>7s} {'rel err':>8s} {'no ties':>8s} {'actions':>8s} {'closed loop':>16s}")
    for group in ("lattice", "held_out"):
        if group == "held_out":
            print(
                f"held out (targets: rel err <= {100 * CONDITIONED_TARGETS['held_out_rel_err']:.0f} %, closed loop >= "
                f"{100 * CONDITIONED_TARGETS['held_out_closed_loop']:.0f} %):"
            )
        for theta, r in report[group].items():
            errors = f"{100 * r['test_rel_err']:7.2f}% {100 * r['test_excl_ties_rel_err']:7.2f}%"
            loop = (
                f"{100 * r['closed_loop_sampled']:6.1f}% / {100 * r['closed_loop_integrated']:5.1f}%"
                if "closed_loop_sampled" in r
                else ""
            )
            print(f"{theta:9s} {r['test_n']:7d} {errors} {100 * r['test_control_share']:7.1f}% {loop:>16s}")
    print()
    print(
        "The paper's four pairs: conditioned against per-pair networks, test split and visited-state sets pooled "
        f"(target: conditioned test error <= {CONDITIONED_TARGETS['paper_ratio']:g}x per-pair)"
    )
    print(f"{'theta':7s} {'test cond':>10s} {'per-pair':>9s} {'ratio':>6s} {'visited cond':>13s} {'per-pair':>9s}")
    for theta, r in report["paper"].items():
        c, p = r["conditioned"], r["per_pair"]
        vis = (
            f"{100 * c['visited_rel_err']:12.2f}% {100 * p['visited_rel_err']:8.2f}%" if "visited_rel_err" in c else ""
        )
        print(
            f"{theta:7s} {100 * c['test_rel_err']:9.2f}% {100 * p['test_rel_err']:8.2f}% {r['test_ratio']:6.2f} {vis}"
        )
    return 0


def register_report(subparsers: argparse._SubParsersAction) -> None:
    """Add ``conditioned-report``."""
    p = subparsers.add_parser(
        "conditioned-report", help="accuracy of the θ-conditioned co-state (or --kind value) network"
    )
    p.add_argument(
        "--kind", choices=("costate", "value"), default="costate", help="which network (default: the co-state one)"
    )
    p.add_argument("--model", default=None, help="network file or directory (default: the shipped one)")
    p.add_argument("--lattice", default=None, help="lattice data set (default: the repository's data/lattice)")
    p.add_argument("--data", default=None, help="Nash data set of the paper's pairs (default: the shipped data/nash)")
    p.add_argument("--costate-models", default=None, help="per-pair co-state networks (default: the shipped ones)")
    p.add_argument("--value-models", default=None, help="per-pair value networks, --kind value (default: shipped)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_cmd_conditioned_report)


def costate_play(
    costate_set: Any, x0: Any, theta: str, params: GameParams = DEFAULT_PARAMS
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Complete-information play of the ``"costate"`` rule from starts x0 (S, 4): both cars apply
    uᵢ = clip(λ̂ᵢ[vᵢ]/2) of θ pair ``theta`` of ``costate_set`` at every step of ``params.dt``, seeing exact states.

    Returns the states (S, K+1, 4) and the returns {"sampled": (S, 2), "integrated": (S, 2)} the game pays.
    """
    from agents.decision import costate_control
    from intersection_env.game import step

    k = costate_set.theta_pairs.index(theta)
    th = np.asarray(theta_pair(theta))
    x = np.array(x0, dtype=np.float64)
    p = len(costate_set.theta_pairs)
    states = [x]
    returns = {"sampled": np.zeros((len(x), 2)), "integrated": np.zeros((len(x), 2))}
    for step_k in range(params.n_steps):
        t = np.full((p, len(x)), step_k * params.dt)
        u = costate_control(costate_set.costates(np.broadcast_to(x, (p, *x.shape)), t)[k], params)
        last = step_k == params.n_steps - 1
        for mode in returns:
            outcome = step(x, u, th, params, last, mode)
            returns[mode] += outcome.reward
        x = outcome.next_state
        states.append(x)
    return np.stack(states, 1), returns
