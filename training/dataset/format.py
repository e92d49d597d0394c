"""On-disk format of the Nash data set: its case files, its manifest and how they are read.

Layout of a data directory (default :func:`default_data_dir`, ``data/nash`` in the repository)::

    DIR/manifest.json                  constants, solver settings, one entry per finished case
    DIR/cases/<theta>/<split>_<k>.npz  one certified-or-not solution, resampled on a uniform grid
    DIR/starts/<theta>/<split>.npz     a stored start set (:mod:`training.dataset.starts`)

Splits: the built-in "train" and "test" meshes and the seeded random "wide" split
(:data:`BUILTIN_SPLITS`; their starts: :func:`training.dataset.starts.split_starts`); any other
name is a start set stored in the directory. A case may start at t0 = k·dt > 0: it is the
equilibrium of the remaining horizon T − t0 and its file stores the true times t0 … T.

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
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from intersection_env.params import DEFAULT_PARAMS, GameParams, theta_pair
from training.io import atomic_write, jsonable, npz_bytes

__all__ = [
    "BUILTIN_SPLITS",
    "DATA_KIND",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST",
    "MAX_MANIFEST_BYTES",
    "PROTECTED",
    "SHIPPED_DATA_PACKAGE",
    "SPLITS",
    "WORKING_DATA_DIR",
    "TrajectoryData",
    "case_id",
    "certified_pairs",
    "check_split_name",
    "check_theta",
    "default_data_dir",
    "file_sha256",
    "is_nash_data_dir",
    "is_split_name",
    "lattice_data_dir",
    "load_manifest",
    "load_split",
    "load_splits",
    "manifest_format",
    "new_manifest",
    "read_case",
    "shipped_data_root",
    "split_cases",
    "write_case",
    "write_manifest",
]

FORMAT_NAME = "intersection-nash-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
"""The manifest's file name in a data directory (a visited-state set's manifest has the same name)."""
DATA_KIND = "a Nash data set"
"""What a data directory holds, as :func:`training.io.claim_output_dir`'s messages say it."""
PROTECTED = (MANIFEST, "cases")
"""What writing a data set into a directory of another kind would replace: refused even with ``--force``."""
MAX_MANIFEST_BYTES = 1 << 30
"""A manifest larger than this (1 GiB; the shipped one of 2766 cases has 2 MB) is not read."""
SPLITS = ("train", "test")
"""The paper's meshes of initial states (t0 = 0, v = v0)."""
BUILTIN_SPLITS = (*SPLITS, "wide")
"""Splits defined in code; any other split name is a start set stored in the data directory."""
_SPLIT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
CASE_ARRAYS = ("t", "x", "costate", "value")
SHIPPED_DATA_PACKAGE = "intersection_data"
"""The package that carries the shipped data (the repository's ``data/``)."""
WORKING_DATA_DIR = "runs/nash"
"""Where ``generate`` writes a data set, and ``gradients`` and ``aggregate`` add to one, by default: under the
working directory, never the shipped data set."""


def shipped_data_root() -> Path:
    """The directory of the shipped data: the package ``intersection_data`` (``data/`` in the repository).

    Found with ``importlib.resources``, so every command reads the same data whatever directory it is
    started from, from a checkout, an editable install or a wheel. Nothing writes there by default.
    """
    try:
        root = resources.files(SHIPPED_DATA_PACKAGE)
    except ModuleNotFoundError:
        raise FileNotFoundError(
            f"the shipped data (package {SHIPPED_DATA_PACKAGE}) is not installed; reinstall the project "
            "(pip install -e . in a checkout)"
        ) from None
    return Path(str(root)).resolve()


def default_data_dir() -> Path:
    """The shipped Nash data set's directory (``nash`` in :func:`shipped_data_root`, ``data/nash`` in the
    repository): what the commands read by default."""
    return shipped_data_root() / "nash"


def lattice_data_dir() -> Path:
    """The repository's lattice data set (``lattice`` in :func:`shipped_data_root`): the 15 θ pairs θ1 <= θ2 of
    {1, …, 5}² and the held-out pairs' test split."""
    return shipped_data_root() / "lattice"


