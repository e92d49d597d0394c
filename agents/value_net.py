"""Value networks V̂(x, t; θ) of both cars, one per θ pair (docs/value_networks.md), and the shipped models.

Architecture (a gated mixture of small tanh MLPs, "experts")::

    V̂(x, t) = [V_free(x, t)] + Σ_e w_e(d1, d2) · (v_shift + v_scale ⊙ f_e(z(x, t)))

- ``V_free`` (optional, on by default, :func:`free_value`) is the closed-form value of each car
  when the collision term is off, −(vᵢ − v_ref)²/(1 + T − t) + α·dᵢ: once the crossing is
  resolved it is the equilibrium value, so the experts only learn the interaction part.

- ``z`` are the network inputs: the state and time normalised by buffers stored in the
  model (``x_mean``, ``x_scale``, ``t_mean``, ``t_scale``), optionally followed by four
  physical features, the zone sigmoids σ(γ(dᵢ − (R/2 − θᵢW/2))) and σ(γ(dᵢ − (R/2 + W/2 + L)))
  of each car, computed on **physical** positions, and two gap features.
- ``f_e`` are MLPs ``fc-(fc{hidden}-tanh)×depth-(fc2[-tanh])``.
- The gate weights ``w_e`` are computed on **physical** positions (never on normalised
  inputs) from pᵢ = σ(κ(dᵢ − zone_exit)), "car i has passed the intersection zone"
  (zone_exit = R/2 + W/2 + L = 38.75 m, κ = γ = 10 1/m by default, :func:`gate_sharpness`: the
  sharpness with which the collision term itself switches off):

  * ``gating="any"`` (the paper): two experts, η = 1 − (1 − p1)(1 − p2) ("one of the cars
    has passed"), V̂ = η f1 + (1 − η) f2;
  * ``gating="unresolved"`` (default): one expert weighted (1−p1)(1−p2). Once either car is
    through, the collision term is zero for the rest of the game (its exit sigmoid is the same
    σ(−γ(dᵢ − zone_exit))), so V̂ = V_free exactly there and the expert spends its capacity on
    the interaction alone.

``ARCH_PRESETS["bounded"]`` (the default of new training runs) is bounded by construction::

    V̂ᵢ(x, t) = V_free,i(x, t) − Σ_e w_e(d1, d2) · s_V,i · softplus(v_shift,i + f_e,i(z(x, t)))

with V_free the clipped solo optimum of :func:`intersection_env.game.free_value` (the same formula,
evaluated on tensors or arrays) and s_V > 0: the subtracted term is ≥ 0 in floating point, so
V̂ᵢ ≤ V_free,i holds exactly at every state, as it does for every equilibrium value (the collision
term only subtracts).

``ARCH_PRESETS["branched"]`` is ``bounded`` with two penalty heads, one per equilibrium branch (b = 1: car 1
reaches the zone first, b = 2: car 2 first), and the data set's own rule for choosing between equilibria
(the larger V1 + V2, i.e. the smaller social penalty S_b = Σᵢ s_V,i · softplus(·)), applied softly::

    P = w · P^(1) + (1 − w) · P^(2),  w = σ((S_2 − S_1) / branch_width),  V̂ = V_free − gate · P

Each branch is smooth; V̂ jumps where the branches' social values cross, as the equilibrium value does at
the "who goes first" switch. Training fits each point's own branch (read from its trajectory) and a hinge
keeps the other branch's S larger there (``training.value_nets.train``).

``ARCH_PRESETS["paper"]`` is exactly the paper's fc5-(fc16-tanh)×3-(fc2-tanh) with one gate (no
baseline, no extra features); ``ARCH_PRESETS["default"]`` is the more accurate configuration of the
shipped models (kept so that they load and give bit-identical values). Variants that were measured and
not kept are in docs/value_networks_ablations.md and docs/value_networks.md.

Weights of all experts are stacked into tensors of shape (E, fan_in, fan_out), so one
batched matmul per layer evaluates every expert; :class:`ValueModelSet` stacks the θ pairs
too, so every θ pair and expert is evaluated in one call per layer. The forward pass is written
once (:func:`_forward`) over two small operation sets: torch (training, co-states by autograd)
and float64 numpy (:meth:`ValueModelSet.values`, at every batch size).

Saved file ``<theta>.pt``: a dict of plain tensors plus a JSON metadata string (format
version, θ pair, game constants, architecture, normalisation, training metrics, SHA-256 of
the weights), read with ``torch.load(..., weights_only=True)``; a sidecar ``<theta>.json``
holds the same metadata for humans and must agree with it. A file made under other game
constants, a corrupted file, a sidecar that contradicts its model or a missing θ pair raise a
``ValueError`` / ``FileNotFoundError`` that names the file(s).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import pickle
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from intersection_env.game import SWAP, free_value_core
from intersection_env.params import (
    DEFAULT_PARAMS,
    THETA_PAIRS,
    GameParams,
    mirror_theta_pair,
    parse_theta_pair,
    theta_pair,
)

__all__ = [
    "ARCH_PRESETS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MODEL_DIR",
    "ArchConfig",
    "Normalisation",
    "ValueModel",
    "ValueModelSet",
    "ValueNetwork",
    "free_value",
    "gate_sharpness",
    "load_value_model",
    "load_value_models",
    "model_path",
    "seed_model_dir",
    "swap_twin",
]

FORMAT_NAME = "intersection-value-net"
FORMAT_VERSION = 1
MODEL_DIR = Path(str(resources.files("agents") / "models")).resolve()
"""Directory of the shipped models (``agents/models``, package data of ``agents``)."""

GATINGS = ("any", "unresolved")
"""Accepted ``ArchConfig.gating`` values."""
REMOVED_GATINGS = ("per_car", "branches")
"""Gatings of measured-only variants that left the product (docs/value_networks_ablations.md)."""
OUTPUTS = ("tanh", "linear")
"""Accepted ``ArchConfig.output`` values."""


@dataclass(frozen=True)
class ArchConfig:
    """Architecture of a value network (saved with the model)."""

    gating: str = "unresolved"
    """``any``: 2 experts gated by "one car has passed" (paper); ``unresolved``: 1 expert weighted
    (1 − p1)(1 − p2), zero once either car has passed (with ``baseline`` the value is then the closed-form
    free value, exactly as in the game)."""
    hidden: int = 32
    """Width of each hidden layer of each expert."""
    depth: int = 3
    """Number of hidden tanh layers of each expert."""
    output: str = "linear"
    """Activation of each expert's 2 outputs: ``tanh`` (paper) or ``linear``."""
    physical_features: bool = True
    """Append the four zone sigmoids (physical positions) to the normalised (x, t) inputs."""
    gate_sharpness: float | None = None
    """κ of the gates [1/m]; ``None`` = the game's sigmoid sharpness γ."""
    gap_features: bool = True
    """Append the position gap (d1 − d2)/1 m and the gap of constant-speed times to the zone exit,
    (zone_exit − d1)/v1 − (zone_exit − d2)/v2 [s]: who goes first flips sharply across them."""
    baseline: bool = True
    """Add the closed-form value without interaction (:func:`free_value`); the experts learn the rest."""
    bounded: bool = False
    """V̂ = V_free − gate·s_V·softplus(·) with the clipped solo optimum V_free of
    :func:`intersection_env.game.free_value`: V̂ ≤ V_free by construction (replaces ``baseline``)."""
    branches: bool = False
    """(With ``bounded``) two penalty heads, one per equilibrium branch ("car 1 reaches the zone first", "car 2
    first"), and V̂ takes the branch with the smaller social penalty Σᵢ(V_free,i − V̂ᵢ), i.e. the larger V̂1 + V̂2:
    the data set's own rule for choosing between equilibria. Each branch is smooth; the value jumps where they
    cross, as the equilibrium value does at the "who goes first" switch."""
    branch_width: float = 0.05
    """Width of the soft switch between the branches, in value units of the social penalty difference:
    w = σ((S_2 − S_1)/width) weighs branch 1."""
    mirror: bool = False
    """(With ``branches``, for a θ pair with θ1 = θ2) exact swap symmetry: branch 2 ("car 2 first") is branch 1 at
    the swapped state with the cars swapped, so V̂(swap x) = swap V̂(x) by construction and every training case also
    teaches its mirror image; at an exactly symmetric state (d1 = d2, v1 = v2) V̂ is branch 1, the data set's
    "car 1 first" convention for symmetric instances (``SolverSettings.symmetric_tie``)."""
    swapped: bool = False
    """(For a θ pair with θ1 ≠ θ2) the network of the mirror pair (θ2, θ1) read with the cars swapped:
    V̂(x) = swap V̂'(swap x), so the two pairs' networks agree exactly, as their equilibria do (swapping the cars maps
    the game of (θ1, θ2) onto that of (θ2, θ1)). Its weights, normalisation and zone buffers are those of the (θ2, θ1)
    network (:func:`swap_twin`)."""

    def __post_init__(self) -> None:
        if self.gating not in GATINGS:
            raise ValueError(f"ArchConfig.gating must be one of {GATINGS} (got {self.gating!r})")
        if self.output not in OUTPUTS:
            raise ValueError(f"ArchConfig.output must be one of {OUTPUTS} (got {self.output!r})")
        if int(self.hidden) != self.hidden or self.hidden < 1 or int(self.depth) != self.depth or self.depth < 1:
            raise ValueError(f"ArchConfig.hidden and depth must be positive integers (got {self.hidden}, {self.depth})")
        if self.bounded and (self.baseline or self.output != "linear"):
            raise ValueError("ArchConfig.bounded brings its own baseline: it needs baseline=False and output='linear'")
        if self.branches and not self.bounded:
            raise ValueError("ArchConfig.branches needs bounded=True (the branches are compared by their penalties)")
        if self.mirror and not self.branches:
            raise ValueError("ArchConfig.mirror needs branches=True (branch 2 is branch 1 of the swapped state)")
        if self.mirror and self.swapped:
            raise ValueError("ArchConfig.mirror and swapped exclude each other (mirror: θ1 = θ2, swapped: θ1 ≠ θ2)")
        if not (math.isfinite(self.branch_width) and self.branch_width > 0):
            raise ValueError(f"ArchConfig.branch_width must be a finite number > 0 (got {self.branch_width})")
        if self.gate_sharpness is not None and not self.gate_sharpness > 0:
            raise ValueError(f"ArchConfig.gate_sharpness must be > 0 or None (got {self.gate_sharpness})")

    @property
    def n_experts(self) -> int:
        """Number of expert MLPs (1 or 2)."""
        return {"any": 2, "unresolved": 1}[self.gating]

    @property
    def n_outputs(self) -> int:
        """Outputs of each expert: 2 (one per car), 4 with ``branches`` (branch-major: branch 1's two cars first)."""
        return 4 if self.branches else 2

    @property
    def n_inputs(self) -> int:
        """Width of the expert input z: 5 (x, t), plus 4 zone and 2 gap features if enabled."""
        return 5 + 4 * bool(self.physical_features) + 2 * bool(self.gap_features)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ArchConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error.

        ``conflict_features: false`` (written by earlier versions, the shipped models among them) is accepted
        and dropped; an architecture removed from the product is an error that says so.
        """
        data = dict(data)  # files without "bounded" (the shipped models) are the unbounded architecture
        if data.pop("conflict_features", False) or data.get("gating") in REMOVED_GATINGS:
            raise ValueError(
                "architecture no longer supported (a measured-only variant, see docs/value_networks_ablations.md): "
                f"{data}"
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown ArchConfig field(s) {unknown}; accepted: {sorted(names)}")
        return cls(**data)


ARCH_PRESETS: dict[str, ArchConfig] = {
    "paper": ArchConfig(
        gating="any", hidden=16, depth=3, output="tanh", physical_features=False, gap_features=False, baseline=False
    ),
    "default": ArchConfig(),
    "bounded": ArchConfig(baseline=False, bounded=True),
    "branched": ArchConfig(baseline=False, bounded=True, branches=True),
    "branched_mirror": ArchConfig(baseline=False, bounded=True, branches=True, mirror=True),
}
"""Named architectures: the paper's gated fc5-(fc16-tanh)×3-(fc2-tanh), the earlier models' ``default``,
``bounded`` (V̂ ≤ V_free by construction; the default of new training runs) and ``branched`` (bounded, one head
per equilibrium branch, the max V1 + V2 selection between them) and ``branched_mirror`` (``branched`` with exact swap
symmetry, for θ pairs with θ1 = θ2)."""


@dataclass(frozen=True)
class Normalisation:
    """Affine input normalisation and output scaling stored inside a model.

    ``z = (x − x_mean) / x_scale``, ``τ = (t − t_mean) / t_scale``, ``V = v_shift + v_scale · y``.
    """

    x_mean: tuple[float, float, float, float] = (25.0, 18.0, 25.0, 18.0)
    x_scale: tuple[float, float, float, float] = (10.0, 5.0, 10.0, 5.0)
    t_mean: float = 1.5
    t_scale: float = 1.0
    v_shift: tuple[float, float] = (0.0, 0.0)
    v_scale: tuple[float, float] = (1.0, 1.0)

    @classmethod
    def fit(
        cls, x: NDArray, t: NDArray, value: NDArray, output: str, bounded: bool = False, weights: NDArray | None = None
    ) -> Normalisation:
        """Normalisation from training data: inputs to zero mean / unit std, outputs to about [−1, 1].

        For ``tanh`` outputs the value range is mapped into [−0.9, 0.9] (tanh must not saturate). With
        ``bounded``, ``value`` is the penalty V_free − V (≥ 0) that s_V·softplus(v_shift + f) fits:
        s_V = its mean (> 0; with ``weights`` (N,), the weighted mean) and v_shift = softplus⁻¹(1), so an
        expert output 0 gives the mean penalty.
        """
        x_mean = x.mean(axis=0)
        x_scale = np.maximum(x.std(axis=0), 1e-3)
        if bounded:
            w = np.ones(len(value)) if weights is None else np.asarray(weights, dtype=np.float64)
            scale = np.maximum((w[:, None] * np.abs(value)).sum(axis=0) / w.sum(), 1e-3)
            shift = np.full(2, math.log(math.expm1(1.0)))
        elif output == "tanh":
            lo, hi = value.min(axis=0), value.max(axis=0)
            shift = 0.5 * (lo + hi)
            scale = np.maximum(0.5 * (hi - lo) / 0.9, 1e-3)
        else:
            shift = value.mean(axis=0)
            scale = np.maximum(value.std(axis=0), 1e-3)
        return cls(
            x_mean=tuple(float(v) for v in x_mean),
            x_scale=tuple(float(v) for v in x_scale),
            t_mean=float(t.mean()),
            t_scale=float(max(t.std(), 1e-3)),
            v_shift=tuple(float(v) for v in shift),
            v_scale=tuple(float(v) for v in scale),
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Normalisation:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


# ------------------------------------------------------------------ forward pass
SOFTPLUS_FLOOR = -50.0
"""Lowest input of the torch softplus (see ``_TorchOps.softplus``)."""


class _TorchOps:
    """The array operations of :func:`_forward` on torch tensors (autograd, float32 or float64)."""

    @staticmethod
    def sigmoid(z):
        return torch.sigmoid(z)

    @staticmethod
    def stack(arrays, axis):
        return torch.stack(arrays, dim=axis)

    @staticmethod
    def concat(arrays):
        return torch.cat(arrays, dim=-1)

    @staticmethod
    def concat_rows(arrays):
        return torch.cat(arrays, dim=1)

    @staticmethod
    def flip_last(a):
        return a.flip(-1)

    @staticmethod
    def where(cond, a, b):
        return torch.where(cond, a, b)

    @staticmethod
    def at_least(a, lo: float):
        return a.clamp(min=lo)

    @staticmethod
    def tanh(a):
        return torch.tanh(a)

    @staticmethod
    def softplus(a):
        # log(1 + e^a) = logaddexp(0, a), as numpy computes it (F.softplus switches to a above 20). Inputs below
        # SOFTPLUS_FLOOR are raised to it: logaddexp's second derivative is NaN in float32 below about −88 (e^a
        # underflows), which the co-state loss differentiates through; softplus(−50) = 2e-22, so values do not move
        return torch.logaddexp(torch.zeros_like(a), torch.clamp(a, min=SOFTPLUS_FLOOR))

    @staticmethod
    def clip(a, lo: float, hi: float):
        return torch.clamp(a, lo, hi)

    @staticmethod
    def sum(a, axis: int):
        return a.sum(dim=axis)

    @staticmethod
    def experts_in(z, e: int):
        """(P, N, F) -> the experts' batched input, (P·E, N, F)."""
        p, n, f = z.shape
        return z[:, None].expand(p, e, n, f).reshape(p * e, n, f)

    @staticmethod
    def affine(h, w, b):
        """One layer of every expert: h (P·E, N, in), w (P, E, in, out), b (P, E, 1, out)."""
        pe = w.shape[0] * w.shape[1]
        return torch.baddbmm(b.reshape(pe, 1, -1), h, w.reshape(pe, w.shape[-2], w.shape[-1]))

    @staticmethod
    def experts_out(h, p: int, e: int):
        """(P·E, N, 2) -> (P, E, N, 2)."""
        return h.reshape(p, e, h.shape[-2], h.shape[-1])

    @staticmethod
    def gated_sum(gates, out):
        """Σ_e gates (P, E, N) · out (P, E, N, 2) -> (P, N, 2)."""
        return (gates[..., None] * out).sum(dim=1)


