"""Co-state networks λ̂ᵢ[vᵢ](x, t; θ): each car's own-speed co-state of the open-loop equilibrium, per θ pair.

The equilibrium's control is the Hamiltonian maximiser against the other car's plan, uᵢ = clip(λᵢ[vᵢ]/2, u_min,
u_max), so these two entries are all the ``"costate"`` decision rule and its likelihood read. Architecture, with
the value networks' input features z(x, t) (:func:`agents.value_net.input_features`)::

    λ̂ᵢ = λ_free,i + (1 − p1)(1 − p2) · sᵢ · [w · r_i^(1) + (1 − w) · r_i^(2)],    w = σ(ℓ)

- λ_free,i is the co-state of the car alone (:func:`intersection_env.game.free_costate_core`), exact once either
  car has passed the zone (pᵢ = σ(γ(dᵢ − zone_exit)), the collision term is then zero for the rest of the game);
- r^(b) are the two equilibrium branches' residuals (b = 1: car 1 reaches the zone first, b = 2: car 2 first) and
  ℓ the logit of "branch 1 is the game's selection": one tanh MLP fc11-(fc{hidden}-tanh)×depth-fc5 on z;
- sᵢ is each car's residual scale (a buffer fitted to the training data).

The forward pass is written once (:func:`costate_forward`) for torch (training) and numpy (:class:`CostateNumpyOps`);
float64 inference (:class:`CostateModelSet`, all θ pairs in one call) runs a fused transcription of it with a third
of the array calls, equal to it bit for bit (a test). Files ``<theta>.pt`` hold plain tensors and a JSON metadata
string, read with ``torch.load(weights_only=True)``; the shipped sets are ``agents/costate_models`` (seed 0) and
``agents/costate_models/seed<k>``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
from collections.abc import Iterable, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from agents.atomic import atomic_write
from agents.value_net.architecture import (
    NumpyOps,
    TorchOps,
    conditioned_features,
    input_features,
    stacked_inputs,
)
from agents.value_net.conditioned import conditioned_pairs
from agents.value_net.io import read_model_file, shipped_seed_dir, weights_digest
from intersection_env.game import free_costate_core
from intersection_env.params import (
    DEFAULT_PARAMS,
    THETA_PAIRS,
    GameParams,
    paper_theta_pair,
    theta_pair,
)

__all__ = [
    "CONDITIONED_FILE",
    "COSTATE_FORMAT",
    "COSTATE_MODEL_DIR",
    "ConditionedCostateSet",
    "CostateModelSet",
    "CostateNetwork",
    "CostateNumpyOps",
    "costate_forward",
    "costate_model_dir",
    "load_conditioned_costate_model",
    "load_costate_models",
]

COSTATE_FORMAT = ("intersection-costate-net", 1)
"""(format name, version) of a co-state network file."""
COSTATE_MODEL_DIR = Path(str(resources.files("agents") / "costate_models")).resolve()
"""Directory of the shipped co-state networks of seed 0 (``agents/costate_models``)."""

SWITCH_GAIN = 5.0
"""The branch weight is w = σ(5ℓ): the branch the logit favours, taken more decisively than the cross-entropy
fit of ℓ alone would (the equilibrium jumps between the branches; closed loop of the mixed pairs within 5 %
at 89–94 % of test x0 with σ(ℓ), 94–97 % with σ(5ℓ))."""
_MAX_WIDTH = 1024
"""Largest hidden width / depth a file may declare (sizes read from files are bounded)."""
_MAX_DEPTH = 16


class CostateNumpyOps(NumpyOps):
    """:class:`~agents.value_net.architecture.NumpyOps` with numpy's own tanh: a decision's arrays are a few hundred
    numbers, where numpy's call costs less than torch's (the value networks' many rows take torch's)."""

    @staticmethod
    def tanh(a):
        return np.tanh(a)

    @staticmethod
    def sigmoid(z):
        return 0.5 * (1.0 + np.tanh(0.5 * z))


def costate_forward(weights, biases, buf, x, t, ops, params: GameParams, heads: bool = False, theta=None):
    """Own-speed co-states (λ̂1[v1], λ̂2[v2]) of P stacked networks: x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2).

    ``weights[l]`` (P, fan_in, fan_out), ``biases[l]`` (P, 1, fan_out); every buffer has a leading P axis. With
    ``heads``: both branches' co-states (P, N, branch, 2) and the branch-1 logit (P, N) instead. ``theta``
    (P, N, 2), for θ-conditioned networks: each point's (θ1, θ2), which set its zone entries and are two more
    inputs, (θ − 3)/2.
    """
    h = input_features(x, t, buf, ops) if theta is None else conditioned_features(x, t, buf, ops, theta, params)
    n_layers = len(weights)
    for k, (w, b) in enumerate(zip(weights, biases, strict=True)):
        h = h @ w + b
        if k < n_layers - 1:
            h = ops.tanh(h)
    exit_ = buf["zone_exit"]
    gate = (1.0 - ops.sigmoid(buf["kappa"] * (x[..., 0] - exit_))) * (
        1.0 - ops.sigmoid(buf["kappa"] * (x[..., 2] - exit_))
    )
    tau = params.horizon - t
    free = ops.stack(
        [free_costate_core(x[..., 1], tau, params, ops.clip), free_costate_core(x[..., 3], tau, params, ops.clip)], -1
    )  # (P, N, 2)
    scale = buf["lam_scale"][:, None, :]  # (P, 1, 2)
    logit = h[..., 4]
    if heads:
        r = ops.stack([h[..., 0:2], h[..., 2:4]], -2)  # (P, N, branch, 2)
        return free[..., None, :] + (gate[..., None] * scale)[..., None, :] * r, logit
    w = ops.sigmoid(SWITCH_GAIN * logit)[..., None]
    return free + gate[..., None] * scale * (w * h[..., 0:2] + (1.0 - w) * h[..., 2:4])


def _buffers(theta: tuple[float, float], params: GameParams, norm: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The constant tensors of one network (no leading axis), float32."""

    def f32(v: Any) -> torch.Tensor:
        return torch.tensor(np.atleast_1d(np.asarray(v, dtype=np.float64)), dtype=torch.float32)

    return {
        "x_mean": f32(norm["x_mean"]),
        "x_scale": f32(norm["x_scale"]),
        "t_mean": f32(norm["t_mean"]),
        "t_scale": f32(norm["t_scale"]),
        "lam_scale": f32(norm["lam_scale"]),
        "gamma": f32(params.sigmoid_sharpness),
        "kappa": f32(params.sigmoid_sharpness),
        "zone_exit": f32(params.zone_exit),
        "zone_entry": f32([params.zone_entry(theta[0]), params.zone_entry(theta[1])]),
    }


