"""On-disk format of the Nash data set (SPEC §4), shared by the generator and the trainer.

Layout of a data directory::

    DIR/manifest.json                  constants, solver settings, one entry per finished case
    DIR/cases/<theta>/<split>_<k>.npz  one certified-or-not solution, resampled on a uniform grid

Each case file holds float32 arrays ``t`` (M,) [s], ``x`` (M, 4), ``costate`` (M, 2, 4)
(row i is λᵢ = ∇ₓVᵢ) and ``value`` (M, 2). Files and the manifest are written atomically
(temporary file + ``os.replace``), so a run killed at any moment leaves only complete
cases behind and can resume. A directory made under other game constants is refused.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SPLITS",
    "TrajectoryData",
    "case_id",
    "initial_states",
    "load_manifest",
    "load_split",
    "new_manifest",
    "read_case",
    "write_case",
    "write_manifest",
]

FORMAT_NAME = "intersection-nash-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "test")


def initial_states(split: str, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """SPEC §4 meshes of initial states, shape (K, 4), d1-major order.

    train: d1 ∈ {15.1, 15.6, …, 20.1} × d2 ∈ {15.0, 15.5, …, 20.0} (121);
    test: d1, d2 ∈ {15, 16, …, 20} (36); v1 = v2 = ``params.v0``.
    """
    if split == "train":
        d1 = 15.1 + 0.5 * np.arange(11)
        d2 = 15.0 + 0.5 * np.arange(11)
    elif split == "test":
        d1 = d2 = 15.0 + np.arange(6.0)
    else:
        raise ValueError(f"unknown split {split!r}; accepted: {', '.join(SPLITS)}")
    g1, g2 = np.meshgrid(d1, d2, indexing="ij")
    v = np.full(g1.size, params.v0)
    return np.column_stack([g1.ravel(), v, g2.ravel(), v])


def case_id(theta: str, split: str, index: int) -> str:
    """Stable name of a case, e.g. ``a_na/train_007``."""
    if theta not in THETA_PAIRS:
        raise ValueError(f"unknown theta pair {theta!r}; accepted: {', '.join(THETA_PAIRS)}")
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; accepted: {', '.join(SPLITS)}")
    return f"{theta}/{split}_{index:03d}"


def _atomic_write_bytes(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_case(
    directory: str | os.PathLike,
    cid: str,
    t: NDArray,
    x: NDArray,
    costate: NDArray,
    value: NDArray,
) -> str:
    """Write one case's arrays atomically; returns the path relative to ``directory``.

    Shapes: t (M,), x (M, 4), costate (M, 2, 4), value (M, 2); stored as float32.
    """
    t = np.asarray(t, dtype=np.float32)
    arrays = {
        "t": t,
        "x": np.asarray(x, dtype=np.float32),
        "costate": np.asarray(costate, dtype=np.float32),
        "value": np.asarray(value, dtype=np.float32),
    }
    m = t.shape[0]
    expected = {"t": (m,), "x": (m, 4), "costate": (m, 2, 4), "value": (m, 2)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise ValueError(f"case {cid}: {name} must have shape {shape} (got {arrays[name].shape})")
        if not np.all(np.isfinite(arrays[name])):
            raise ValueError(f"case {cid}: {name} has non-finite entries")
    rel = f"cases/{cid}.npz"
    _atomic_write_bytes(Path(directory) / rel, lambda fh: np.savez_compressed(fh, **arrays))
    return rel


def read_case(directory: str | os.PathLike, rel: str) -> dict[str, NDArray[np.float32]]:
    """Arrays of one case file (see :func:`write_case`)."""
    with np.load(Path(directory) / rel) as data:
        return {k: data[k] for k in ("t", "x", "costate", "value")}


def new_manifest(params: GameParams, solver: dict[str, Any], software_version: str) -> dict[str, Any]:
    """An empty manifest for a data set made under ``params`` with ``solver`` settings."""
    return {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "game_params": params.to_dict(),
        "solver": dict(solver),
        "software_version": software_version,
        "cases": {},
    }


def write_manifest(directory: str | os.PathLike, manifest: dict[str, Any]) -> None:
    """Write ``DIR/manifest.json`` atomically."""
    text = json.dumps(manifest, indent=1, sort_keys=True).encode()
    _atomic_write_bytes(Path(directory) / "manifest.json", lambda fh: fh.write(text))


def load_manifest(directory: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS) -> dict[str, Any]:
    """Read and validate ``DIR/manifest.json``.

    Raises ``FileNotFoundError`` when there is none and ``ValueError`` when it is of another
    format or was made under game constants other than ``params`` (pass ``None`` to skip
    that check).
    """
    path = Path(directory) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"no data set at {directory}: {path} does not exist (run `python -m training generate`)"
        )
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT_NAME or manifest.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path} is not a {FORMAT_NAME} v{FORMAT_VERSION} manifest "
            f"(got format={manifest.get('format')!r}, version={manifest.get('format_version')!r})"
        )
    if params is not None:
        diff = params.game_mismatch(manifest.get("game_params", {}))
        if diff:
            detail = ", ".join(f"{k}: ours {a} vs data {b}" for k, (a, b) in diff.items())
            raise ValueError(f"data set at {directory} was made under other game constants ({detail}); refusing to mix")
    return manifest


@dataclass(frozen=True)
class TrajectoryData:
    """All trajectory points of one θ pair and split, pooled over cases.

    Attributes: t (M,) [s]; x (M, 4); costate (M, 2, 4); value (M, 2); case (M,) index into
    ``case_ids``; x0 (K, 4) initial state of each case; certified (K,) bool.
    """

    t: NDArray[np.float32]
    x: NDArray[np.float32]
    costate: NDArray[np.float32]
    value: NDArray[np.float32]
    case: NDArray[np.int64]
    case_ids: tuple[str, ...]
    x0: NDArray[np.float64]
    certified: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def case_points(self, k: int) -> dict[str, NDArray[np.float64]]:
        """Points of case ``k`` in time order, as float64.

        Keys ``t`` (P,) [s], ``x`` (P, 4), ``costate`` (P, 2, 4), ``value`` (P, 2).
        """
        mask = self.case == k
        order = np.argsort(self.t[mask], kind="stable")
        return {name: getattr(self, name)[mask][order].astype(np.float64) for name in ("t", "x", "costate", "value")}


def load_split(
    directory: str | os.PathLike,
    theta: str,
    split: str | Iterable[str] = "train",
    params: GameParams = DEFAULT_PARAMS,
    certified_only: bool = True,
) -> TrajectoryData:
    """Pool the trajectory points of θ pair ``theta`` and ``split`` ("train", "test" or both).

    Cases not certified as equilibria are left out unless ``certified_only=False``.
    Raises ``ValueError`` when no case matches.
    """
    if theta not in THETA_PAIRS:
        raise ValueError(f"unknown theta pair {theta!r}; accepted: {', '.join(THETA_PAIRS)}")
    splits = (split,) if isinstance(split, str) else tuple(split)
    for s in splits:
        if s not in SPLITS:
            raise ValueError(f"unknown split {s!r}; accepted: {', '.join(SPLITS)}")
    manifest = load_manifest(directory, params)
    chosen = sorted(
        (cid, entry)
        for cid, entry in manifest["cases"].items()
        if entry["theta"] == theta and entry["split"] in splits and (entry["certified"] or not certified_only)
    )
    if not chosen:
        raise ValueError(
            f"data set at {directory} has no {'certified ' if certified_only else ''}cases for "
            f"theta={theta}, split={'+'.join(splits)}"
        )
    parts: dict[str, list[NDArray]] = {"t": [], "x": [], "costate": [], "value": [], "case": []}
    for k, (_, entry) in enumerate(chosen):
        arrays = read_case(directory, entry["file"])
        for name in ("t", "x", "costate", "value"):
            parts[name].append(arrays[name])
        parts["case"].append(np.full(arrays["t"].shape[0], k, dtype=np.int64))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return TrajectoryData(
        t=cat["t"],
        x=cat["x"],
        costate=cat["costate"],
        value=cat["value"],
        case=cat["case"],
        case_ids=tuple(cid for cid, _ in chosen),
        x0=np.array([e["x0"] for _, e in chosen], dtype=np.float64),
        certified=np.array([bool(e["certified"]) for _, e in chosen]),
    )
