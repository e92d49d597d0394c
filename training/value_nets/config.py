"""What one value-network training run does: :class:`TrainConfig` and the named recipes it starts from.

A field left ``None`` takes the value of the run's recipe (:data:`RECIPES`) for its θ pair, so
``TrainConfig(theta=T)`` (and ``python -m training train --theta T``) is the run that made the shipped network
of T; ``recipe="aggregate"`` is the one every round of ``python -m training aggregate`` trains with.
"""

from __future__ import annotations

import argparse
import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from agents.value_net import ARCH_PRESETS, ArchConfig
from intersection_env.params import THETA_PAIRS, paper_theta_pair, theta_pair
from training.cli import option, positive_float, positive_int
from training.dataset.format import default_data_dir

__all__ = ["DEFAULT_OUT", "RECIPES", "RECIPE_FIELDS", "Recipe", "TrainConfig"]

DEFAULT_OUT = "runs/value_nets"
"""Default output directory of ``train`` (relative to the current directory; never the package's models)."""

RECIPE_FIELDS = (
    "arch",
    "splits",
    "costate_weight",
    "own_costate_weight",
    "value_gradient",
    "lbfgs_steps",
    "max_minutes",
    "threads",
    "case_balance",
    "split_weights",
    "time_stride",
    "swap_twin",
)
"""The :class:`TrainConfig` fields a recipe gives (the others have one default for every run)."""


@dataclass(frozen=True)
class Recipe:
    """A named way to train: the values of every :data:`RECIPE_FIELDS` field, and where a θ pair departs."""

    settings: Mapping[str, Any]
    """A value for each of :data:`RECIPE_FIELDS`."""
    by_theta: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Per θ-pair name, the fields whose value differs from ``settings``."""
    twins: Mapping[str, str] = field(default_factory=dict)
    """θ pairs whose model is the swap twin written by another pair's run (with ``swap_twin``), by that pair."""

    def __post_init__(self) -> None:
        missing = sorted(set(RECIPE_FIELDS) - set(self.settings))
        unknown = sorted(set(self.settings).union(*self.by_theta.values()) - set(RECIPE_FIELDS))
        if missing or unknown or not set(self.by_theta) | set(self.twins) <= set(THETA_PAIRS):
            raise ValueError(f"a recipe gives exactly {RECIPE_FIELDS} (missing {missing}, unknown {unknown})")

    def for_theta(self, theta: str) -> dict[str, Any]:
        """The recipe's value of every :data:`RECIPE_FIELDS` field for θ pair ``theta`` (a name)."""
        return copy.deepcopy({**self.settings, **self.by_theta.get(theta, {})})


_SHIPPED_TWIN_RUN = {"swap_twin": True, "max_minutes": 19.0, "lbfgs_steps": 20000}

RECIPES: dict[str, Recipe] = {
    "shipped": Recipe(
        settings={
            "arch": "branched",
            "splits": ("train", "wide", "agg1", "agg2", "train_other"),
            "costate_weight": 0.1,
            "own_costate_weight": 5.0,
            "value_gradient": True,
            "lbfgs_steps": 9000,
            "max_minutes": 9.5,
            "threads": 2,
            "case_balance": 0.5,
            "split_weights": {"train": 10.0, "train_other": 10.0},
            "time_stride": 3,
            "swap_twin": False,
        },
        by_theta={
            "a_a": {"arch": "branched_mirror"},
            "na_na": {
                "arch": "branched_mirror",
                "splits": ("train", "wide", "agg1", "agg2"),
                "split_weights": {"train": 10.0},
                "costate_weight": 1.0,
            },
            "a_na": _SHIPPED_TWIN_RUN,
            "na_a": _SHIPPED_TWIN_RUN,
        },
        twins={"na_a": "a_na"},
    ),
    "aggregate": Recipe(
        settings={
            "arch": "branched",
            "splits": ("train",),
            "costate_weight": 0.1,
            "own_costate_weight": 5.0,
            "value_gradient": False,
            "lbfgs_steps": 1500,
            "max_minutes": 8.0,
            "threads": 1,
            "case_balance": 0.5,
            "split_weights": {},
            "time_stride": 1,
            "swap_twin": False,
        },
        by_theta={"a_a": {"arch": "branched_mirror"}, "na_na": {"arch": "branched_mirror"}},
    ),
}
"""The recipes by name.

``shipped``: how the shipped networks were trained, one run at a time on 2 torch threads, seeds 0, 1, 2. The
``branched`` architecture, swap-symmetric (``branched_mirror``) for the pairs with θ1 = θ2; the t = 0 grid, the
wide split, the two aggregation rounds and the t = 0 grid's other-order equilibria next to the "who goes first"
switch; gradients fitted to the equilibria's value gradients ∇ₓV (``python -m training gradients``) with C = 0.1
and each car's own-speed entry weighted 5×; case balance 0.5 and the t = 0 grid's cases weighted 10× on top;
every third point of each trajectory. Each run stops on its clock, so retraining on a slower machine gives
somewhat worse weights and on a faster one better ones. The a_na run also writes na_a, its swap twin, and has the
clock of two models; na_na trains without the other-order cases and with C = 1.

``aggregate``: every round of ``python -m training aggregate`` (its networks only choose the next round's states):
the t = 0 grid's points unweighted, co-state targets, a shorter clock, one thread per run so that the four
networks train side by side."""


