"""The architecture of the value networks: its configuration, input normalisation and the one forward pass.

The forward pass is written once (:func:`stacked_forward`) over two small operation sets, :class:`TorchOps`
(training; co-states by autograd) and :class:`NumpyOps` (float64 evaluation of
:class:`~agents.value_net.value_set.ValueModelSet` at every batch size), on P stacked models at a time.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from intersection_env.game import SWAP, free_value_core
from intersection_env.params import DEFAULT_PARAMS, THETA_RANGE, GameParams

__all__ = [
    "ARCH_PRESETS",
    "FIXED_ARCH",
    "SOFTPLUS_FLOOR",
    "THETA_CENTRE",
    "THETA_HALF",
    "ArchConfig",
    "Normalisation",
    "NumpyOps",
    "TorchOps",
    "ValueNetwork",
    "conditioned_features",
    "input_features",
    "model_buffers",
    "stacked_forward",
    "stacked_inputs",
]

FIXED_ARCH: dict[str, Any] = {
    "gating": "unresolved",
    "output": "linear",
    "physical_features": True,
    "gate_sharpness": None,
    "gap_features": True,
    "baseline": False,
    "bounded": True,
    "branches": True,
}
"""Architecture entries every model file records and this code has one value for (those of the shipped models):
one expert gated by (1 − p1)(1 − p2), linear outputs, the zone and gap input features, gates as sharp as the
collision term (κ = γ), V̂ = V_free − gate·penalty with one penalty head per equilibrium branch."""

_FORMER_DEFAULTS: dict[str, Any] = {**FIXED_ARCH, "baseline": True, "bounded": False, "branches": False}
"""What a file written before an entry of :data:`FIXED_ARCH` existed meant by leaving it out."""


@dataclass(frozen=True)
class ArchConfig:
    """The architecture of a value network (saved with the model; :data:`FIXED_ARCH` is the rest of it)."""

    hidden: int = 32
    """Width of each hidden layer of the MLP."""
    depth: int = 3
    """Number of hidden tanh layers of the MLP."""
    branch_width: float = 0.05
    """Width of the soft switch between the two branches, in value units of the social penalty difference:
    w = σ((S_2 − S_1)/width) weighs branch 1."""
    mirror: bool = False
    """(For a θ pair with θ1 = θ2) exact swap symmetry: branch 2 ("car 2 first") is branch 1 at the swapped state
    with the cars swapped, so V̂(swap x) = swap V̂(x) by construction; at an exactly symmetric state (d1 = d2,
    v1 = v2) V̂ is branch 1, the data set's "car 1 first" convention for symmetric instances."""
    swapped: bool = False
    """(For a θ pair with θ1 ≠ θ2) the network of the mirror pair (θ2, θ1) read with the cars swapped:
    V̂(x) = swap V̂'(swap x), as the two pairs' equilibria are each other's mirror images. Its weights,
    normalisation and zone buffers are those of the (θ2, θ1) network (:func:`~agents.value_net.io.swap_twin`)."""

    def __post_init__(self) -> None:
        if int(self.hidden) != self.hidden or self.hidden < 1 or int(self.depth) != self.depth or self.depth < 1:
            raise ValueError(f"ArchConfig.hidden and depth must be positive integers (got {self.hidden}, {self.depth})")
        if self.mirror and self.swapped:
            raise ValueError("ArchConfig.mirror and swapped exclude each other (mirror: θ1 = θ2, swapped: θ1 ≠ θ2)")
        if not (math.isfinite(self.branch_width) and self.branch_width > 0):
            raise ValueError(f"ArchConfig.branch_width must be a finite number > 0 (got {self.branch_width})")

    n_experts = 1
    """Expert MLPs (the stored weights keep their expert axis, of this length)."""
    n_outputs = 4
    """Outputs of the MLP: one penalty per car and branch, branch-major (branch 1's two cars first)."""
    n_inputs = 11
    """Width of the MLP input z: the normalised (x, t), four zone sigmoids and two gap features."""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable), with the :data:`FIXED_ARCH` entries the model files record."""
        own = asdict(self)
        return {
            "gating": FIXED_ARCH["gating"],
            "hidden": own.pop("hidden"),
            "depth": own.pop("depth"),
            **{k: v for k, v in FIXED_ARCH.items() if k != "gating"},
            **own,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ArchConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error.

        Every :data:`FIXED_ARCH` entry must have its one value (one left out has the meaning it had when files
        did not record it); ``conflict_features: false``, written by earlier versions, is accepted and dropped.
        Another value is an architecture this version no longer has: an error that says so.
        """
        data = dict(data)
        if data.pop("conflict_features", False):
            raise ValueError(f"value network architecture no longer supported (conflict_features): {data}")
        for key, value in FIXED_ARCH.items():
            got = data.pop(key, _FORMER_DEFAULTS[key])
            if got != value:
                raise ValueError(
                    f"value network architecture no longer supported ({key} = {got!r}; this version has only the "
                    f"shipped models' architecture, {key} = {value!r}); retrain it with `python -m training train`"
                )
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown ArchConfig field(s) {unknown}; accepted: {sorted(names | set(FIXED_ARCH))}")
        return cls(**data)