def certified_pairs(manifest: dict[str, Any], split: str) -> list[str]:
    """θ pairs with certified cases of ``split`` in a loaded ``manifest``, sorted by (θ1, θ2)."""
    names = {e["theta"] for e in manifest["cases"].values() if e.get("certified") and e.get("split") == split}
    return sorted(names, key=theta_pair)


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def is_split_name(split: object) -> bool:
    """Whether ``split`` is a valid split name: 1-64 letters, digits, ``_`` or ``-``, not "all"."""
    return isinstance(split, str) and _SPLIT_NAME.fullmatch(split) is not None and split != "all"


def check_split_name(split: str) -> str:
    """``split`` if it is a valid split name (letters, digits, ``_``, ``-``; not "all"), else ``ValueError``."""
    if not is_split_name(split):
        raise ValueError(
            f"bad split name {split!r}; accepted: {', '.join(BUILTIN_SPLITS)} or a start-set name "
            "(1-64 letters, digits, '_' or '-', starting with a letter or digit; not 'all')"
        )
    return split


def check_theta(theta: str) -> str:
    """``theta`` if it is a θ pair's name (:func:`~intersection_env.params.theta_pair`: ``"a_na"``, ``"2_3"``),
    else ``ValueError`` naming what is accepted."""
    theta_pair(theta)
    return theta


def manifest_format(path: str | os.PathLike) -> Any:
    """The ``format`` of the JSON manifest at ``path``; None when it is missing, larger than
    :data:`MAX_MANIFEST_BYTES`, not JSON, not an object or has no ``format``."""
    path = Path(path)
    try:
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            return None
        manifest = json.loads(path.read_bytes())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return manifest.get("format") if isinstance(manifest, dict) else None