_RECIPE = "the recipe's for the θ pair"
"""How the help of ``train`` states the default of a :data:`RECIPE_FIELDS` flag."""


def _split_weight_word(text: str) -> tuple[str, float]:
    """A ``--split-weight`` word ``SPLIT=W`` → (name, W); which weights are accepted is TrainConfig's to say."""
    name, sep, weight = text.partition("=")
    try:
        if sep and name:
            return name, float(weight)
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"expected SPLIT=W with W a number, e.g. train=10 (got {text!r})")


@dataclass
class TrainConfig:
    """Hyper-parameters of one value-network training run (saved beside the model).

    Fields left ``None`` (those of :data:`RECIPE_FIELDS`) are filled in from ``RECIPES[recipe]`` for ``theta``
    when the config is made. The fields with help text are the flags of ``python -m training train``
    (:func:`training.cli.add_config_arguments`).
    """

    theta: str = "a_a"
    """θ pair to train: any spelling :func:`~intersection_env.params.parse_theta_pair` accepts, kept as its name
    (on the command line ``--theta``, which takes several)."""
    recipe: str = option(
        "shipped",
        "the recipe that gives every flag below whose default is the recipe's: shipped, the run that made the "
        "shipped network of each θ pair; aggregate, an aggregation round's",
        choices=tuple(RECIPES),
    )
    """Name of the recipe (:data:`RECIPES`) that gives the fields left ``None``."""
    data: str = option(str(default_data_dir()), "Nash data-set directory", shown="the shipped data/nash")
    out: str = option(
        DEFAULT_OUT,
        "directory to write <theta>.pt and <theta>.json to (relative to the current directory; never the shipped "
        "models)",
    )
    arch: str | None = option(
        None,
        "architecture: branched, or branched_mirror (swap-symmetric; θ1 = θ2 only)",
        choices=tuple(ARCH_PRESETS),
        shown=_RECIPE,
    )
    """See :data:`agents.value_net.ARCH_PRESETS`."""
    hidden: int | None = option(None, "hidden width of the network", type=positive_int, shown="the architecture's")
    costate_weight: float | None = option(
        None, "C: weight of the normalised gradient error against the normalised value error", shown=_RECIPE
    )
    own_costate_weight: float | None = option(
        None,
        "extra weight of each car's own-speed entry λ1[v1], λ2[v2] (what the controls are made of) in the gradient "
        "error; 1 = the plain error",
        type=positive_float,
        shown=_RECIPE,
    )
    """The controls are made of exactly these entries, u_i = λ_i[v_i]/2, so argmax-Q play hinges on them."""
    value_gradient: bool | None = option(
        None,
        "fit the gradients to the equilibria's value gradients ∇V (`python -m training gradients` makes them), "
        "not to their co-states λ",
        shown=_RECIPE,
    )
    """In this game ∇ₓV and λ differ where the cars interact (the other car's plan reacts to the state), and
    decisions compare values at neighbouring states, i.e. use ∇ₓV."""
    lr: float = option(0.01, "Adam learning rate at the start", type=positive_float)
    lr_final_fraction: float = option(0.01, "the cosine schedule ends at the learning rate times this")
    epochs: int = option(1000, "maximum number of Adam steps (minibatches)", type=positive_int)
    lbfgs_steps: int | None = option(
        None, "full-batch L-BFGS iterations after Adam, to polish the fit; 0: none", shown=_RECIPE
    )
    """Strong-Wolfe line search."""
    batch_size: int = option(4096, "points per Adam minibatch, drawn with the seeded generator; 0: full batch")
    val_fraction: float = option(0.15, "fraction of the training cases held out for validation and early stopping")
    val_every: int = option(20, "evaluate the validation loss every this many steps", type=positive_int)
    patience: int = option(1000, "stop after this many steps without a better validation loss", type=positive_int)
    max_minutes: float | None = option(
        None,
        "wall-clock budget of Adam + L-BFGS [min]; whichever limit comes first ends the run",
        type=positive_float,
        shown=_RECIPE,
    )
    seed: int = option(0, "seed of the weight initialisation, validation split and minibatch order")
    threads: int | None = option(None, "torch CPU threads of the run", type=positive_int, shown=_RECIPE)
    certified_only: bool = option(True, "train only on cases certified as equilibria")
    mirror: bool = option(
        True, "add the training cases of the mirror θ pair (θ2, θ1) with the cars swapped (never the test split)"
    )
    """:func:`training.value_nets.points.mirror`: exact equilibria of this pair that fill in the other side of the
    offset training grid. A ``branched_mirror`` network needs no copies: it learns each case's mirror image from
    the case itself."""
    time_stride: int | None = option(
        None, "fit every this-many-th point of each trajectory", type=positive_int, shown=_RECIPE
    )
    """The data step is 0.01 s: neighbours are nearly the same point; ``value-report`` uses every test point."""
    splits: tuple[str, ...] | None = option(
        None,
        "splits of the data set to train on, concatenated; the mirror cases are added for every one of them",
        shown=_RECIPE,
    )
    case_balance: float | None = option(
        None,
        "p: weight every point by (m_c + m̃)^−p, m_c the mean ΣV² of its case and m̃ the median over the cases; "
        "0 weighs every point the same",
        shown=_RECIPE,
    )
    """Normalised to mean 1. p = 1 makes each trajectory count by its relative error, so the t = 0 grid's cases
    (small values) are not drowned by the wide and aggregated starts (large ones)."""
    split_weights: dict[str, float] | None = option(
        None,
        "extra weight of every point of a split's cases, on top of the case balance, e.g. train=10 (1 for splits "
        "not named)",
        type=_split_weight_word,
        flag="--split-weight",
        metavar="SPLIT=W",
        shown=_RECIPE,
    )
    """By split name (``{"train": 10}``: the t = 0 grid's trajectories count ten times); weights are normalised to
    mean 1 over the training points, and validation points are weighted alike."""
    swap_twin: bool | None = option(
        None,
        "(θ1 ≠ θ2) also write the mirror pair's model: the same network read with the cars swapped",
        shown=_RECIPE,
    )
    """:func:`agents.value_net.swap_twin`. Swapping the cars maps one pair's game onto the other's, so with
    ``mirror`` both pairs' networks would be fitted to the same points; one run then serves both, and they agree
    exactly (V̂_(θ2,θ1)(x) = swap V̂_(θ1,θ2)(swap x))."""
    drop_resolved: bool = option(
        True, "leave out the points where a car has passed (the learnt part is gated off there)"
    )
    """Points where the gate (1 − p1)(1 − p2) is below 1e-6: there V̂ is the free value whatever the weights, so
    those points add cost to every step but nothing to the gradient (about two thirds of each trajectory)."""

    def __post_init__(self) -> None:
        self.theta = paper_theta_pair(self.theta)[0]
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; accepted: {', '.join(RECIPES)}")
        for name, value in RECIPES[self.recipe].for_theta(self.theta).items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.arch not in ARCH_PRESETS:
            raise ValueError(f"unknown arch {self.arch!r}; accepted: {', '.join(ARCH_PRESETS)}")
        th = theta_pair(self.theta)
        if self.swap_twin and th[0] == th[1]:
            raise ValueError(f"swap_twin needs a θ pair with θ1 ≠ θ2 (a_na, na_a); {self.theta} is its own mirror pair")
        if ARCH_PRESETS[self.arch].mirror and th[0] != th[1]:
            raise ValueError(
                f"arch {self.arch!r} is swap-symmetric and needs a θ pair with θ1 = θ2 (a_a, na_na); got {self.theta}"
            )
        positive = {"max_minutes": True, "lr": True, "lr_final_fraction": True, "own_costate_weight": True}
        for name, strict in {**positive, "costate_weight": False, "case_balance": False}.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and (value > 0 if strict else value >= 0)):
                raise ValueError(f"{name} must be a finite number {'>' if strict else '>='} 0 (got {value})")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1) (got {self.val_fraction})")
        for name in ("epochs", "val_every", "patience", "threads", "time_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1 (got {getattr(self, name)})")
        for name in ("batch_size", "lbfgs_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (got {getattr(self, name)})")
        self.splits = (self.splits,) if isinstance(self.splits, str) else tuple(self.splits)
        if not self.splits:
            raise ValueError("splits must name at least one split of the data set (e.g. train)")
        self.split_weights = _split_weights(self.split_weights)

    def arch_config(self) -> ArchConfig:
        """The architecture this run trains."""
        preset = ARCH_PRESETS[self.arch]
        if self.hidden is None:
            return preset
        return replace(preset, hidden=int(self.hidden))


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
