"""The θ-conditioned value network V̂(x, t; θ1, θ2): one network for every θ pair, as the agents' ``ValueSet``.

The per-pair architecture (:class:`~agents.value_net.architecture.ValueNetwork`, two branch heads, bounded by
V_free) with each point's (θ1, θ2) as two more inputs and its zone entries per point (``ValueNetwork(None, …)``).
Its file ``conditioned.pt`` (beside the per-pair ``<theta>.pt``; the shipped ones are ``agents/models`` for seed 0
and ``agents/models/seed<k>``) holds plain tensors and a JSON metadata string, read with
``torch.load(weights_only=True)``, with a sidecar ``conditioned.json`` that must agree with it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from agents.atomic import atomic_write
from agents.value_net.architecture import (
    ArchConfig,
    Normalisation,
    NumpyOps,
    ValueNetwork,
    stacked_forward,
    stacked_inputs,
)
from agents.value_net.io import (
    FORMAT_NAME,
    FORMAT_VERSION,
    _check_sidecar,
    read_model_file,
    seed_model_dir,
    weights_digest,
)
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, parse_theta_pair

__all__ = [
    "CONDITIONED_VALUE_FILE",
    "ConditionedValueSet",
    "conditioned_pairs",
    "load_conditioned_value_model",
    "load_conditioned_value_network",
    "save_conditioned_value_network",
]

BLOCK_ROWS = 16
"""Rows per matmul of :meth:`ConditionedValueSet.values`."""
CONDITIONED_VALUE_FILE = "conditioned.pt"
"""File name of a θ-conditioned value network in a model directory (beside the per-pair ``<theta>.pt``)."""


def conditioned_pairs(theta_pairs: Any) -> tuple[tuple[str, ...], NDArray[np.float64]]:
    """(names, θ values (P, 2)) of the θ pairs a conditioned network is asked for (any spellings
    :func:`~intersection_env.params.parse_theta_pair` accepts); ``ValueError`` unless distinct and at least one."""
    parsed = [parse_theta_pair(p) for p in theta_pairs]
    names = tuple(n for n, _ in parsed)
    if not names or len(set(names)) != len(names):
        raise ValueError(f"theta_pairs must be distinct and at least one (got {list(names)})")
    return names, np.array([p for _, p in parsed], dtype=np.float64)


def save_conditioned_value_network(
    network: ValueNetwork, path: str | os.PathLike, metadata: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write ``path`` (.pt) and its sidecar ``.json`` atomically; returns the metadata written."""
    if not network.conditioned:
        raise ValueError(f"not a θ-conditioned value network (it is the one of θ = {network.theta})")
    path = Path(path)
    state = {k: v.detach().cpu().clone() for k, v in network.state_dict().items()}
    meta = {
        **(metadata or {}),
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "theta_pair": None,
        "theta": None,
        "conditioned": True,
        "game_params": network.params.to_dict(),
        "arch": network.arch.to_dict(),
        "normalisation": network.norm.to_dict(),
        "weights_sha256": weights_digest(state),
    }
    blob = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": json.dumps(meta), "state": state}
    atomic_write(path, lambda fh: torch.save(blob, fh))
    atomic_write(path.with_suffix(".json"), (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    return meta


def load_conditioned_value_network(
    path: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS
) -> tuple[ValueNetwork, dict[str, Any]]:
    """(network, metadata) of a file written by :func:`save_conditioned_value_network`: ``ValueError`` for a damaged
    file, a per-pair network or one trained under game constants other than ``params`` (``None``: accept any)."""
    path = Path(path)
    blob = read_model_file(path, "value network", FORMAT_NAME, FORMAT_VERSION)
    try:
        meta = json.loads(blob["metadata"])
        state = blob["state"]
        stored = GameParams.from_dict(meta["game_params"])
        norm = Normalisation.from_dict(meta["normalisation"])
        arch = ArchConfig.from_dict(meta["arch"])
        conditioned = bool(meta.get("conditioned", False))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"value network file {path} is corrupted: metadata unreadable ({exc!r})") from None
    if not conditioned:
        pair = meta.get("theta_pair")
        raise ValueError(f"{path} holds the value network of θ pair {pair!r}, not a θ-conditioned one")
    if not isinstance(state, dict) or weights_digest(state) != meta.get("weights_sha256"):
        raise ValueError(f"value network file {path} is corrupted: weights do not match their SHA-256 checksum")
    _check_sidecar(path, meta)
    if params is not None and params.game_mismatch(stored):
        raise ValueError(
            f"value network {path} was trained under other game constants {params.game_mismatch(stored)} "
            "(ours, file's); retrain it with `python -m training train-conditioned-value`"
        )
    network = ValueNetwork(None, stored, arch, norm)
    try:
        network.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"value network file {path} is corrupted: tensors do not fit its architecture") from exc
    return network.eval(), meta


