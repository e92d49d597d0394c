"""On-disk format of the Nash data set (docs/nash.md, "data set"), shared by the generator and the trainer.

Layout of a data directory (default :func:`default_data_dir`, ``data/nash`` in the repository)::

    DIR/manifest.json                  constants, solver settings, one entry per finished case
    DIR/cases/<theta>/<split>_<k>.npz  one certified-or-not solution, resampled on a uniform grid

Each case file holds float32 arrays ``t`` (M,) [s], ``x`` (M, 4), ``costate`` (M, 2, 4)
(row i is λᵢ = ∇ₓVᵢ) and ``value`` (M, 2); its manifest entry records the file's ``sha256``
(manifests written before that have none; their files are checked by loading them). Files
and the manifest are written atomically (temporary file + ``os.replace``, mode 0666 minus
the umask), and a case file's bytes depend only on its arrays, so a run killed at any moment
leaves only complete cases behind and resumes to the same bytes. A directory made under
other game constants is refused; a damaged case file or manifest is a ``ValueError`` that
names the file.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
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
    "default_data_dir",
    "file_sha256",
    "initial_states",
    "jsonable",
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
CASE_ARRAYS = ("t", "x", "costate", "value")


def default_data_dir() -> Path:
    """The shipped data set's directory, ``data/nash`` in the repository (not the working directory).

    Anchored on this package's location like ``agents.value_net.MODEL_DIR``, so every command
    finds the same data set whatever directory it is started from.
    """
    return Path(__file__).resolve().parents[1] / "data" / "nash"


def jsonable(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by ``None``, for strict JSON.

    Recurses into dicts, lists and tuples (tuples become lists); numpy scalars become Python numbers.
    """
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def initial_states(split: str, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """The data set's meshes of initial states (docs/nash.md), shape (K, 4), d1-major order.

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


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically, with the mode a plain ``open(path, "w")`` would give."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), 0o666 & ~_umask())  # mkstemp creates 0600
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
    _atomic_write_bytes(Path(directory) / rel, _npz_bytes(arrays))
    return rel


def _npz_bytes(arrays: dict[str, NDArray]) -> bytes:
    """``np.savez_compressed`` into memory (numpy stamps members 1980-01-01: same arrays, same bytes)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def read_case(directory: str | os.PathLike, rel: str, sha256: str | None = None) -> dict[str, NDArray[np.float32]]:
    """Arrays of one case file (see :func:`write_case`), checked.

    Raises ``ValueError`` naming the file when it is missing, not a readable ``.npz``, lacks
    one of the arrays ``t``, ``x``, ``costate``, ``value``, has inconsistent shapes, or (when
    ``sha256`` is given) has other bytes than recorded.
    """
    path = Path(directory) / rel
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ValueError(f"case file {path} cannot be read ({err.strerror or err}); rerun generate") from None
    if sha256 is not None and hashlib.sha256(raw).hexdigest() != sha256:
        raise ValueError(f"case file {path} is damaged: its SHA-256 differs from the manifest's")
    try:
        with np.load(io.BytesIO(raw), allow_pickle=False) as data:
            arrays = {k: data[k] for k in CASE_ARRAYS}
    except KeyError as err:
        raise ValueError(f"case file {path} is damaged: it has no array {err}") from None
    except Exception as err:  # BadZipFile, truncated members, not an npz at all, ...
        raise ValueError(f"case file {path} is damaged: {type(err).__name__}: {err}") from None
    m = arrays["t"].shape[0] if arrays["t"].ndim == 1 else -1
    expected = {"t": (m,), "x": (m, 4), "costate": (m, 2, 4), "value": (m, 2)}
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            raise ValueError(f"case file {path} is damaged: {name} has shape {arrays[name].shape}, expected {shape}")
    return arrays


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
    """Write ``DIR/manifest.json`` atomically, as strict JSON (NaN/inf stored as null).

    When the file already holds exactly these bytes it is left alone (bytes, mode and time stamp).
    """
    text = json.dumps(jsonable(manifest), indent=1, sort_keys=True, allow_nan=False).encode()
    path = Path(directory) / "manifest.json"
    try:
        if path.read_bytes() == text:
            return
    except OSError:
        pass
    _atomic_write_bytes(path, text)


def load_manifest(directory: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS) -> dict[str, Any]:
    """Read and validate ``DIR/manifest.json``.

    Raises ``FileNotFoundError`` when there is none and ``ValueError`` (naming the file) when
    it is not JSON, not a manifest object with a ``cases`` mapping, of another format, or was
    made under game constants other than ``params`` (pass ``None`` to skip that check).
    """
    path = Path(directory) / "manifest.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"no data set at {directory}: {path} does not exist (run `python -m training generate`)"
        )
    try:
        manifest = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as err:  # JSONDecodeError is a ValueError
        raise ValueError(f"{path} is not valid JSON ({err}); delete the directory to regenerate it") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("cases"), dict):
        raise ValueError(
            f"{path} is not a manifest of format {FORMAT_NAME}: expected a JSON object with a 'cases' mapping "
            f"(got {'an object without one' if isinstance(manifest, dict) else type(manifest).__name__})"
        )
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
    Raises ``ValueError`` when no case matches or a case file is damaged (the message names it).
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
        arrays = read_case(directory, entry["file"], entry.get("sha256"))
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
