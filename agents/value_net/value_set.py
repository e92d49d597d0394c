"""The value networks of several θ pairs evaluated in one batched float64 numpy call (the agents' ``ValueSet``)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from agents.value_net.architecture import ArchConfig, NumpyOps, stacked_forward, stacked_inputs
from agents.value_net.io import ValueModel, load_value_model, seed_model_dir
from intersection_env.game import SWAP
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams

__all__ = ["MERGED_ROWS", "ModelStack", "ValueModelSet", "load_value_models"]

MERGED_ROWS = 64
"""From 2 to this many states per θ pair, mirror and plain models run as one stack (the plain ones also at the
swapped states, unread): one forward pass instead of two, which is what a decision costs (call overhead, not
arithmetic); one state alone would take another BLAS kernel. Each model's values are those of its own stack,
bit for bit."""


class ModelStack(NamedTuple):
    """Models of one kind (``mirror`` or not) stacked for :func:`~agents.value_net.architecture.stacked_forward`."""

    index: NDArray[np.int64]
    """Their positions in the set (axis 0 of :meth:`ValueModelSet.values`), (P_k,)."""
    arch: ArchConfig
    """Their shared architecture (``swapped`` off: a twin's states are swapped by the set)."""
    weights: list[NDArray[np.float64]]
    """Per layer, (P_k, E, fan_in, fan_out)."""
    biases: list[NDArray[np.float64]]
    """Per layer, (P_k, E, 1, fan_out)."""
    buffers: dict[str, NDArray[np.float64]]
    """Every constant tensor with a leading P_k axis."""


class ValueModelSet:
    """Value networks of several θ pairs evaluated in one batched call (implements ``ValueSet``).

    All models must share one architecture up to ``mirror`` (swap-symmetric models, whose MLP also runs at the
    swapped states, form a second stack) and ``swapped`` (a twin's rows are swapped in and out); the weights of
    each stack are stacked once into arrays of shape (P, E, fan_in, fan_out) (:attr:`stacks`), so :meth:`values`
    runs one matmul per layer and stack for every θ pair.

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
        stacks = []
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
            stacks.append(ModelStack(np.array(idx), replace(self.arch, mirror=flag), w, b, buf))
        self.stacks: tuple[ModelStack, ...] = tuple(stacks)
        """The models stacked by kind, numpy float64 (what :meth:`values` evaluates)."""
        self._merged: tuple[ModelStack, NDArray[np.bool_]] | None = None
        if len(stacks) > 1:  # every model in one stack, the mirror ones marked: one forward pass for few states
            order = np.argsort(np.concatenate([st.index for st in stacks]))
            merged = ModelStack(
                np.arange(len(models)),
                replace(self.arch, mirror=True),
                [np.concatenate([st.weights[k] for st in stacks])[order] for k in range(len(stacks[0].weights))],
                [np.concatenate([st.biases[k] for st in stacks])[order] for k in range(len(stacks[0].biases))],
                {k: np.concatenate([st.buffers[k] for st in stacks])[order] for k in stacks[0].buffers},
            )
            self._merged = (merged, np.array([m.arch.mirror for m in models]))

    def __getitem__(self, name: str) -> ValueModel:
        """The single model of θ pair ``name``."""
        try:
            return self.models[name]
        except KeyError:
            raise KeyError(f"theta pair {name!r} is not in this set; it holds {', '.join(self.theta_pairs)}") from None

    def __len__(self) -> int:
        return len(self.theta_pairs)

    def __iter__(self) -> Iterator[str]:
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
        x, t = stacked_inputs(x, t, self.theta_pairs)
        swapped = self._swapped.any()
        if swapped:
            x = np.where(self._swapped[:, None, None], x[..., list(SWAP)], x)
        if len(self.stacks) == 1:
            s = self.stacks[0]
            out = stacked_forward(s.weights, s.biases, s.buffers, x, t, s.arch, NumpyOps, self.params)
        elif self._merged is not None and 2 <= x.shape[1] <= MERGED_ROWS:
            s, mask = self._merged
            out = stacked_forward(s.weights, s.biases, s.buffers, x, t, s.arch, NumpyOps, self.params, mirror_mask=mask)
        else:
            out = np.empty((*x.shape[:2], 2))
            for s in self.stacks:
                i = s.index
                out[i] = stacked_forward(s.weights, s.biases, s.buffers, x[i], t[i], s.arch, NumpyOps, self.params)
        if swapped:
            out = np.where(self._swapped[:, None, None], out[..., ::-1], out)
        return out


def load_value_models(
    names: Iterable[str] = THETA_PAIRS,
    directory: str | os.PathLike | None = None,
    params: GameParams | None = DEFAULT_PARAMS,
    seed: int | None = None,
) -> ValueModelSet:
    """The value networks of θ pairs ``names`` (default all four) as one :class:`ValueModelSet`.

    From ``directory``, or the shipped set of training seed ``seed`` (:func:`~agents.value_net.io.seed_model_dir`;
    ``None`` and 0: the default set in ``agents/models``); not both.
    """
    if seed is not None:
        if directory is not None:
            raise ValueError("give either directory or seed to load_value_models, not both")
        directory = seed_model_dir(seed)
    return ValueModelSet([load_value_model(name, directory, params) for name in names])