class _NumpyOps:
    """The array operations of :func:`_forward` on numpy arrays (:class:`ValueModelSet` runs it in float64)."""

    @staticmethod
    def sigmoid(z):
        # 0.5(1 + tanh(z/2)) is the logistic function without overflow for any z
        return 0.5 * (1.0 + np.tanh(0.5 * z))

    @staticmethod
    def stack(arrays, axis):
        return np.stack(arrays, axis=axis)

    @staticmethod
    def concat(arrays):
        return np.concatenate(arrays, axis=-1)

    @staticmethod
    def concat_rows(arrays):
        return np.concatenate(arrays, axis=1)

    @staticmethod
    def flip_last(a):
        return a[..., ::-1]

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def at_least(a, lo: float):
        return np.maximum(a, lo)

    @staticmethod
    def tanh(a):
        return np.tanh(a)

    @staticmethod
    def softplus(a):
        return np.logaddexp(0.0, a)

    @staticmethod
    def clip(a, lo: float, hi: float):
        return np.clip(a, lo, hi)

    @staticmethod
    def sum(a, axis: int):
        return a.sum(axis=axis)

    @staticmethod
    def experts_in(z, e: int):
        return z[:, None]  # (P, 1, N, F), broadcast over the experts by the first layer

    @staticmethod
    def affine(h, w, b):
        return h @ w + b

    @staticmethod
    def experts_out(h, p: int, e: int):
        return h

    @staticmethod
    def gated_sum(gates, out):
        return np.einsum("pen,penk->pnk", gates, out)