ARCH_PRESETS: dict[str, ArchConfig] = {
    "branched": ArchConfig(),
    "branched_mirror": ArchConfig(mirror=True),
}
"""The architectures of the shipped models: ``branched`` (a_na, and na_a as its swap twin) and ``branched_mirror``,
the same with exact swap symmetry, for the θ pairs with θ1 = θ2 (a_a, na_na)."""


@dataclass(frozen=True)
class Normalisation:
    """Affine input normalisation and output scaling stored inside a model.

    ``z = (x − x_mean) / x_scale``, ``τ = (t − t_mean) / t_scale``; each car's branch penalty is
    ``v_scale · softplus(v_shift + y)`` for an MLP output y.
    """

    x_mean: tuple[float, float, float, float] = (25.0, 18.0, 25.0, 18.0)
    x_scale: tuple[float, float, float, float] = (10.0, 5.0, 10.0, 5.0)
    t_mean: float = 1.5
    t_scale: float = 1.0
    v_shift: tuple[float, float] = (0.0, 0.0)
    v_scale: tuple[float, float] = (1.0, 1.0)

    @classmethod
    def fit(cls, x: NDArray, t: NDArray, penalty: NDArray, weights: NDArray | None = None) -> Normalisation:
        """Normalisation from training data: x (N, 4), t (N,) to zero mean and unit std; penalty (N, 2) the
        V_free − V (≥ 0) that the branch penalties fit.

        v_scale = the mean |penalty| of each car (with ``weights`` (N,), the weighted mean; at least 1e-3) and
        v_shift = softplus⁻¹(1), so an MLP output 0 gives the mean penalty.
        """
        x_mean = x.mean(axis=0)
        x_scale = np.maximum(x.std(axis=0), 1e-3)
        w = np.ones(len(penalty)) if weights is None else np.asarray(weights, dtype=np.float64)
        scale = np.maximum((w[:, None] * np.abs(penalty)).sum(axis=0) / w.sum(), 1e-3)
        shift = np.full(2, math.log(math.expm1(1.0)))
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
"""Lowest input of the torch softplus (see :meth:`TorchOps.softplus`)."""


class TorchOps:
    """The array operations of :func:`stacked_forward` on torch tensors (autograd, float32 or float64)."""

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
        """log(1 + e^a) = logaddexp(0, a), as numpy computes it (F.softplus switches to a above 20).

        Inputs below :data:`SOFTPLUS_FLOOR` are raised to it: logaddexp's second derivative is NaN in float32
        below about −88 (e^a underflows), which the co-state loss differentiates through; softplus(−50) = 2e-22,
        so values do not move.
        """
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
        """(P·E, N, K) -> (P, E, N, K)."""
        return h.reshape(p, e, h.shape[-2], h.shape[-1])

    @staticmethod
    def gated_sum(gates, out):
        """Σ_e gates (P, E, N) · out (P, E, N, 2) -> (P, N, 2)."""
        return (gates[..., None] * out).sum(dim=1)