class ConditionedValueSet:
    """The θ-conditioned value network as the agents' ``ValueSet`` of any θ pairs (float64 numpy, like
    :class:`~agents.value_net.value_set.ValueModelSet`: a state's value does not depend on the rest of the batch).

    Parameters
    ----------
    network : ValueNetwork
        A θ-conditioned network (``theta=None``).
    theta_pairs : iterable of θ pairs
        Any spellings :func:`~intersection_env.params.parse_theta_pair` accepts; the order of axis 0 of
        :meth:`values` (default the paper's four).
    """

    def __init__(
        self, network: ValueNetwork, theta_pairs: Iterable[Any] = THETA_PAIRS, metadata: dict | None = None
    ) -> None:
        if not network.conditioned:
            raise ValueError(f"ConditionedValueSet needs a θ-conditioned network (got the one of θ = {network.theta})")
        self.theta_pairs, self.thetas = conditioned_pairs(theta_pairs)  # names, (P, 2)
        self.network = network
        self.params: GameParams = network.params
        self.arch = network.arch
        self.metadata = dict(metadata or {})
        with torch.no_grad():
            self.weights = [w.double().numpy()[None] for w in network.weights]
            self.biases = [b.double().numpy()[None] for b in network.biases]
            self.buffers = {k: v.double().numpy()[None] for k, v in network.named_buffers()}

    def __len__(self) -> int:
        return len(self.theta_pairs)

    def with_pairs(self, theta_pairs: Iterable[Any]) -> ConditionedValueSet:
        """The same network for other θ pairs."""
        return ConditionedValueSet(self.network, theta_pairs, self.metadata)

    def values(self, x: ArrayLike, t: ArrayLike) -> NDArray[np.float64]:
        """(V̂1, V̂2) under every θ pair: x (P, N, 4) [m, m/s], t (P, N) [s] -> (P, N, 2), axis 0 the set's pairs.

        Every θ pair's rows run through the one network in blocks of :data:`BLOCK_ROWS` (the last one padded): each
        row meets the same matrix kernel whatever the batch, and a decision's few hundred rows stay on the calling
        thread (one matmul of them all woke BLAS's threads: 16 ms a 10-type decision on 2 busy cores).
        """
        x, t = stacked_inputs(x, t, self.theta_pairs)
        p, n = t.shape
        rows = p * n
        blocks = -(-rows // BLOCK_ROWS)
        pad = blocks * BLOCK_ROWS - rows
        theta = np.broadcast_to(self.thetas[:, None, :], (p, n, 2)).reshape(rows, 2)
        xs, ts = x.reshape(rows, 4), t.reshape(rows)
        if pad:
            xs, ts, theta = (np.concatenate([a, np.repeat(a[-1:], pad, axis=0)]) for a in (xs, ts, theta))
        out = stacked_forward(
            self.weights,
            self.biases,
            self.buffers,
            xs.reshape(blocks, BLOCK_ROWS, 4),
            ts.reshape(blocks, BLOCK_ROWS),
            self.arch,
            NumpyOps,
            self.params,
            theta=theta.reshape(blocks, BLOCK_ROWS, 2),
        )
        return out.reshape(blocks * BLOCK_ROWS, 2)[:rows].reshape(p, n, 2)


def load_conditioned_value_model(
    path: str | os.PathLike | None = None,
    theta_pairs: Iterable[Any] = THETA_PAIRS,
    params: GameParams | None = DEFAULT_PARAMS,
    seed: int | None = None,
) -> ConditionedValueSet:
    """The θ-conditioned value network at ``path`` (a file, or a directory holding :data:`CONDITIONED_VALUE_FILE`)
    or the shipped one of ``seed`` (default seed 0; not both), as a set of ``theta_pairs``."""
    if seed is not None and path is not None:
        raise ValueError("give either path or seed to load_conditioned_value_model, not both")
    target = Path(path) if path is not None else seed_model_dir(seed or 0)
    if target.is_dir():
        target = target / CONDITIONED_VALUE_FILE
    if not target.is_file():
        raise FileNotFoundError(
            f"no θ-conditioned value network: {target} does not exist (train it with "
            f"`python -m training train-conditioned-value --out {target.parent}`)"
        )
    net, meta = load_conditioned_value_network(target, params)
    return ConditionedValueSet(net, theta_pairs, meta)