def _forward(weights, biases, buf, x, t, arch: ArchConfig, ops, params: GameParams, heads: bool = False):
    """Values of P stacked models, written once for torch (``ops=_TorchOps``) and numpy (``_NumpyOps``).

    x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2). With ``heads`` (``branches`` architectures only) the
    values of both branches (P, N, branch, 2) and their ungated social penalties (P, N, branch) instead.
    ``weights[l]`` has shape (P, E, fan_in, fan_out),
    ``biases[l]`` (P, E, 1, fan_out); every buffer has a leading P axis. ``params`` (shared by the P
    models) gives the bounded architecture's V_free as Python floats, so that its numpy values are
    :func:`intersection_env.game.free_value` to the last bit.
    """
    p = t.shape[0]
    e = arch.n_experts
    n = x.shape[1]
    mirror = arch.branches and arch.mirror
    xin, tin = x, t
    if mirror:  # the swapped states too: a mirror model's branch 2 is its branch 1 there (rows n: of the MLP)
        xin, tin = ops.concat_rows([x, x[..., list(SWAP)]]), ops.concat_rows([t, t])
    d1, d2 = xin[..., 0], xin[..., 2]
    parts = [
        (xin - buf["x_mean"][:, None, :]) / buf["x_scale"][:, None, :],
        ((tin - buf["t_mean"]) / buf["t_scale"])[..., None],
    ]
    gam = buf["gamma"]
    exit_ = buf["zone_exit"]
    if arch.physical_features:
        entry = buf["zone_entry"]  # (P, 2)
        zone = [
            ops.sigmoid(gam * (d1 - entry[:, 0:1])),
            ops.sigmoid(gam * (d1 - exit_)),
            ops.sigmoid(gam * (d2 - entry[:, 1:2])),
            ops.sigmoid(gam * (d2 - exit_)),
        ]
        parts.append(ops.stack(zone, -1))
    if arch.gap_features:
        v1, v2 = ops.at_least(xin[..., 1], 1.0), ops.at_least(xin[..., 3], 1.0)  # a stopped car: finite, large time
        parts.append(ops.stack([d1 - d2, (exit_ - d1) / v1 - (exit_ - d2) / v2], -1))
    h = ops.experts_in(ops.concat(parts), e)
    n_layers = len(weights)
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        h = ops.affine(h, w, b)
        if k < n_layers - 1 or arch.output == "tanh":
            h = ops.tanh(h)
    out = ops.experts_out(h, p, e)  # (P, E, N, 2) (2N rows for mirror models)
    d1, d2 = x[..., 0], x[..., 2]
    kappa = buf["kappa"]
    p1 = ops.sigmoid(kappa * (d1 - exit_))
    p2 = ops.sigmoid(kappa * (d2 - exit_))
    if arch.gating == "any":
        eta = 1.0 - (1.0 - p1) * (1.0 - p2)
        gates = ops.stack([eta, 1.0 - eta], 1)
    else:  # "unresolved"
        gates = ((1.0 - p1) * (1.0 - p2))[:, None]
    if arch.bounded:
        tau = (params.horizon - t)[..., None]
        v_free = free_value_core(x[..., 0::2], x[..., 1::2], tau, params, ops.clip)
        if arch.branches:
            # (P, E, N, branch, car): each branch's penalty, ≥ 0 like the single head's
            out = out.reshape((*tuple(out.shape[:-1]), 2, 2))
            scale, shift = buf["v_scale"][:, None, None, None, :], buf["v_shift"][:, None, None, None, :]
            penalty = scale * ops.softplus(shift + out)
            if mirror:  # branch 2 at x = branch 1 at swap(x), cars swapped (the rows n: of the MLP)
                penalty = ops.stack([penalty[:, :, :n, 0, :], ops.flip_last(penalty[:, :, n:, 0, :])], -2)
            social = ops.sum(penalty, -1)  # (P, E, N, branch)
            if heads:
                return v_free[:, :, None, :] - ops.sum(gates[..., None, None] * penalty, 1), ops.sum(social, 1)
            w = ops.sigmoid((social[..., 1] - social[..., 0]) / arch.branch_width)[..., None]
            if mirror:  # an exactly symmetric state takes branch 1, the data set's convention
                tie = (x[..., 0] == x[..., 2]) & (x[..., 1] == x[..., 3])
                w = ops.where(tie[:, None, :, None], 1.0, w)
            penalty = w * penalty[..., 0, :] + (1.0 - w) * penalty[..., 1, :]
        else:
            penalty = buf["v_scale"][:, None, None, :] * ops.softplus(buf["v_shift"][:, None, None, :] + out)
        return v_free - ops.gated_sum(gates, penalty)
    y = ops.gated_sum(gates, out)
    # the shift is gated like the experts: with "unresolved" gating the learnt part vanishes once a car has passed
    v = buf["v_shift"][:, None, :] * ops.sum(gates, 1)[..., None] + buf["v_scale"][:, None, :] * y
    if arch.baseline:
        tau = buf["horizon"] - t  # (P, N)
        speed_err = x[..., 1::2] - buf["v_ref"][:, None, :]
        v = v - speed_err * speed_err / (1.0 + tau[..., None]) + buf["alpha"][:, None, :] * x[..., 0::2]
    return v