DEFAULT_NORM: dict[str, Any] = {
    "x_mean": [25.0, 18.0, 25.0, 18.0],
    "x_scale": [10.0, 5.0, 10.0, 5.0],
    "t_mean": 1.5,
    "t_scale": 1.0,
    "lam_scale": [1.0, 1.0],
}
"""Normalisation of an untrained network (training fits its own: :mod:`training.value_nets.costate`)."""


class CostateNetwork(nn.Module):
    """Torch module of one θ pair's co-state network: ``forward(x (N, 4), t (N,)) -> (N, 2)`` = (λ̂1[v1], λ̂2[v2]);
    with ``theta=None`` the θ-conditioned network of every pair: ``forward(x, t, theta (N, 2))``.

    Parameters
    ----------
    theta : (θ1, θ2) or None
        Aggressiveness of both cars (the zone features); None: θ is an input per point.
    params : GameParams
        Game constants (zones, γ, the free co-state).
    hidden, depth : int
        Width and number of the hidden tanh layers.
    norm : dict, optional
        ``x_mean`` (4,), ``x_scale`` (4,), ``t_mean``, ``t_scale``, ``lam_scale`` (2,); default :data:`DEFAULT_NORM`.
    generator : torch.Generator, optional
        Source of the initial weights (Glorot-uniform, zero biases).
    """

    n_outputs = 5

    def __init__(
        self,
        theta: tuple[float, float] | None,
        params: GameParams = DEFAULT_PARAMS,
        hidden: int = 64,
        depth: int = 3,
        norm: dict[str, Any] | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if not (0 < int(hidden) <= _MAX_WIDTH and 0 < int(depth) <= _MAX_DEPTH):
            raise ValueError(f"hidden must be in 1..{_MAX_WIDTH} and depth in 1..{_MAX_DEPTH} (got {hidden}, {depth})")
        self.conditioned = theta is None
        self.theta = None if theta is None else (float(theta[0]), float(theta[1]))
        self.n_inputs = 13 if self.conditioned else 11
        self.params = params
        self.hidden, self.depth = int(hidden), int(depth)
        self.norm = {**DEFAULT_NORM, **(norm or {})}
        for name, value in _buffers(self.theta or (math.nan, math.nan), params, self.norm).items():
            self.register_buffer(name, value)
        sizes = [self.n_inputs] + [self.hidden] * self.depth + [self.n_outputs]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = float(np.sqrt(6.0 / (fan_in + fan_out)))
            self.weights.append(nn.Parameter((torch.rand(fan_in, fan_out, generator=generator) * 2.0 - 1.0) * bound))
            self.biases.append(nn.Parameter(torch.zeros(1, fan_out)))

    def _run(self, x: torch.Tensor, t: torch.Tensor, heads: bool = False, theta: torch.Tensor | None = None):
        if self.conditioned != (theta is not None):
            raise ValueError(
                "a θ-conditioned co-state network needs theta (N, 2)"
                if self.conditioned
                else f"this co-state network is the one of θ = {self.theta}; it takes no theta"
            )
        buf = {k: v[None] for k, v in self.named_buffers()}
        out = costate_forward(
            [w[None] for w in self.weights],
            [b[None] for b in self.biases],
            buf,
            x[None],
            t[None],
            TorchOps,
            self.params,
            heads,
            None if theta is None else theta.to(x.dtype)[None],
        )
        return (out[0][0], out[1][0]) if heads else out[0]

    def forward(self, x: torch.Tensor, t: torch.Tensor, theta: torch.Tensor | None = None) -> torch.Tensor:
        """(λ̂1[v1], λ̂2[v2]), shape (N, 2), at states x (N, 4) [m, m/s] and times t (N,) [s] (and θ (N, 2) of a
        conditioned network)."""
        return self._run(x, t, theta=theta)

    def branch_costates(
        self, x: torch.Tensor, t: torch.Tensor, theta: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Both branches' co-states (N, branch, 2) and the logit (N,) of branch 1 ("car 1 first") being selected."""
        return self._run(x, t, heads=True, theta=theta)

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
        """Write ``path`` (plain tensors + JSON metadata) atomically; returns it."""
        path = Path(path)
        state = {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}
        meta = {
            **(metadata or {}),
            "format": COSTATE_FORMAT[0],
            "format_version": COSTATE_FORMAT[1],
            "theta": None if self.theta is None else list(self.theta),
            "game_params": self.params.to_dict(),
            "hidden": self.hidden,
            "depth": self.depth,
            "normalisation": self.norm,
            "weights_sha256": weights_digest(state),
        }
        blob = {
            "format": COSTATE_FORMAT[0],
            "format_version": COSTATE_FORMAT[1],
            "metadata": json.dumps(meta),
            "state": state,
        }
        atomic_write(path, lambda fh: torch.save(blob, fh))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS) -> tuple[CostateNetwork, dict]:
        """(network, metadata) of a file written by :meth:`save`; ``ValueError`` for a damaged or foreign file or
        one trained under game constants other than ``params`` (``None``: accept any), ``FileNotFoundError``."""
        path = Path(path)
        blob = read_model_file(path, "co-state network", *COSTATE_FORMAT)
        try:
            meta = json.loads(blob["metadata"])
            state = blob["state"]
            stored = GameParams.from_dict(meta["game_params"])
            theta = None if meta["theta"] is None else tuple(meta["theta"])
            net = cls(theta, stored, int(meta["hidden"]), int(meta["depth"]), meta["normalisation"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"co-state network file {path} is corrupted: metadata unreadable ({exc!r})") from None
        if not isinstance(state, dict) or weights_digest(state) != meta.get("weights_sha256"):
            raise ValueError(f"co-state network file {path} is corrupted: weights do not match their SHA-256")
        if params is not None and params.game_mismatch(stored):
            raise ValueError(
                f"co-state network {path} was trained under other game constants {params.game_mismatch(stored)} "
                "(ours, file's); retrain it with `python -m training train-costate`"
            )
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"co-state network file {path} is corrupted: tensors do not fit its architecture") from exc
        return net.eval(), meta


class CostateModelSet:
    """Co-state networks of several θ pairs evaluated in one batched float64 numpy call (the agents' ``CostateSet``).

    Parameters
    ----------
    networks : sequence of (θ-pair name, CostateNetwork)
        One per θ pair, in the order of axis 0 of :meth:`costates`; all of one width and depth.
    """

    def __init__(self, networks: Sequence[tuple[str, CostateNetwork]], metadata: Sequence[dict] | None = None) -> None:
        networks = list(networks)
        if not networks:
            raise ValueError("CostateModelSet needs at least one network")
        names = [n for n, _ in networks]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate theta pairs in CostateModelSet: {names}")
        first = networks[0][1]
        for name, net in networks:
            if net.conditioned:
                raise ValueError("a θ-conditioned network goes in a ConditionedCostateSet, not a CostateModelSet")
            if tuple(net.theta) != theta_pair(name):
                raise ValueError(f"network of {name} was built for θ = {net.theta}")
            if (net.hidden, net.depth) != (first.hidden, first.depth) or net.params.game_mismatch(first.params):
                raise ValueError("networks of one CostateModelSet must share width, depth and game constants")
        self.theta_pairs: tuple[str, ...] = tuple(names)
        self.params: GameParams = first.params
        self.metadata = list(metadata or [{} for _ in names])
        with torch.no_grad():
            nets = [n for _, n in networks]
            self.weights = [np.stack([n.weights[k].double().numpy() for n in nets]) for k in range(len(first.weights))]
            self.biases = [np.stack([n.biases[k].double().numpy() for n in nets]) for k in range(len(first.biases))]
            self.buffers = {
                k: np.stack([dict(n.named_buffers())[k].double().numpy() for n in nets])
                for k, _ in first.named_buffers()
            }
        self._fused = self._fused_constants()

    def _fused_constants(self) -> dict[str, Any] | None:
        """The buffers shaped for :meth:`_forward`, or None when κ ≠ γ (the gate then needs its own sigmoids)."""
        b = self.buffers
        if not np.array_equal(b["kappa"], b["gamma"]):
            return None
        entry, exit_ = b["zone_entry"], b["zone_exit"]
        return {
            "x_mean": b["x_mean"][:, None, :],
            "x_scale": b["x_scale"][:, None, :],
            "t_mean": b["t_mean"],
            "t_scale": b["t_scale"],
            "zone_cols": [0, 0, 2, 2],
            "thresholds": np.stack([entry[:, 0], exit_[:, 0], entry[:, 1], exit_[:, 0]], -1)[:, None, :],
            "gamma": b["gamma"][:, :, None],
            "zone_exit": exit_,
            "lam_scale": b["lam_scale"][:, None, :],
        }

    def __len__(self) -> int:
        return len(self.theta_pairs)

    def costates(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """(λ̂1[v1], λ̂2[v2]) under every θ pair: x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2)."""
        x, t = stacked_inputs(x, t, self.theta_pairs)
        return self._forward(x, t)

    def _forward(self, x: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
        """:func:`costate_forward` on numpy, fused: the same floating-point operations on every element (equal to
        it bit for bit, tests/test_decision.py), in about a third of the array calls, which is what a decision of
        one state costs: the four zone sigmoids in one call, the gate from the zone-exit sigmoids it shares
        (κ = γ), the features written into one array."""
        c = self._fused
        if c is None:
            return costate_forward(self.weights, self.biases, self.buffers, x, t, CostateNumpyOps, self.params)
        p, n = t.shape
        z = np.empty((p, n, 11))
        np.subtract(x, c["x_mean"], out=z[..., 0:4])
        z[..., 0:4] /= c["x_scale"]
        np.subtract(t, c["t_mean"], out=z[..., 4])
        z[..., 4] /= c["t_scale"]
        zone = z[..., 5:9]
        np.subtract(x[..., c["zone_cols"]], c["thresholds"], out=zone)
        zone *= c["gamma"]
        zone *= 0.5  # the sigmoid 0.5(1 + tanh(z/2)) of NumpyOps, in place
        np.tanh(zone, out=zone)
        zone += 1.0
        zone *= 0.5
        d1, d2 = x[..., 0], x[..., 2]
        np.subtract(d1, d2, out=z[..., 9])
        exit_ = c["zone_exit"]
        v1, v2 = np.maximum(x[..., 1], 1.0), np.maximum(x[..., 3], 1.0)
        np.subtract((exit_ - d1) / v1, (exit_ - d2) / v2, out=z[..., 10])
        h = z
        last = len(self.weights) - 1
        for k, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w
            h += b
            if k < last:
                np.tanh(h, out=h)
        gate = (1.0 - zone[..., 1]) * (1.0 - zone[..., 3])
        tau = self.params.horizon - t
        free = np.empty((p, n, 2))
        free[..., 0] = free_costate_core(x[..., 1], tau, self.params, np.clip)
        free[..., 1] = free_costate_core(x[..., 3], tau, self.params, np.clip)
        w = CostateNumpyOps.sigmoid(SWITCH_GAIN * h[..., 4])[..., None]
        return free + gate[..., None] * c["lam_scale"] * (w * h[..., 0:2] + (1.0 - w) * h[..., 2:4])


def costate_model_dir(seed: int = 0) -> Path:
    """Directory of the shipped co-state networks of training seed ``seed`` (seed 0: ``agents/costate_models``)."""
    return shipped_seed_dir(COSTATE_MODEL_DIR, seed, "co-state networks")


def load_costate_models(
    names: Iterable[str] = THETA_PAIRS,
    directory: str | os.PathLike | None = None,
    params: GameParams | None = DEFAULT_PARAMS,
    seed: int | None = None,
) -> CostateModelSet:
    """The co-state networks of θ pairs ``names`` (default all four) from ``directory`` or the shipped set of
    ``seed`` (default seed 0); not both."""
    if seed is not None and directory is not None:
        raise ValueError("give either directory or seed to load_costate_models, not both")
    root = Path(directory) if directory is not None else costate_model_dir(seed or 0)
    nets, metas = [], []
    for name in names:
        name = paper_theta_pair(name)[0]
        path = root / f"{name}.pt"
        if not path.is_file():
            raise FileNotFoundError(
                f"no co-state network for theta pair {name!r}: {path} does not exist "
                f"(train it with `python -m training train-costate --theta {name} --out {root}`)"
            )
        net, meta = CostateNetwork.load(path, params)
        if net.theta is None or tuple(net.theta) != theta_pair(name):
            raise ValueError(f"{path} holds the network of θ = {net.theta}, not {name}")
        nets.append((name, net))
        metas.append(meta)
    return CostateModelSet(nets, metas)


CONDITIONED_FILE = "conditioned.pt"
"""File name of a θ-conditioned co-state network in a network directory (beside the per-pair ``<theta>.pt``)."""


_BLOCK = 16  # rows per matmul of a small batch: 16 x 128 x 128 is the largest product OpenBLAS keeps on one thread
_SMALL_ROWS = 1024  # above this, one matmul of all rows (its threads pay off)


class ConditionedCostateSet:
    """The θ-conditioned co-state network as the agents' ``CostateSet`` of any θ pairs, float64 numpy.

    Parameters
    ----------
    network : CostateNetwork
        A θ-conditioned network (``theta=None``).
    theta_pairs : sequence of θ pairs
        Any spellings :func:`~intersection_env.params.parse_theta_pair` accepts; the order of axis 0 of
        :meth:`costates` (default the paper's four).
    """

    def __init__(
        self, network: CostateNetwork, theta_pairs: Iterable[Any] = THETA_PAIRS, metadata: dict | None = None
    ) -> None:
        if not network.conditioned:
            raise ValueError(
                f"ConditionedCostateSet needs a θ-conditioned network (got the one of θ = {network.theta})"
            )
        self.theta_pairs, self.thetas = conditioned_pairs(theta_pairs)  # names, (P, 2)
        self.network = network
        self.params: GameParams = network.params
        self.metadata = dict(metadata or {})
        with torch.no_grad():  # float32, as trained: numpy's float32 tanh and matmul are 2-4x its float64 ones
            self.weights = [w.float().numpy()[None] for w in network.weights]
            self.biases = [b.float().numpy()[None] for b in network.biases]
            self.buffers = {k: v.float().numpy()[None] for k, v in network.named_buffers()}

    pools_pairs = True
    """Every θ pair's rows share one matmul: one state is not sent twice (:func:`~agents.policies.costate_table`)."""

    def __len__(self) -> int:
        return len(self.theta_pairs)

    def with_pairs(self, theta_pairs: Iterable[Any]) -> ConditionedCostateSet:
        """The same network for other θ pairs."""
        return ConditionedCostateSet(self.network, theta_pairs, self.metadata)

    def costates(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """(λ̂1[v1], λ̂2[v2]) under every θ pair: x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2)."""
        x, t = stacked_inputs(x, t, self.theta_pairs)
        p, n = t.shape
        rows = p * n
        theta = np.broadcast_to(self.thetas[:, None, :], (p, n, 2)).reshape(rows, 2).astype(np.float32)
        x, t = x.reshape(rows, 4).astype(np.float32), t.reshape(rows).astype(np.float32)
        # a decision's few rows as blocks of _BLOCK (one matmul each): OpenBLAS multiplies a block that small on one
        # thread, where a single matmul of them all would wake its threads (milliseconds on a busy machine)
        blocks = 1 if rows > _SMALL_ROWS else -(-rows // _BLOCK)
        size = -(-rows // blocks)
        pad = blocks * size - rows
        if pad:
            x, t, theta = (np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (x, t, theta))
        out = costate_forward(
            self.weights,
            self.biases,
            self.buffers,
            x.reshape(blocks, size, 4),
            t.reshape(blocks, size),
            CostateNumpyOps,
            self.params,
            theta=theta.reshape(blocks, size, 2),
        )
        return out.reshape(blocks * size, 2)[:rows].reshape(p, n, 2).astype(np.float64)


def load_conditioned_costate_model(
    path: str | os.PathLike | None = None,
    theta_pairs: Iterable[Any] = THETA_PAIRS,
    params: GameParams | None = DEFAULT_PARAMS,
    seed: int | None = None,
) -> ConditionedCostateSet:
    """The θ-conditioned co-state network at ``path`` (a file, or a directory holding :data:`CONDITIONED_FILE`) or
    the shipped one of ``seed`` (default seed 0; not both), as a set of ``theta_pairs``."""
    if seed is not None and path is not None:
        raise ValueError("give either path or seed to load_conditioned_costate_model, not both")
    target = Path(path) if path is not None else costate_model_dir(seed or 0)
    if target.is_dir():
        target = target / CONDITIONED_FILE
    if not target.is_file():
        raise FileNotFoundError(
            f"no θ-conditioned co-state network: {target} does not exist (train it with "
            f"`python -m training train-conditioned --out {target.parent}`)"
        )
    net, meta = CostateNetwork.load(target, params)
    if not net.conditioned:
        raise ValueError(f"{target} holds the co-state network of θ = {net.theta}, not a θ-conditioned one")
    return ConditionedCostateSet(net, theta_pairs, meta)