def is_nash_data_dir(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds a Nash data set (the recogniser :func:`training.io.claim_output_dir` is given).

    True when it has a ``manifest.json`` that does not say it is of another format (a damaged one is this
    format's to report: :func:`load_manifest` refuses it naming the file), or when it has no manifest yet and
    holds nothing but stored start sets (``starts/<theta>/``, written before the first ``generate``; hidden
    files aside).
    """
    directory = Path(directory)
    if (directory / MANIFEST).exists():
        return manifest_format(directory / MANIFEST) in (None, FORMAT_NAME)
    names = {p.name for p in directory.iterdir() if not p.name.startswith(".")}
    if names != {"starts"} or not (directory / "starts").is_dir():
        return False
    return all(p.is_dir() and _is_theta_name(p.name) for p in (directory / "starts").iterdir())


def _is_theta_name(name: str) -> bool:
    try:
        theta_pair(name)
    except ValueError:
        return False
    return True


def case_id(theta: str, split: str, index: int) -> str:
    """Stable name of a case, e.g. ``a_na/train_007``."""
    check_theta(theta)
    return f"{theta}/{check_split_name(split)}_{index:03d}"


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
    atomic_write(Path(directory) / rel, npz_bytes(arrays))
    return rel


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
    path = Path(directory) / MANIFEST
    try:
        if path.read_bytes() == text:
            return
    except OSError:
        pass
    atomic_write(path, text)


def load_manifest(directory: str | os.PathLike, params: GameParams | None = DEFAULT_PARAMS) -> dict[str, Any]:
    """Read and validate ``DIR/manifest.json``.

    Raises ``FileNotFoundError`` when there is none and ``ValueError`` (naming the file) when
    it is not JSON, not a manifest object with a ``cases`` mapping, of another format, or was
    made under game constants other than ``params`` (pass ``None`` to skip that check).
    """
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(
            f"no data set at {directory}: {path} does not exist (run `python -m training generate`)"
        )
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise ValueError(f"{path} has {path.stat().st_size} bytes, more than a manifest's {MAX_MANIFEST_BYTES}")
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
    """All trajectory points of one θ pair and one or more splits, pooled over cases.

    Attributes: t (M,) [s] (true time: a case starting at t0 holds t0 … T); x (M, 4);
    costate (M, 2, 4); value (M, 2); case (M,) index into ``case_ids``; x0 (K, 4) start state
    of each case; certified (K,) bool; t0 (K,) start time of each case [s] (default zeros).
    """

    t: NDArray[np.float32]
    x: NDArray[np.float32]
    costate: NDArray[np.float32]
    value: NDArray[np.float32]
    case: NDArray[np.int64]
    case_ids: tuple[str, ...]
    x0: NDArray[np.float64]
    certified: NDArray[np.bool_]
    t0: NDArray[np.float64] | None = field(default=None)
    order: NDArray[np.int64] | None = field(default=None)
    """(K,) the order each case was solved for: 0 the game's selection (default), 1 / 2 "that car first"."""

    def __post_init__(self) -> None:
        if self.t0 is None:
            object.__setattr__(self, "t0", np.zeros(np.shape(self.x0)[0]))
        if self.order is None:
            object.__setattr__(self, "order", np.zeros(np.shape(self.x0)[0], dtype=np.int64))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def case_points(self, k: int) -> dict[str, NDArray[np.float64]]:
        """Points of case ``k`` in time order, as float64.

        Keys ``t`` (P,) [s], ``x`` (P, 4), ``costate`` (P, 2, 4), ``value`` (P, 2).
        """
        mask = self.case == k
        order = np.argsort(self.t[mask], kind="stable")
        return {name: getattr(self, name)[mask][order].astype(np.float64) for name in ("t", "x", "costate", "value")}


def split_cases(
    manifest: dict[str, Any], theta: str, split: str, certified_only: bool
) -> list[tuple[str, dict[str, Any]]]:
    """The (case id, manifest entry) pairs of θ pair ``theta`` and ``split`` in ``manifest``, in case-id order;
    only the certified ones with ``certified_only``."""
    return sorted(
        (cid, entry)
        for cid, entry in manifest["cases"].items()
        if entry["theta"] == theta and entry["split"] == split and (entry["certified"] or not certified_only)
    )


def load_splits(
    directory: str | os.PathLike,
    theta: str,
    splits: Iterable[str],
    params: GameParams = DEFAULT_PARAMS,
    certified_only: bool = True,
) -> TrajectoryData:
    """Pool the trajectory points of θ pair ``theta`` over ``splits`` (any split names), in that order.

    Within a split the cases are in case-id order; case indices run over all of them and every
    case id appears once (a split named twice is read once). Cases not certified as equilibria
    are left out unless ``certified_only=False``. Raises ``ValueError`` when a split has no
    matching case or a case file is damaged (the message names it).
    """
    check_theta(theta)
    splits = tuple(dict.fromkeys(check_split_name(s) for s in ([splits] if isinstance(splits, str) else splits)))
    if not splits:
        raise ValueError("load_splits needs at least one split name")
    manifest = load_manifest(directory, params)
    chosen: list[tuple[str, dict[str, Any]]] = []
    for split in splits:
        cases = split_cases(manifest, theta, split, certified_only)
        if not cases:
            raise ValueError(
                f"data set at {directory} has no {'certified ' if certified_only else ''}cases for "
                f"theta={theta}, split={split}"
            )
        chosen += cases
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
        t0=np.array([float(e.get("t0", 0.0)) for _, e in chosen], dtype=np.float64),
        order=np.array([int(e.get("order", 0)) for _, e in chosen], dtype=np.int64),
    )


def load_split(
    directory: str | os.PathLike,
    theta: str,
    split: str | Iterable[str] = "train",
    params: GameParams = DEFAULT_PARAMS,
    certified_only: bool = True,
) -> TrajectoryData:
    """Pool the trajectory points of θ pair ``theta`` and ``split`` (any split name, or several).

    One split: its cases in case-id order. Several: :func:`load_splits` over those of them that
    have matching cases, in sorted name order (train + test: the test cases, then the train cases).
    Cases not certified as equilibria are left out unless ``certified_only=False``.
    Raises ``ValueError`` when no case matches or a case file is damaged (the message names it).
    """
    check_theta(theta)
    splits = sorted({check_split_name(s) for s in ((split,) if isinstance(split, str) else split)})
    manifest = load_manifest(directory, params)
    present = [s for s in splits if split_cases(manifest, theta, s, certified_only)]
    if not present:
        raise ValueError(
            f"data set at {directory} has no {'certified ' if certified_only else ''}cases for "
            f"theta={theta}, split={'+'.join(splits)}"
        )
    return load_splits(directory, theta, present, params, certified_only)