def free_value(x: ArrayLike, t: ArrayLike, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """Baseline of the ``default`` (shipped) architecture: −(vᵢ − v_ref)²/(1 + T − t) + α·dᵢ, (..., 2).

    Not the bound :func:`intersection_env.game.free_value`: the control is not clipped to [u_min, u_max]
    (so this exceeds the solo optimum where |vᵢ − v_ref|/(1 + τ) is beyond the limits) and the progress
    term is α·dᵢ at the current position, not at dᵢ(T). It is kept, unchanged, because the shipped
    networks were trained with it and must give bit-identical values.

    With C ≡ 0 car i maximises −∫u² + α dᵢ(T) − (vᵢ(T) − v_ref)² alone; the optimal acceleration
    is constant, u = −(vᵢ − v_ref)/(1 + τ) with τ = T − t, which gives −(vᵢ − v_ref)²/(1 + τ)
    (the α terms, ~1e-4, are kept only as α·dᵢ so that the baseline equals cᵢ exactly at t = T).
    Once the crossing is resolved this *is* the equilibrium value, so the default network adds it
    and learns only the interaction part.
    """
    x = np.asarray(x, dtype=np.float64)
    tau = params.horizon - np.asarray(t, dtype=np.float64)
    speed_err = x[..., 1::2] - params.v_ref
    return -(speed_err**2) / (1.0 + tau[..., None]) + params.progress_weight * x[..., 0::2]


def gate_sharpness(arch: ArchConfig, params: GameParams = DEFAULT_PARAMS) -> float:
    """κ of the gates [1/m]: ``arch.gate_sharpness``, or by default the game's sigmoid sharpness γ."""
    return params.sigmoid_sharpness if arch.gate_sharpness is None else arch.gate_sharpness


def _buffers(theta: tuple[float, float], params: GameParams, arch: ArchConfig, norm: Normalisation) -> dict:
    """Constant tensors of one model (no leading axis)."""
    kappa = gate_sharpness(arch, params)
    return {
        "x_mean": torch.tensor(norm.x_mean, dtype=torch.float32),
        "x_scale": torch.tensor(norm.x_scale, dtype=torch.float32),
        "t_mean": torch.tensor([norm.t_mean], dtype=torch.float32),
        "t_scale": torch.tensor([norm.t_scale], dtype=torch.float32),
        "v_shift": torch.tensor(norm.v_shift, dtype=torch.float32),
        "v_scale": torch.tensor(norm.v_scale, dtype=torch.float32),
        "gamma": torch.tensor([params.sigmoid_sharpness], dtype=torch.float32),
        "kappa": torch.tensor([kappa], dtype=torch.float32),
        "zone_exit": torch.tensor([params.zone_exit], dtype=torch.float32),
        "zone_entry": torch.tensor([params.zone_entry(theta[0]), params.zone_entry(theta[1])], dtype=torch.float32),
        "v_ref": torch.tensor([params.v_ref], dtype=torch.float32),
        "horizon": torch.tensor([params.horizon], dtype=torch.float32),
        "alpha": torch.tensor([params.progress_weight], dtype=torch.float32),
    }


class ValueNetwork(nn.Module):
    """Torch module of one θ pair's value network: ``forward(x (N, 4), t (N,)) -> (N, 2)``.

    Parameters
    ----------
    theta : (θ1, θ2)
        Aggressiveness of both cars (for the physical zone features).
    params : GameParams
        Game constants (zone positions, γ).
    arch : ArchConfig
        Architecture.
    norm : Normalisation
        Input normalisation and output scaling (stored as buffers).
    generator : torch.Generator, optional
        Source of the initial weights (Glorot-uniform, zero biases).
    """

    def __init__(
        self,
        theta: tuple[float, float],
        params: GameParams = DEFAULT_PARAMS,
        arch: ArchConfig = ARCH_PRESETS["default"],
        norm: Normalisation | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch
        self.theta = (float(theta[0]), float(theta[1]))
        self.params = params
        self.norm = norm or Normalisation()
        if arch.bounded and not min(self.norm.v_scale) > 0:
            raise ValueError(f"the bounded architecture needs v_scale > 0 (got {self.norm.v_scale})")
        if arch.mirror and self.theta[0] != self.theta[1]:
            raise ValueError(f"ArchConfig.mirror needs a θ pair with θ1 = θ2 (a swap-symmetric game); got {self.theta}")
        if arch.swapped and self.theta[0] == self.theta[1]:
            raise ValueError(f"ArchConfig.swapped needs a θ pair with θ1 ≠ θ2 (another pair's twin); got {self.theta}")
        # a swapped network computes in its twin's coordinates: the zone buffers are those of (θ2, θ1)
        own = self.theta[::-1] if arch.swapped else self.theta
        for name, value in _buffers(own, params, arch, self.norm).items():
            self.register_buffer(name, value)
        sizes = [arch.n_inputs] + [arch.hidden] * arch.depth + [arch.n_outputs]
        e = arch.n_experts
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = float(np.sqrt(6.0 / (fan_in + fan_out)))
            w = (torch.rand(e, fan_in, fan_out, generator=generator) * 2.0 - 1.0) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(e, 1, fan_out)))

    def buffer_dict(self) -> dict[str, torch.Tensor]:
        """The constant tensors (normalisation, zone positions, gate sharpness)."""
        return dict(self.named_buffers())

    def _run(self, x: torch.Tensor, t: torch.Tensor, heads: bool = False):
        """:func:`_forward` of this one network (a P = 1 stack), without the leading axis."""
        buf = {k: v[None] for k, v in self.named_buffers()}
        ws = [w[None] for w in self.weights]
        bs = [b[None] for b in self.biases]
        if self.arch.swapped:  # the twin's network at the swapped state, its cars (and branches) swapped back
            x = x[..., list(SWAP)]
        out = _forward(ws, bs, buf, x[None], t[None], self.arch, _TorchOps, self.params, heads=heads)
        if not self.arch.swapped:
            return tuple(o[0] for o in out) if heads else out[0]
        if heads:
            return out[0][0].flip(-1).flip(-2), out[1][0].flip(-1)
        return out[0].flip(-1)

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Values (V̂1, V̂2) of shape (N, 2) at states x (N, 4) [m, m/s] and times t (N,) [s]."""
        return self._run(x, t)

    def branch_values(self, x: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both branches of a ``branches`` network: values (N, branch, 2) and social penalties (N, branch).

        Branch 0 is "car 1 reaches the zone first", branch 1 "car 2 first"; :meth:`forward` takes the one with
        the smaller social penalty (softly, ``arch.branch_width``).
        """
        if not self.arch.branches:
            raise ValueError("branch_values needs an architecture with branches=True (e.g. the 'branched' preset)")
        return self._run(x, t, heads=True)

    def value_and_costate(self, x: torch.Tensor, t: torch.Tensor, create_graph: bool = False):
        """Values (N, 2) and co-states ∇ₓV̂ᵢ (N, 2, 4) by autograd (``create_graph`` for training)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            v = self.forward(x, t)
            return v, _costates(v, x, create_graph)

    def branch_value_and_costate(
        self, x: torch.Tensor, t: torch.Tensor, branch: torch.Tensor, create_graph: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Values (N, 2) and co-states (N, 2, 4) of the head ``branch`` (N,) int (0 / 1) of each point, and both
        heads' social penalties (N, branch) (:meth:`branch_values`; ``create_graph`` for training)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            heads, social = self.branch_values(x, t)
            v = heads[torch.arange(branch.shape[0]), branch]
            return v, _costates(v, x, create_graph), social


def _costates(v: torch.Tensor, x: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """∇ₓ of each car's value, (N, 2, 4), from values v (N, 2) computed from x (N, 4) with gradients on."""
    rows = [torch.autograd.grad(v[:, i].sum(), x, create_graph=create_graph, retain_graph=True)[0] for i in range(2)]
    return torch.stack(rows, dim=1)


