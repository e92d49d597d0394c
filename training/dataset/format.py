"""On-disk format of the Nash data set (docs/nash.md, "data set"), shared by the generator and the trainer.

Layout of a data directory (default :func:`default_data_dir`, ``data/nash`` in the repository)::

    DIR/manifest.json                  constants, solver settings, one entry per finished case
    DIR/cases/<theta>/<split>_<k>.npz  one certified-or-not solution, resampled on a uniform grid
    DIR/starts/<theta>/<split>.npz     a stored start set: x0 (N, 4) and t0 (N,) of split <split>

Splits: the built-in "train" and "test" meshes and the seeded random "wide" split
(:data:`BUILTIN_SPLITS`, :func:`split_starts`); any other name is a start set stored in the
directory (:func:`write_starts`). A case may start at t0 = k·dt > 0: it is the equilibrium of
the remaining horizon T − t0 and its file stores the true times t0 … T.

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
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.game import symmetric_tie
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.io import atomic_write, jsonable, npz_bytes

__all__ = [
    "BUILTIN_SPLITS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "SHIPPED_DATA_PACKAGE",
    "SPLITS",
    "WIDE_BOX",
    "WIDE_COUNT",
    "WIDE_SEED",
    "WORKING_DATA_DIR",
    "TrajectoryData",
    "case_id",
    "check_split_name",
    "default_data_dir",
    "file_sha256",
    "initial_states",
    "load_manifest",
    "load_split",
    "load_splits",
    "new_manifest",
    "other_order_starts",
    "read_case",
    "shipped_data_root",
    "split_starts",
    "split_starts_ordered",
    "start_step",
    "stored_start_sets",
    "wide_starts",
    "write_case",
    "write_manifest",
    "write_starts",
]

FORMAT_NAME = "intersection-nash-dataset"
FORMAT_VERSION = 1
SPLITS = ("train", "test")
"""The paper's meshes of initial states (t0 = 0, v = v0)."""
BUILTIN_SPLITS = (*SPLITS, "wide")
"""Splits defined in code; any other split name is a start set stored in the data directory."""
ORDERS = (0, 1, 2)
"""Orders a start can be solved for: 0 the game's selection (the largest certified V1 + V2), 1 / 2 only
equilibria in which that car reaches the zone first."""
OTHER_ORDER_SUFFIX = "_other"
"""Name of a split's other-order start set: ``<split>_other`` (:func:`other_order_starts`)."""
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


WIDE_SEED = 3131
"""Seed of the wide split (one stream per θ pair: ``SeedSequence(WIDE_SEED, spawn_key=(θ index,))``).

Differs from the visited-state test set's seed (1212, ``training.dataset.visited.DEFAULT_SEED``) and from
training's seed 0, so the wide split shares no random stream with either."""
WIDE_COUNT = 200
"""Starts per θ pair in the wide split."""
WIDE_BOX: dict[str, float] = {
    "t0_max": 1.5,  # [s] start times t0 = k·dt in [0, t0_max]
    "v_low": 12.0,  # [m/s] speeds v1, v2 ~ U[v_low, v_high]
    "v_high": 28.0,
    "slow": 12.0,  # [m/s] d_i >= d0_low + slow·t0: no car is slower than this from its start
    "fast": 23.0,  # [m/s] d_i <= d0_high + fast·t0 (and <= the zone exit)
    "max_separation": 9.0,  # [m] |d1 − d2|
}
"""The wide split's domain (docs/nash.md, "the wide split"), chosen to cover the states the evaluation's
rollouts reach at t <= 1.5 s before either car has left the zone (measured: v in [12.25, 27.35] m/s,
d_i in [15 + 14.8 t, 20 + 22.0 t] ∩ [15, zone exit], |d1 − d2| <= 8.2 m)."""


def check_split_name(split: str) -> str:
    """``split`` if it is a valid split name (letters, digits, ``_``, ``-``; not "all"), else ``ValueError``."""
    if not isinstance(split, str) or not _SPLIT_NAME.fullmatch(split) or split == "all":
        raise ValueError(
            f"bad split name {split!r}; accepted: {', '.join(BUILTIN_SPLITS)} or a start-set name "
            "(1-64 letters, digits, '_' or '-', starting with a letter or digit; not 'all')"
        )
    return split


def _theta_index(theta: str) -> int:
    if theta not in THETA_PAIRS:
        raise ValueError(f"unknown theta pair {theta!r}; accepted: {', '.join(THETA_PAIRS)}")
    return THETA_PAIRS.index(theta)