def tanh64(a: ArrayLike, out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """tanh of a float64 array, by torch's vectorised kernel: into ``out`` (a C-contiguous float64 array; it may
    be ``a`` itself), else into a new array.

    The value networks' numpy inference spends most of its time here: numpy's float64 tanh took 47–55 ns per
    element on the project's machines, torch's 16 ns on one thread (within 1 ulp); below ~500 elements torch's
    call overhead makes it the slower one (10 against 6 µs for 128). Each element's result is the same whatever
    the array's size or offset and torch's thread count (tests/test_value_net.py), so a state's values do not
    depend on its batch.
    """
    if out is None:
        out = np.array(a, dtype=np.float64, order="C")
    elif out is not a:
        np.copyto(out, a)
    if not (out.flags.c_contiguous and out.flags.writeable and out.dtype == np.float64):
        raise ValueError("tanh64 writes into a writeable C-contiguous float64 array")
    flat = out.reshape(-1)
    if _TANH_CHUNK < flat.size <= _TANH_SERIAL_LIMIT:  # torch would share these among its threads, left spinning
        for start in range(0, flat.size, _TANH_CHUNK):
            torch.from_numpy(flat[start : start + _TANH_CHUNK]).tanh_()
    else:
        torch.from_numpy(flat).tanh_()
    return out


_TANH_CHUNK = 1024
"""Elements per call that torch's tanh computes on the calling thread (from ~1,100 it used every thread)."""
_TANH_SERIAL_LIMIT = 8192
"""Up to this many elements (a decision's arrays) :func:`tanh64` runs in chunks on the calling thread: shared out,
a few µs of work per thread left the threads spinning, twice the decision's CPU time."""


class NumpyOps:
    """The array operations of :func:`stacked_forward` on numpy arrays (run in float64)."""

    @staticmethod
    def sigmoid(z):
        # 0.5(1 + tanh(z/2)) is the logistic function without overflow for any z
        y = np.multiply(z, 0.5, dtype=np.float64, order="C")
        tanh64(y, out=y)
        y += 1.0
        y *= 0.5
        return y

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
        return tanh64(a)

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


def stacked_inputs(x: Any, t: Any, theta_pairs: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """x (P, N, 4) [m, m/s] and t (P, N) [s] as float64 arrays, one row per θ pair of ``theta_pairs`` (the inputs
    of a set of networks); ``ValueError`` naming the shapes otherwise."""
    x = np.asarray(x, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    p = len(theta_pairs)
    if x.ndim != 3 or x.shape[0] != p or x.shape[2] != 4:
        raise ValueError(f"x must have shape (P={p}, N, 4) following theta_pairs {tuple(theta_pairs)}; got {x.shape}")
    if t.shape != x.shape[:2]:
        raise ValueError(f"t must have shape {x.shape[:2]} (P, N); got {t.shape}")
    return x, t


def input_features(x, t, buf, ops):
    """The MLP input z of P stacked models: x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 11).

    The state and time normalised by the buffers ``x_mean``, ``x_scale``, ``t_mean``, ``t_scale``; the zone
    sigmoids σ(γ(dᵢ − zone_entry(θᵢ))) and σ(γ(dᵢ − zone_exit)) of both cars; the gap d1 − d2 and the gap of
    constant-speed times to the zone exit (speeds floored at 1 m/s). Every buffer has a leading P axis;
    ``zone_entry`` may also be per point, (P, N, 2).
    """
    d1, d2 = x[..., 0], x[..., 2]
    parts = [
        (x - buf["x_mean"][:, None, :]) / buf["x_scale"][:, None, :],
        ((t - buf["t_mean"]) / buf["t_scale"])[..., None],
    ]
    gam = buf["gamma"]
    exit_ = buf["zone_exit"]
    entry = buf["zone_entry"]  # (P, 2), or (P, N, 2): each point's own zone entries (θ per point)
    e1, e2 = (entry[:, 0:1], entry[:, 1:2]) if entry.ndim == 2 else (entry[..., 0], entry[..., 1])
    zone = [
        ops.sigmoid(gam * (d1 - e1)),
        ops.sigmoid(gam * (d1 - exit_)),
        ops.sigmoid(gam * (d2 - e2)),
        ops.sigmoid(gam * (d2 - exit_)),
    ]
    parts.append(ops.stack(zone, -1))
    v1, v2 = ops.at_least(x[..., 1], 1.0), ops.at_least(x[..., 3], 1.0)  # a stopped car: finite, large time
    parts.append(ops.stack([d1 - d2, (exit_ - d1) / v1 - (exit_ - d2) / v2], -1))
    return ops.concat(parts)


THETA_CENTRE = 0.5 * (THETA_RANGE[0] + THETA_RANGE[1])
THETA_HALF = 0.5 * (THETA_RANGE[1] - THETA_RANGE[0])
"""A θ-conditioned network's θ inputs are (θ − THETA_CENTRE)/THETA_HALF, in [−1, 1] over the accepted range."""


def conditioned_features(x, t, buf, ops, theta, params: GameParams):
    """The MLP input of θ-conditioned networks: :func:`input_features` with each point's zone entries, then its
    (θ − 3)/2; x (P, N, 4), t (P, N), theta (P, N, 2) -> (P, N, 13)."""
    entry = params.crossing - theta * (0.5 * params.car_width)  # GameParams.zone_entry per point
    return ops.concat([input_features(x, t, {**buf, "zone_entry": entry}, ops), (theta - THETA_CENTRE) / THETA_HALF])


def stacked_forward(
    weights,
    biases,
    buf,
    x,
    t,
    arch: ArchConfig,
    ops,
    params: GameParams,
    heads: bool = False,
    mirror_mask=None,
    theta=None,
):
    """Values of P stacked models, written once for torch (``ops=TorchOps``) and numpy (``NumpyOps``).

    x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2). With ``heads`` the values of both branches
    (P, N, branch, 2) and their ungated social penalties (P, N, branch) instead. ``weights[l]`` has shape
    (P, E, fan_in, fan_out), ``biases[l]`` (P, E, 1, fan_out); every buffer (:func:`model_buffers`) has a
    leading P axis. ``params`` (shared by the P models) gives V_free as Python floats, so that its numpy
    values are :func:`intersection_env.game.free_value` to the last bit. ``arch.swapped`` is the caller's
    to apply (swap the states in and the outputs back). ``mirror_mask`` (P,) bool, with ``arch.mirror``: only
    those models are mirror models; the others read both branches from their own outputs at the N states (one
    stack for both kinds: each model's values are those of its own stack, bit for bit). ``theta`` (P, N, 2), for
    θ-conditioned networks: each point's (θ1, θ2) (:func:`conditioned_features`).
    """
    p = t.shape[0]
    e = arch.n_experts
    n = x.shape[1]
    mirror = arch.mirror
    xin, tin, thin = x, t, theta
    if mirror:  # the swapped states too: a mirror model's branch 2 is its branch 1 there (rows n: of the MLP)
        xin, tin = ops.concat_rows([x, x[..., list(SWAP)]]), ops.concat_rows([t, t])
        if theta is not None:
            thin = ops.concat_rows([theta, ops.flip_last(theta)])
    exit_ = buf["zone_exit"]
    z = input_features(xin, tin, buf, ops) if theta is None else conditioned_features(xin, tin, buf, ops, thin, params)
    h = ops.experts_in(z, e)
    n_layers = len(weights)
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        h = ops.affine(h, w, b)
        if k < n_layers - 1:
            h = ops.tanh(h)
    out = ops.experts_out(h, p, e)  # (P, E, N, 4) (2N rows for mirror models)
    d1, d2 = x[..., 0], x[..., 2]
    kappa = buf["kappa"]
    p1 = ops.sigmoid(kappa * (d1 - exit_))
    p2 = ops.sigmoid(kappa * (d2 - exit_))
    gates = ((1.0 - p1) * (1.0 - p2))[:, None]  # the learnt part vanishes once either car has passed
    tau = (params.horizon - t)[..., None]
    v_free = free_value_core(x[..., 0::2], x[..., 1::2], tau, params, ops.clip)
    # (P, E, N, branch, car): each branch's penalty, ≥ 0 in floating point, so V̂ ≤ V_free exactly
    out = out.reshape((*tuple(out.shape[:-1]), 2, 2))
    scale, shift = buf["v_scale"][:, None, None, None, :], buf["v_shift"][:, None, None, None, :]
    penalty = scale * ops.softplus(shift + out)
    if mirror:  # branch 2 at x = branch 1 at swap(x), cars swapped (the rows n: of the MLP)
        mirrored = ops.stack([penalty[:, :, :n, 0, :], ops.flip_last(penalty[:, :, n:, 0, :])], -2)
        if mirror_mask is None:
            penalty = mirrored
        else:
            penalty = ops.where(mirror_mask[:, None, None, None, None], mirrored, penalty[:, :, :n])
    social = ops.sum(penalty, -1)  # (P, E, N, branch)
    if heads:
        return v_free[:, :, None, :] - ops.sum(gates[..., None, None] * penalty, 1), ops.sum(social, 1)
    w = ops.sigmoid((social[..., 1] - social[..., 0]) / arch.branch_width)[..., None]
    if mirror or theta is not None:  # an exactly symmetric state (and game) takes branch 1, the data's convention
        tie = (x[..., 0] == x[..., 2]) & (x[..., 1] == x[..., 3])
        if mirror_mask is not None:
            tie = tie & mirror_mask[:, None]
        if theta is not None:
            tie = tie & (theta[..., 0] == theta[..., 1])
        w = ops.where(tie[:, None, :, None], 1.0, w)
    penalty = w * penalty[..., 0, :] + (1.0 - w) * penalty[..., 1, :]
    return v_free - ops.gated_sum(gates, penalty)


def model_buffers(theta: tuple[float, float], params: GameParams, norm: Normalisation) -> dict[str, torch.Tensor]:
    """Constant tensors of one model (no leading axis), float32.

    ``v_ref``, ``horizon`` and ``alpha`` are part of the file format (every model file holds them) but not of
    the forward pass, which reads those constants from ``params``.
    """
    return {
        "x_mean": torch.tensor(norm.x_mean, dtype=torch.float32),
        "x_scale": torch.tensor(norm.x_scale, dtype=torch.float32),
        "t_mean": torch.tensor([norm.t_mean], dtype=torch.float32),
        "t_scale": torch.tensor([norm.t_scale], dtype=torch.float32),
        "v_shift": torch.tensor(norm.v_shift, dtype=torch.float32),
        "v_scale": torch.tensor(norm.v_scale, dtype=torch.float32),
        "gamma": torch.tensor([params.sigmoid_sharpness], dtype=torch.float32),
        "kappa": torch.tensor([params.sigmoid_sharpness], dtype=torch.float32),
        "zone_exit": torch.tensor([params.zone_exit], dtype=torch.float32),
        "zone_entry": torch.tensor([params.zone_entry(theta[0]), params.zone_entry(theta[1])], dtype=torch.float32),
        "v_ref": torch.tensor([params.v_ref], dtype=torch.float32),
        "horizon": torch.tensor([params.horizon], dtype=torch.float32),
        "alpha": torch.tensor([params.progress_weight], dtype=torch.float32),
    }


class ValueNetwork(nn.Module):
    """Torch module of one θ pair's value network: ``forward(x (N, 4), t (N,)) -> (N, 2)``; with ``theta=None`` the
    θ-conditioned network of every pair, ``forward(x, t, theta (N, 2))`` (θ as two more inputs and per-point zones).

    Parameters
    ----------
    theta : (θ1, θ2) or None
        Aggressiveness of both cars (for the physical zone features); None: θ is an input per point.
    params : GameParams
        Game constants (zone positions, γ, the free value).
    arch : ArchConfig
        Architecture.
    norm : Normalisation
        Input normalisation and output scaling (stored as buffers); v_scale must be > 0.
    generator : torch.Generator, optional
        Source of the initial weights (Glorot-uniform, zero biases).
    """

    def __init__(
        self,
        theta: tuple[float, float],
        params: GameParams = DEFAULT_PARAMS,
        arch: ArchConfig = ARCH_PRESETS["branched"],
        norm: Normalisation | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch
        self.conditioned = theta is None
        self.theta = None if theta is None else (float(theta[0]), float(theta[1]))
        self.params = params
        self.norm = norm or Normalisation()
        if not min(self.norm.v_scale) > 0:
            raise ValueError(f"a value network needs v_scale > 0 (got {self.norm.v_scale})")
        if self.conditioned and (arch.mirror or arch.swapped):
            raise ValueError("a θ-conditioned value network has neither ArchConfig.mirror nor swapped (θ is an input)")
        if self.theta is not None and arch.mirror and self.theta[0] != self.theta[1]:
            raise ValueError(f"ArchConfig.mirror needs a θ pair with θ1 = θ2 (a swap-symmetric game); got {self.theta}")
        if self.theta is not None and arch.swapped and self.theta[0] == self.theta[1]:
            raise ValueError(f"ArchConfig.swapped needs a θ pair with θ1 ≠ θ2 (another pair's twin); got {self.theta}")
        # a swapped network computes in its twin's coordinates: the zone buffers are those of (θ2, θ1)
        own = (math.nan, math.nan) if self.theta is None else self.theta[::-1] if arch.swapped else self.theta
        for name, value in model_buffers(own, params, self.norm).items():
            self.register_buffer(name, value)
        self.n_inputs = arch.n_inputs + (2 if self.conditioned else 0)
        sizes = [self.n_inputs] + [arch.hidden] * arch.depth + [arch.n_outputs]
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

    def _run(self, x: torch.Tensor, t: torch.Tensor, heads: bool = False, theta: torch.Tensor | None = None):
        """:func:`stacked_forward` of this one network (a P = 1 stack), without the leading axis."""
        if self.conditioned != (theta is not None):
            raise ValueError(
                "a θ-conditioned value network needs theta (N, 2)"
                if self.conditioned
                else f"this value network is the one of θ = {self.theta}; it takes no theta"
            )
        buf = {k: v[None] for k, v in self.named_buffers()}
        ws = [w[None] for w in self.weights]
        bs = [b[None] for b in self.biases]
        if self.arch.swapped:  # the twin's network at the swapped state, its cars (and branches) swapped back
            x = x[..., list(SWAP)]
        th = None if theta is None else theta.to(x.dtype)[None]
        out = stacked_forward(ws, bs, buf, x[None], t[None], self.arch, TorchOps, self.params, heads=heads, theta=th)
        if not self.arch.swapped:
            return tuple(o[0] for o in out) if heads else out[0]
        if heads:
            return out[0][0].flip(-1).flip(-2), out[1][0].flip(-1)
        return out[0].flip(-1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """Values (V̂1, V̂2) of shape (N, 2) at states x (N, 4) [m, m/s] and times t (N,) [s] (and θ (N, 2) of a
        conditioned network)."""
        return self._run(x, t, theta=theta)

    def branch_values(
        self, x: torch.Tensor, t: torch.Tensor, theta: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Both branches: values (N, branch, 2) and social penalties (N, branch) at x (N, 4), t (N,).

        Branch 0 is "car 1 reaches the zone first", branch 1 "car 2 first"; :meth:`forward` takes the one with
        the smaller social penalty (softly, ``arch.branch_width``).
        """
        return self._run(x, t, heads=True, theta=theta)

    def value_and_costate(
        self, x: torch.Tensor, t: torch.Tensor, create_graph: bool = False, theta: torch.Tensor | None = None
    ):
        """Values (N, 2) and co-states ∇ₓV̂ᵢ (N, 2, 4) by autograd (``create_graph`` for training)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            v = self.forward(x, t, theta)
            return v, _costates(v, x, create_graph)

    def branch_value_and_costate(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        branch: torch.Tensor,
        create_graph: bool = False,
        theta: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Values (N, 2) and co-states (N, 2, 4) of the head ``branch`` (N,) int (0 / 1) of each point, and both
        heads' social penalties (N, branch) (:meth:`branch_values`; ``create_graph`` for training)."""
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            heads, social = self.branch_values(x, t, theta)
            v = heads[torch.arange(branch.shape[0]), branch]
            return v, _costates(v, x, create_graph), social


def _costates(v: torch.Tensor, x: torch.Tensor, create_graph: bool) -> torch.Tensor:
    """∇ₓ of each car's value, (N, 2, 4), from values v (N, 2) computed from x (N, 4) with gradients on."""
    rows = [torch.autograd.grad(v[:, i].sum(), x, create_graph=create_graph, retain_graph=True)[0] for i in range(2)]
    return torch.stack(rows, dim=1)
