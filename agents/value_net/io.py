"""One θ pair's trained value network as a numpy-callable model, and its files (save, load, checksums).

Saved file ``<theta>.pt``: a dict of plain tensors plus a JSON metadata string (format version, θ pair, game
constants, architecture, normalisation, training config and metrics, SHA-256 of the weights), read with
``torch.load(..., weights_only=True)``; a sidecar ``<theta>.json`` holds the same metadata for humans and must
agree with it. Both are replaced atomically (:func:`agents.atomic.atomic_write`). A file made under other game
constants, a corrupted file, a sidecar that contradicts its model or a missing θ pair raise a ``ValueError`` /
``FileNotFoundError`` that names the file(s).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from agents.atomic import atomic_write
from agents.value_net.architecture import ArchConfig, Normalisation, ValueNetwork
from intersection_env.params import DEFAULT_PARAMS, GameParams, mirror_theta_pair, paper_theta_pair, theta_pair

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MODEL_DIR",
    "ValueModel",
    "load_value_model",
    "model_path",
    "read_model_file",
    "seed_model_dir",
    "shipped_seed_dir",
    "swap_twin",
    "weights_digest",
]

FORMAT_NAME = "intersection-value-net"
FORMAT_VERSION = 1
MODEL_DIR = Path(str(resources.files("agents") / "models")).resolve()
"""Directory of the shipped models (``agents/models``)."""


def weights_digest(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) of a state dict: every tensor's name and raw bytes, in sorted name order."""
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def model_path(theta: Any, directory: str | os.PathLike | None = None) -> Path:
    """Path of the saved model of θ pair ``theta`` (``<directory>/<name>.pt``; default the shipped ones).

    ``theta``: any spelling :func:`~intersection_env.params.parse_theta_pair` accepts ("a_na", ("a", "na"), (1, 5)).
    """
    name = paper_theta_pair(theta)[0]
    return Path(MODEL_DIR if directory is None else directory) / f"{name}.pt"


def read_model_file(path: Path, what: str, format_name: str, format_version: int) -> dict[str, Any]:
    """The dict a model file of this project holds, read with ``torch.load(weights_only=True)``: a file that would
    run code, a damaged archive, another format or another version is a ``ValueError`` naming ``path`` and
    ``what`` (e.g. "value network"), a missing file a ``FileNotFoundError``."""
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message advises weights_only=False, i.e. running arbitrary code from the file: never pass it on
        raise ValueError(
            f"{path} is not a valid model file of this project (damaged, or it holds objects other than tensors "
            "and plain data; not loaded)"
        ) from exc
    except Exception as exc:  # torch raises several types for damaged archives
        raise ValueError(f"{what} file {path} is corrupted or not a model file of this project") from exc
    if not isinstance(blob, dict) or blob.get("format") != format_name:
        raise ValueError(f"{path} is not a {format_name} file")
    if blob.get("format_version") != format_version:
        raise ValueError(
            f"{path} has format version {blob.get('format_version')!r}; this code reads version {format_version}"
        )
    return blob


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

        Each is replaced atomically, so a crash never leaves a half-written model behind.
        """
        path = Path(path)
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
            "weights_sha256": weights_digest(state),
        }
        blob = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "metadata": json.dumps(meta), "state": state}
        atomic_write(path, lambda fh: torch.save(blob, fh))
        atomic_write(path.with_suffix(".json"), (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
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
        blob = read_model_file(path, "value network", FORMAT_NAME, FORMAT_VERSION)
        try:
            meta = json.loads(blob["metadata"])
            state = blob["state"]
            theta_name = meta["theta_pair"]
            stored_params = GameParams.from_dict(meta["game_params"])
            norm = Normalisation.from_dict(meta["normalisation"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"value network file {path} is corrupted: metadata unreadable ({exc!r})") from exc
        try:
            arch = ArchConfig.from_dict(meta["arch"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"value network file {path} is corrupted: metadata unreadable ({exc!r})") from exc
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None
        if not isinstance(state, dict) or weights_digest(state) != meta.get("weights_sha256"):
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
    theta = paper_theta_pair(theta)[0]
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


def seed_model_dir(seed: int) -> Path:
    """Directory of the shipped network set of training seed ``seed``: ``agents/models`` for the default set
    (seed 0), ``agents/models/seed<k>`` for the others. Raises ``FileNotFoundError`` naming it when absent."""
    return shipped_seed_dir(MODEL_DIR, seed, "value networks")


def shipped_seed_dir(root: Path, seed: int, what: str) -> Path:
    """``root`` for seed 0, ``root/seed<k>`` for seed k, of a shipped set of ``what``; a seed that is not a
    non-negative integer is a ``ValueError``, a missing directory a ``FileNotFoundError`` listing the shipped ones."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer (got {seed!r})")
    directory = root if seed == 0 else root / f"seed{int(seed)}"
    if not directory.is_dir():
        shipped = sorted(p.name for p in root.glob("seed*") if p.is_dir())
        raise FileNotFoundError(
            f"no shipped {what} of seed {seed}: {directory} does not exist "
            f"(shipped: seed 0 in {root}{''.join(', ' + n for n in shipped)})"
        )
    return directory