def wide_starts(
    theta: str, params: GameParams = DEFAULT_PARAMS, n: int = WIDE_COUNT, seed: int = WIDE_SEED
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The wide split's starts of θ pair ``theta``: x0 (n, 4) [m, m/s] and t0 (n,) [s], seeded.

    t0 = k·dt with k uniform on {0, …, round(t0_max/dt)}; v1, v2 ~ U[v_low, v_high]; d1, d2 uniform
    on [d0_low + slow·t0, min(d0_high + fast·t0, zone exit)] (:data:`WIDE_BOX`); draws with
    |d1 − d2| > max_separation are rejected. Each θ pair has its own stream.
    """
    box = WIDE_BOX
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_theta_index(theta),)))
    k_max = round(box["t0_max"] / params.dt + 1e-9)
    xs, ts = [], []
    while sum(len(t) for t in ts) < n:
        k = rng.integers(0, k_max + 1, size=n)
        t0 = k * params.dt
        lo = params.d0_low + box["slow"] * t0
        hi = np.minimum(params.d0_high + box["fast"] * t0, params.zone_exit)
        d = lo[:, None] + (hi - lo)[:, None] * rng.random((n, 2))
        v = rng.uniform(box["v_low"], box["v_high"], size=(n, 2))
        ok = np.abs(d[:, 0] - d[:, 1]) <= box["max_separation"]
        xs.append(np.column_stack([d[:, 0], v[:, 0], d[:, 1], v[:, 1]])[ok])
        ts.append(np.round(k[ok] * params.dt, 12))
    return np.concatenate(xs)[:n], np.concatenate(ts)[:n]


def start_step(t0: float, params: GameParams = DEFAULT_PARAMS) -> int:
    """k with t0 = k·dt, 0 <= k < T/dt; ``ValueError`` when t0 is not such a decision time."""
    k = round(float(t0) / params.dt)
    if not (math.isfinite(float(t0)) and abs(k * params.dt - float(t0)) <= 1e-9 and 0 <= k < params.n_steps):
        raise ValueError(f"start time t0={t0!r} must be k·dt (dt={params.dt} s) with 0 <= t0 < T={params.horizon} s")
    return k


def _starts_path(directory: str | os.PathLike, theta: str, split: str) -> Path:
    _theta_index(theta)
    return Path(directory) / "starts" / theta / f"{check_split_name(split)}.npz"


def write_starts(
    directory: str | os.PathLike,
    theta: str,
    split: str,
    x0: ArrayLike,
    t0: ArrayLike,
    params: GameParams = DEFAULT_PARAMS,
    first: ArrayLike | None = None,
) -> Path:
    """Store start set ``split`` of θ pair ``theta``: x0 (N, 4) [m, m/s], t0 (N,) [s]; returns its file.

    ``first`` (N,) in {0, 1, 2}: the order each start is solved for (1 / 2: only equilibria in which
    that car reaches the zone first, :func:`intersection_env.nash.solve_nash`'s ``first``; 0: the game's
    selection, the default for every start). Written atomically to ``DIR/starts/<theta>/<split>.npz``.
    Writing the same contents again is a no-op; different contents for an existing start set are a
    ``ValueError`` naming the file (its cases may already be solved: a start set never changes).
    Built-in split names are refused.
    """
    if check_split_name(split) in BUILTIN_SPLITS:
        raise ValueError(f"split {split!r} is built in; a stored start set needs another name")
    x0 = np.array(x0, dtype=np.float64)
    t0 = np.array(t0, dtype=np.float64).reshape(-1)
    if x0.ndim != 2 or x0.shape[1] != 4 or x0.shape[0] == 0 or t0.shape != (x0.shape[0],):
        raise ValueError(f"start set {split!r}: x0 must be (N, 4) and t0 (N,) with N >= 1 (got {x0.shape}, {t0.shape})")
    if not np.all(np.isfinite(x0)):
        raise ValueError(f"start set {split!r}: x0 has non-finite entries")
    for t in t0:
        start_step(t, params)
    arrays = {"x0": x0, "t0": t0}
    if first is not None:
        order = np.asarray(first).reshape(-1)
        if order.shape != t0.shape or not np.isin(order, ORDERS).all():
            raise ValueError(f"start set {split!r}: first must be (N,) = {t0.shape} with entries in {ORDERS}")
        if order.any():  # all zeros: the same file as without orders
            arrays["first"] = order.astype(np.int64)
    path = _starts_path(directory, theta, split)
    data = npz_bytes(arrays)
    if path.exists():
        if path.read_bytes() == data:
            return path
        raise ValueError(
            f"start set file {path} exists with other starts; a start set never changes "
            "(its cases may be solved already): pick another split name"
        )
    atomic_write(path, data)
    return path


def other_order_starts(
    directory: str | os.PathLike,
    theta: str,
    split: str = "train",
    radius: float = 1.0,
    params: GameParams = DEFAULT_PARAMS,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Starts of the other order near the "who goes first" switch: x0 (N, 4), t0 (N,), first (N,).

    For every certified case of ``split`` in the data set at ``directory`` that has a certified case of the
    same split and start time with the other car first within ``radius`` (Euclidean, in the state's units
    [m, m/s]), its x0 and t0 with ``first`` = the other car. Solved, these are the equilibria the game does
    not select there (a smaller V1 + V2), which let a network with one head per order fit each head on
    both sides of the switch. Symmetric ties (θ1 = θ2, x0 its own mirror image) are left out: their other
    order is their mirror image. N may be 0.
    """
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite number > 0 [m, m/s] (got {radius!r})")
    cases = [e for _, e in _split_cases(load_manifest(directory, params), theta, check_split_name(split), True)]
    cases = [e for e in cases if int(e.get("order", 0)) == 0 and e.get("first") in (1, 2)]
    if not cases:
        raise ValueError(f"data set at {directory} has no certified cases of theta={theta}, split={split}")
    x0 = np.array([e["x0"] for e in cases], dtype=np.float64)
    t0 = np.array([float(e.get("t0", 0.0)) for e in cases])
    first = np.array([int(e["first"]) for e in cases])
    dist = np.linalg.norm(x0[:, None, :] - x0[None, :, :], axis=-1)
    near = ((dist <= radius) & (first[:, None] != first[None, :]) & (t0[:, None] == t0[None, :])).any(axis=1)
    near &= ~np.asarray(symmetric_tie(x0, theta_pair(theta)), dtype=bool)
    return x0[near], t0[near], (3 - first[near]).astype(np.int64)


def stored_start_sets(directory: str | os.PathLike, theta: str) -> list[str]:
    """Names of the start sets stored in ``directory`` for θ pair ``theta`` (sorted)."""
    folder = Path(directory) / "starts" / theta
    _theta_index(theta)
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.npz") if _SPLIT_NAME.fullmatch(p.stem) and p.stem != "all")


def split_starts(
    split: str, theta: str, params: GameParams = DEFAULT_PARAMS, directory: str | os.PathLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Starts of ``split`` for θ pair ``theta``: x0 (N, 4) [m, m/s] and t0 (N,) [s].

    "train" / "test": the meshes (:func:`initial_states`, t0 = 0); "wide": :func:`wide_starts`;
    any other name: the start set stored in ``directory`` (default :func:`default_data_dir`).
    ``ValueError`` naming the file when that start set does not exist or is damaged.
    """
    x0, t0, _ = split_starts_ordered(split, theta, params, directory)
    return x0, t0


def split_starts_ordered(
    split: str, theta: str, params: GameParams = DEFAULT_PARAMS, directory: str | os.PathLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """:func:`split_starts` and the order each start is solved for, (N,) in {0, 1, 2} (0: the game's selection;
    see :func:`write_starts`)."""
    check_split_name(split)
    _theta_index(theta)
    if split in SPLITS:
        x0 = initial_states(split, params)
        return x0, np.zeros(x0.shape[0]), np.zeros(x0.shape[0], dtype=np.int64)
    if split == "wide":
        x0, t0 = wide_starts(theta, params)
        return x0, t0, np.zeros(x0.shape[0], dtype=np.int64)
    path = _starts_path(default_data_dir() if directory is None else directory, theta, split)
    if not path.is_file():
        raise ValueError(
            f"split {split!r} has no starts for theta={theta}: {path} does not exist "
            f"(built-in splits: {', '.join(BUILTIN_SPLITS)}; "
            "store a start set with training.dataset.format.write_starts)"
        )
    try:
        with np.load(path, allow_pickle=False) as data:
            x0, t0 = np.asarray(data["x0"], dtype=np.float64), np.asarray(data["t0"], dtype=np.float64)
            first = np.asarray(data["first"], dtype=np.int64) if "first" in data else np.zeros(len(t0), np.int64)
    except Exception as err:
        raise ValueError(f"start set file {path} is damaged: {type(err).__name__}: {err}") from None
    if x0.ndim != 2 or x0.shape[1] != 4 or t0.shape != (x0.shape[0],) or first.shape != t0.shape:
        raise ValueError(f"start set file {path} is damaged: x0 {x0.shape}, t0 {t0.shape}, first {first.shape}")
    return x0, t0, first


def case_id(theta: str, split: str, index: int) -> str:
    """Stable name of a case, e.g. ``a_na/train_007``."""
    _theta_index(theta)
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
    path = Path(directory) / "manifest.json"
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


def _split_cases(
    manifest: dict[str, Any], theta: str, split: str, certified_only: bool
) -> list[tuple[str, dict[str, Any]]]:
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
    _theta_index(theta)
    splits = tuple(dict.fromkeys(check_split_name(s) for s in ([splits] if isinstance(splits, str) else splits)))
    if not splits:
        raise ValueError("load_splits needs at least one split name")
    manifest = load_manifest(directory, params)
    chosen: list[tuple[str, dict[str, Any]]] = []
    for split in splits:
        cases = _split_cases(manifest, theta, split, certified_only)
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
    _theta_index(theta)
    splits = sorted({check_split_name(s) for s in ((split,) if isinstance(split, str) else split)})
    manifest = load_manifest(directory, params)
    present = [s for s in splits if _split_cases(manifest, theta, s, certified_only)]
    if not present:
        raise ValueError(
            f"data set at {directory} has no {'certified ' if certified_only else ''}cases for "
            f"theta={theta}, split={'+'.join(splits)}"
        )
    return load_splits(directory, theta, present, params, certified_only)
