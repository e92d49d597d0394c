"""Where the Nash data set's cases start: the built-in splits' starts and the start sets stored beside the cases.

- "train" / "test": the paper's meshes of initial states at t0 = 0, v = v0 (:func:`initial_states`);
- "wide": seeded random starts per θ pair with start times t0 = k·dt in [0, 1.5] s (:func:`wide_starts`);
- any other name: a start set stored in the data directory as ``DIR/starts/<theta>/<split>.npz``
  (:func:`write_starts`): x0 (N, 4), t0 (N,) and optionally the order each start is solved for.

:func:`split_starts` gives a split's starts whatever its kind; :func:`other_order_starts` derives, from the
solved cases of a split, the starts to solve with the other car first near the "who goes first" switch.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.game import symmetric_tie
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, theta_pair
from training.dataset.format import (
    BUILTIN_SPLITS,
    SPLITS,
    check_split_name,
    check_theta,
    default_data_dir,
    is_split_name,
    load_manifest,
    split_cases,
)
from training.io import atomic_write, npz_bytes

__all__ = [
    "ORDERS",
    "OTHER_ORDER_SUFFIX",
    "WIDE_BOX",
    "WIDE_COUNT",
    "WIDE_SEED",
    "initial_states",
    "other_order_starts",
    "split_starts",
    "split_starts_ordered",
    "start_step",
    "stored_start_sets",
    "theta_stream_key",
    "wide_starts",
    "write_starts",
]

ORDERS = (0, 1, 2)
"""Orders a start can be solved for: 0 the game's selection (the largest certified V1 + V2), 1 / 2 only
equilibria in which that car reaches the zone first."""
OTHER_ORDER_SUFFIX = "_other"
"""Name of a split's other-order start set: ``<split>_other`` (:func:`other_order_starts`)."""


def initial_states(split: str, params: GameParams = DEFAULT_PARAMS) -> NDArray[np.float64]:
    """The data set's meshes of initial states, shape (K, 4) [m, m/s], d1-major order.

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
"""Seed of the wide split (one stream per θ pair: ``SeedSequence(WIDE_SEED, spawn_key=theta_stream_key(θ))``).

Differs from the visited-state test set's seed (1212, ``training.dataset.visited_states.DEFAULT_SEED``) and from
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
"""The wide split's domain, chosen to cover the states the evaluation's
rollouts reach at t <= 1.5 s before either car has left the zone (measured: v in [12.25, 27.35] m/s,
d_i in [15 + 14.8 t, 20 + 22.0 t] ∩ [15, zone exit], |d1 − d2| <= 8.2 m)."""


def theta_stream_key(theta: str) -> tuple[int, ...]:
    """Spawn key of θ pair ``theta``'s random streams: (its index in ``THETA_PAIRS``,) for the paper's pairs,
    (4, 1000·θ1, 1000·θ2) for every other pair (distinct from each other and from the paper's)."""
    if theta in THETA_PAIRS:
        return (THETA_PAIRS.index(theta),)
    theta1, theta2 = theta_pair(check_theta(theta))
    return (len(THETA_PAIRS), round(theta1 * 1000), round(theta2 * 1000))


def wide_starts(
    theta: str, params: GameParams = DEFAULT_PARAMS, n: int = WIDE_COUNT, seed: int = WIDE_SEED
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The wide split's starts of θ pair ``theta``: x0 (n, 4) [m, m/s] and t0 (n,) [s], seeded.

    t0 = k·dt with k uniform on {0, …, round(t0_max/dt)}; v1, v2 ~ U[v_low, v_high]; d1, d2 uniform
    on [d0_low + slow·t0, min(d0_high + fast·t0, zone exit)] (:data:`WIDE_BOX`); draws with
    |d1 − d2| > max_separation are rejected. Each θ pair has its own stream.
    """
    box = WIDE_BOX
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=theta_stream_key(theta)))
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
    check_theta(theta)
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
    cases = [e for _, e in split_cases(load_manifest(directory, params), theta, check_split_name(split), True)]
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
    check_theta(theta)
    if not folder.is_dir():
        return []
    return sorted(p.stem for p in folder.glob("*.npz") if is_split_name(p.stem))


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
    check_theta(theta)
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
            "store a start set with training.dataset.starts.write_starts)"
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