# --------------------------------------------------------------------- persistence
def _weights_digest(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def model_path(theta: Any, directory: str | os.PathLike | None = None) -> Path:
    """Path of the saved model of θ pair ``theta`` (``<directory>/<name>.pt``; default the shipped ones).

    ``theta``: any spelling :func:`~intersection_env.params.parse_theta_pair` accepts ("a_na", ("a", "na"), (1, 5)).
    """
    name = parse_theta_pair(theta)[0]
    return Path(MODEL_DIR if directory is None else directory) / f"{name}.pt"


def _check_sidecar(path: Path, meta: dict[str, Any]) -> None:
    """Refuse a sidecar ``<name>.json`` that contradicts the metadata inside ``path`` (none at all is fine)."""
    side = path.with_suffix(".json")
    if not side.exists():
        return
    try:
        stored = json.loads(side.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        what = type(exc).__name__
        raise ValueError(f"sidecar {side} of value network {path} is unreadable or not JSON ({what})") from None
    if not isinstance(stored, dict):
        raise ValueError(f"sidecar {side} of value network {path} is not a JSON object")
    differ = sorted(k for k in set(stored) | set(meta) if _canonical(stored, k) != _canonical(meta, k))
    if differ:
        raise ValueError(
            f"sidecar {side} contradicts value network {path} (differing: {', '.join(differ)}); "
            "the .pt is authoritative: delete or restore the sidecar"
        )


def _canonical(meta: dict[str, Any], key: str) -> str | None:
    """``meta[key]`` as canonical JSON (NaN equals NaN here), None when absent."""
    return json.dumps(meta[key], sort_keys=True) if key in meta else None


class ValueModel:
    """A trained value network of one θ pair, called with numpy arrays.

    ``model(x (N, 4), t (N,)) -> V (N, 2)``; ``model.costate(x, t) -> (N, 2, 4)``, row i = ∇ₓV̂ᵢ.

    Attributes
    ----------
    theta_pair : str
        Name of the θ pair (e.g. ``"a_na"``).
    params : GameParams
        Game constants the model was trained under.
    network : ValueNetwork
        The torch module.
    metadata : dict
        Architecture, normalisation, training config and metrics.
    """

    def __init__(self, theta_pair_name: str, network: ValueNetwork, metadata: dict[str, Any] | None = None) -> None:
        theta = theta_pair(theta_pair_name)
        if tuple(network.theta) != theta:
            raise ValueError(f"network was built for θ = {network.theta}, not {theta_pair_name} = {theta}")
        self.theta_pair = theta_pair_name
        self.network = network.eval()
        self.params = network.params
        self.metadata = dict(metadata or {})

    @property
    def arch(self) -> ArchConfig:
        """Architecture of the network."""
        return self.network.arch

    def _inputs(self, x: ArrayLike, t: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
        x = np.asarray(x, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 4:
            raise ValueError(f"x must have shape (N, 4) as (d1, v1, d2, v2); got {x.shape}")
        if t.shape != (x.shape[0],):
            raise ValueError(f"t must have shape (N,) = ({x.shape[0]},); got {t.shape}")
        dtype = next(self.network.parameters()).dtype
        return torch.as_tensor(x, dtype=dtype), torch.as_tensor(t, dtype=dtype)

    def __call__(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """Values (V̂1, V̂2), shape (N, 2), at states x (N, 4) [m, m/s] and times t (N,) [s]."""
        xt, tt = self._inputs(x, t)
        with torch.inference_mode():
            return self.network(xt, tt).double().numpy()

    def costate(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """Co-states ∇ₓV̂ᵢ by autograd, shape (N, 2, 4): row i belongs to car i."""
        xt, tt = self._inputs(x, t)
        _, lam = self.network.value_and_costate(xt, tt)
        return lam.detach().double().numpy()

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (.pt: tensors + metadata) and its sidecar ``.json``; returns the .pt path.

        Both are written to a temporary file first and renamed, so a crash never leaves a
        half-written model behind.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().cpu().clone() for k, v in self.network.state_dict().items()}
        meta = {
            **self.metadata,
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "theta_pair": self.theta_pair,
            "theta": list(self.network.theta),
            "game_params": self.params.to_dict(),
            "arch": self.arch.to_dict(),
            "normalisation": self.network.norm.to_dict(),
            "weights_sha256": _weights_digest(state),
        }
        blob = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": json.dumps(meta), "state": state}
        tmp = path.with_name(f".{path.name}.tmp")
        torch.save(blob, tmp)
        os.replace(tmp, path)
        side = path.with_suffix(".json")
        tmp_json = side.with_name(f".{side.name}.tmp")
        tmp_json.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        os.replace(tmp_json, side)
        self.metadata = meta
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS) -> ValueModel:
        """Read a model written by :meth:`save`.

        Raises ``FileNotFoundError`` when there is no file, ``ValueError`` when it is corrupted
        or not a value network, or was trained under game constants other than ``params``
        (pass ``None`` to accept any).
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no value network at {path}")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as exc:
            # torch's message advises weights_only=False, i.e. running arbitrary code from the file: never pass it on
            raise ValueError(
                f"{path} is not a valid model file of this project (damaged, or it holds objects other than tensors "
                "and plain data; not loaded)"
            ) from exc
        except Exception as exc:  # torch raises several types for damaged archives
            raise ValueError(f"value network file {path} is corrupted or not a model file of this project") from exc
        if not isinstance(blob, dict) or blob.get("format") != FORMAT_NAME:
            raise ValueError(f"{path} is not a {FORMAT_NAME} file")
        if blob.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{path} has format version {blob.get('format_version')!r}; this code reads version {FORMAT_VERSION}"
            )
        try:
            meta = json.loads(blob["metadata"])
            state = blob["state"]
            theta_name = meta["theta_pair"]
            stored_params = GameParams.from_dict(meta["game_params"])
            arch = ArchConfig.from_dict(meta["arch"])
            norm = Normalisation.from_dict(meta["normalisation"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"value network file {path} is corrupted: metadata unreadable ({exc!r})") from exc
        if not isinstance(state, dict) or _weights_digest(state) != meta.get("weights_sha256"):
            raise ValueError(f"value network file {path} is corrupted: weights do not match their SHA-256 checksum")
        _check_sidecar(path, meta)
        if params is not None:
            diff = params.game_mismatch(stored_params)
            if diff:
                detail = ", ".join(f"{k}: ours {a} vs model {b}" for k, (a, b) in diff.items())
                raise ValueError(
                    f"value network {path} was trained under other game constants ({detail}); "
                    "retrain it with `python -m training train` under the current constants"
                )
        network = ValueNetwork(theta_pair(theta_name), stored_params, arch, norm)
        try:
            network.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"value network file {path} is corrupted: tensors do not fit its architecture") from exc
        return cls(theta_name, network, meta)


def swap_twin(model: ValueModel) -> ValueModel:
    """The model of the mirror θ pair (θ2, θ1): the same weights read with the cars swapped.

    V̂_twin(x, t) = swap V̂(swap x, t) exactly, as the equilibria of the two pairs are each other's mirror images
    (``ArchConfig.swapped``; the twin of a twin is the model itself). Its metadata keep the training run's config
    and metrics and name the model it was made from (``swap_of``). Raises ``ValueError`` for θ1 = θ2.
    """
    th = model.network.theta
    if th[0] == th[1]:
        raise ValueError(f"{model.theta_pair} has θ1 = θ2: its mirror pair is itself (use the branched_mirror arch)")
    arch = replace(model.arch, swapped=not model.arch.swapped)
    net = ValueNetwork(th[::-1], model.params, arch, model.network.norm)
    net.load_state_dict(model.network.state_dict(), strict=True)
    meta = {k: model.metadata[k] for k in ("train_config", "metrics") if k in model.metadata}
    if arch.swapped:  # (the twin of a twin is the network as trained)
        meta["swap_of"] = model.theta_pair
    return ValueModel(mirror_theta_pair(model.theta_pair), net, meta)


def load_value_model(
    theta: Any, directory: str | os.PathLike | None = None, params: GameParams | None = DEFAULT_PARAMS
) -> ValueModel:
    """The trained value network of θ pair ``theta`` (``"a_a"``, ``"a_na"``, ``"na_a"``, ``"na_na"``).

    Parameters
    ----------
    theta : str or pair
        θ pair, car 1 first: a name or any other spelling :func:`~intersection_env.params.parse_theta_pair`
        accepts.
    directory : path, optional
        Directory of ``<theta>.pt`` files; default the shipped models (``agents/models``).
    params : GameParams or None
        Refuse a model trained under other constants (``None``: accept any).
    """
    theta = parse_theta_pair(theta)[0]
    path = model_path(theta, directory)
    if not path.is_file():
        raise FileNotFoundError(
            f"no value network for theta pair {theta!r}: {path} does not exist "
            f"(train it with `python -m training train --theta {theta} --out {path.parent}`)"
        )
    model = ValueModel.load(path, params)
    if model.theta_pair != theta:
        raise ValueError(f"{path} holds the model of theta pair {model.theta_pair!r}, not {theta!r}")
    return model


class ValueModelSet:
    """Value networks of several θ pairs evaluated in one batched call (implements ``ValueSet``).

    All models must share one architecture up to ``mirror`` (swap-symmetric models, whose MLP also runs at the
    swapped states, form a second stack) and ``swapped`` (a twin's rows are swapped in and out); the weights of
    each stack are stacked once into arrays of shape
    (P, E, fan_in, fan_out), so :meth:`values` runs one matmul per layer and stack for every θ pair and expert.

    Parameters
    ----------
    models : sequence of ValueModel
        One per θ pair, in the order of axis 0 of :meth:`values`.
    """

    def __init__(self, models: Sequence[ValueModel]) -> None:
        models = list(models)
        if not models:
            raise ValueError("ValueModelSet needs at least one model")
        names = [m.theta_pair for m in models]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate theta pairs in ValueModelSet: {names}")
        # ``mirror`` may differ between the models: the swap-symmetric ones (whose MLP also runs at the swapped
        # states) and the others are stacked apart
        kinds = ("mirror", "swapped")
        shared = {k: v for k, v in models[0].arch.to_dict().items() if k not in kinds}
        for m in models[1:]:
            if {k: v for k, v in m.arch.to_dict().items() if k not in kinds} != shared:
                raise ValueError(
                    f"models of one ValueModelSet must share an architecture ({models[0].theta_pair}: "
                    f"{models[0].arch}, {m.theta_pair}: {m.arch})"
                )
            if m.params.game_mismatch(models[0].params):
                raise ValueError(f"models {models[0].theta_pair} and {m.theta_pair} were trained under other constants")
        self.models = {m.theta_pair: m for m in models}
        self.theta_pairs: tuple[str, ...] = tuple(names)
        self.params: GameParams = models[0].params
        self.arch = replace(models[0].arch, mirror=any(m.arch.mirror for m in models), swapped=False)
        # the twins (``swapped``) are evaluated at the swapped states, their outputs swapped back
        self._swapped = np.array([m.arch.swapped for m in models])
        # float64 numpy for every batch size: a state's value must not depend on what else is in the batch
        # (the policy objects ask for ~40 rows, the sweep engine for thousands; float32 kernels of different
        # shapes round differently and the belief amplifies λ·Q differences of 1e-4), and float64 costs
        # well under a millisecond per decision.
        # per kind: (model indices, arch, weights (P_k, E, in, out), biases, buffers), numpy float64
        self._stacks = []
        for flag in (False, True):
            idx = [k for k, m in enumerate(models) if m.arch.mirror == flag]
            if not idx:
                continue
            nets = [models[k].network for k in idx]
            with torch.no_grad():
                w = [np.stack([n.weights[k].double().numpy() for n in nets]) for k in range(len(nets[0].weights))]
                b = [np.stack([n.biases[k].double().numpy() for n in nets]) for k in range(len(nets[0].biases))]
                buffers = [n.buffer_dict() for n in nets]
                buf = {k: np.stack([bb[k].double().numpy() for bb in buffers]) for k in buffers[0]}
            self._stacks.append((np.array(idx), replace(self.arch, mirror=flag), w, b, buf))

    def __getitem__(self, name: str) -> ValueModel:
        """The single model of θ pair ``name``."""
        try:
            return self.models[name]
        except KeyError:
            raise KeyError(f"theta pair {name!r} is not in this set; it holds {', '.join(self.theta_pairs)}") from None

    def __len__(self) -> int:
        return len(self.theta_pairs)

    def __iter__(self):
        return iter(self.theta_pairs)

    def values(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """Values of both cars under every θ pair in one call.

        Parameters
        ----------
        x : array (P, N, 4)
            Joint states [m, m/s]; axis 0 follows ``theta_pairs``.
        t : array (P, N)
            Times [s].

        Returns
        -------
        array (P, N, 2)
            (V̂1, V̂2) of θ pair p at (x[p, n], t[p, n]).
        """
        x = np.asarray(x, dtype=np.float64)
        t = np.asarray(t, dtype=np.float64)
        p = len(self.theta_pairs)
        if x.ndim != 3 or x.shape[0] != p or x.shape[2] != 4:
            raise ValueError(f"x must have shape (P={p}, N, 4) following theta_pairs {self.theta_pairs}; got {x.shape}")
        if t.shape != x.shape[:2]:
            raise ValueError(f"t must have shape {x.shape[:2]} (P, N); got {t.shape}")
        swapped = self._swapped.any()
        if swapped:
            x = np.where(self._swapped[:, None, None], x[..., list(SWAP)], x)
        if len(self._stacks) == 1:
            _, arch, w, b, buf = self._stacks[0]
            out = _forward(w, b, buf, x, t, arch, _NumpyOps, self.params)
        else:
            out = np.empty((*x.shape[:2], 2))
            for idx, arch, w, b, buf in self._stacks:
                out[idx] = _forward(w, b, buf, x[idx], t[idx], arch, _NumpyOps, self.params)
        if swapped:
            out = np.where(self._swapped[:, None, None], out[..., ::-1], out)
        return out


def seed_model_dir(seed: int) -> Path:
    """Directory of the shipped network set of training seed ``seed``: ``agents/models`` for the default set
    (seed 0), ``agents/models/seed<k>`` for the others. Raises ``FileNotFoundError`` naming it when absent."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer (got {seed!r})")
    directory = MODEL_DIR if seed == 0 else MODEL_DIR / f"seed{int(seed)}"
    if not directory.is_dir():
        shipped = sorted(p.name for p in MODEL_DIR.glob("seed*") if p.is_dir())
        raise FileNotFoundError(
            f"no shipped value networks of seed {seed}: {directory} does not exist "
            f"(shipped: seed 0 in {MODEL_DIR}{''.join(', ' + n for n in shipped)})"
        )
    return directory


def load_value_models(
    names: Iterable[str] = THETA_PAIRS,
    directory: str | os.PathLike | None = None,
    params: GameParams | None = DEFAULT_PARAMS,
    seed: int | None = None,
) -> ValueModelSet:
    """The value networks of θ pairs ``names`` (default all four) as one :class:`ValueModelSet`.

    From ``directory``, or the shipped set of training seed ``seed`` (:func:`seed_model_dir`; ``None`` and 0:
    the default set in ``agents/models``); not both.
    """
    if seed is not None:
        if directory is not None:
            raise ValueError("give either directory or seed to load_value_models, not both")
        directory = seed_model_dir(seed)
    return ValueModelSet([load_value_model(name, directory, params) for name in names])
