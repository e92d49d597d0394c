"""``aggregate``: training data where the agents look (dataset aggregation, rounds of roll out → solve → retrain).

The value networks are fitted to equilibrium trajectories, but every decision and belief update
queries them at the states the cars' own play reaches. Each round of ``python -m training
aggregate`` closes that gap the way DAgger does for imitation:

1. roll out the evaluation's interaction space (every prior, true θ*, empathy pair and complete
   information; :func:`training.dataset.visited.query_states`) with the current networks (round 1: the
   ``--models`` given, default the shipped ones; round r: those of round r − 1);
2. draw ``n_states`` of the distinct states at t = k·dt in (0, t_max] before either car has left
   the zone, leaving out every state of the visited-state test set (``--visited``: it stays a
   test set), and store them as the start set ``agg<r>`` of all four θ pairs (the cars query
   every θ pair, not only the true one): :func:`training.dataset.starts.write_starts`;
3. solve certified equilibria from them with the remaining horizon (time shift
   V(x, t; T) = V(x, 0; T − t)): :func:`training.dataset.generate.run_generate`, local or Ray
   backend; uncertified solves are recorded and never trained on;
4. retrain the four networks on ``base_splits`` plus ``agg1 … agg<r>`` into ``out/round<r>/``;
5. report the visited-state accuracy of the round's networks
   (:func:`training.dataset.visited.visited_accuracy`) and append it to ``out/aggregate.json``.

Every stage is resumable: a round's start set is reused when it exists (so a killed run never
redraws it), solved cases are kept by the generator, and a round's trained models are kept.
The final networks are those of the last round (``out/round<K>``); ship them by copying.

Everything the run reads is checked before the first rollout (:func:`check_inputs`): the data set,
its base splits, the visited-state set, the round-1 networks, the Ray address, the training
settings. ``--out`` and ``--data`` are claimed (a directory holding anything else is refused
without ``--force``) and locked for the whole run: one writer each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS, GameParams, mirror_theta_pair
from training.cli import add_config_arguments, config_from_args, option, positive_float, positive_int
from training.dataset.format import (
    DATA_KIND,
    PROTECTED,
    WORKING_DATA_DIR,
    is_nash_data_dir,
    load_manifest,
    manifest_format,
    split_cases,
)
from training.errors import CLIError
from training.io import atomic_write_json, claim_output_dir, write_lock
from training.pool import BACKENDS, run_pool

__all__ = [
    "RUN_KIND",
    "AggregateConfig",
    "check_inputs",
    "draw_round_states",
    "is_aggregate_run",
    "register",
    "run_aggregate",
]

DEFAULT_OUT = "runs/aggregate"
"""Default output directory (relative to the current directory; never the package's models)."""
DEFAULT_SEED = 7
"""Root seed of the rounds' draws; differs from the visited-state test set's 1212 and training's 0."""
LOG_FILE = "aggregate.json"
MAX_LOG_BYTES = 64 << 20
"""An aggregation log larger than this (64 MiB; a round adds about 2 kB) is not read."""
RUN_KIND = "an aggregation run"
"""What ``--out`` holds, as :func:`training.io.claim_output_dir`'s messages say it."""
_ROUND_DIR = re.compile(r"round[0-9]+")
TRAIN_DEFAULTS: dict[str, Any] = {"recipe": "aggregate"}
"""Training settings of every round: the ``aggregate`` recipe of :data:`training.value_nets.config.RECIPES`. The
shipped networks were then retrained on all rounds with its ``shipped`` recipe."""


def _default_visited() -> str:
    from training.dataset.visited_store import shipped_visited_dir

    return str(shipped_visited_dir())


@dataclass(frozen=True)
class AggregateConfig:
    """One aggregation run (saved in ``out/aggregate.json``)."""

    rounds: int = option(2, "rounds of roll out -> solve -> retrain", type=positive_int)
    n_states: int = option(
        150, "visited states drawn per round; each is solved for all four θ pairs", type=positive_int
    )
    t_max: float = option(1.5, "latest query time [s] of a drawn state", type=positive_float)
    seed: int = option(DEFAULT_SEED, "root seed; round r draws with SeedSequence([seed, r])")
    data: str = option(
        WORKING_DATA_DIR,
        "Nash data directory: the start sets agg<r> and their cases are added to it (never the shipped data set by "
        "default: copy that one there to aggregate on it)",
    )
    out: str = option(
        DEFAULT_OUT, "where each round's networks go (out/round<r>/<theta>.pt) and the log aggregate.json"
    )
    models: str | None = option(None, "networks of round 1's rollouts", shown="the shipped agents/models")
    visited: str | None = option(
        default_factory=_default_visited,
        help="visited-state test set: its states are never drawn, and each round is measured on it",
        shown="the shipped data/visited",
    )
    """None (from Python only): no test set, so nothing is left out and nothing measured."""
    base_splits: tuple[str, ...] = option(
        ("train",),
        "splits every round trains on besides its aggregated ones agg1 ... agg<r> (e.g. train wide)",
        metavar="SPLIT",
    )
    workers: int = option(
        2,
        "solver processes (local) or CPUs (a local Ray instance), and networks trained at once",
        type=positive_int,
    )
    backend: str = option("local", "where the solves run: local worker processes or Ray tasks", choices=BACKENDS)
    address: str | None = option(
        None, "a running Ray cluster's address, with --backend ray", metavar="ADDR", shown="a local Ray instance"
    )
    train: dict[str, Any] = field(default_factory=lambda: dict(TRAIN_DEFAULTS))
    """Fields of :class:`training.value_nets.config.TrainConfig` on top of :data:`TRAIN_DEFAULTS` (e.g. ``max_minutes``,
    ``seed``)."""

    def __post_init__(self) -> None:
        for name in ("rounds", "n_states", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"AggregateConfig.{name} must be an integer >= 1 (got {value!r})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"AggregateConfig.seed must be a non-negative integer (got {self.seed!r})")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"AggregateConfig.backend must be 'local' or 'ray' (got {self.backend!r})")
        if not (isinstance(self.t_max, (int, float)) and math.isfinite(self.t_max) and self.t_max > 0):
            raise ValueError(f"AggregateConfig.t_max must be a finite time > 0 s (got {self.t_max!r})")
        from training.value_nets.config import TrainConfig

        known = set(TrainConfig.__dataclass_fields__) - {"theta", "data", "out", "splits"}
        unknown = sorted(set(self.train) - known)
        if unknown:
            raise ValueError(
                f"AggregateConfig.train has unknown TrainConfig field(s) {unknown}; accepted: {sorted(known)}"
            )
        minutes = self.train.get("max_minutes", 1.0)
        if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and minutes > 0):
            raise ValueError(f"AggregateConfig.train max_minutes must be a finite number > 0 (got {minutes!r})")
        seed = self.train.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"AggregateConfig.train seed must be a non-negative integer (got {seed!r})")
        for theta in THETA_PAIRS:  # every round's TrainConfig, checked now rather than after the solves
            train = dict(self.train)
            if train.get("swap_twin") and mirror_theta_pair(theta) == theta:
                train["swap_twin"] = False  # as round_trainings sets it
            try:
                TrainConfig(theta=theta, data=self.data, out=self.out, splits=(*self.base_splits, "agg1"), **train)
            except (TypeError, ValueError) as err:
                raise ValueError(f"AggregateConfig.train is not a training setting of {theta}: {err}") from None


def split_name(round_index: int) -> str:
    """Name of round r's start set: ``agg<r>``."""
    return f"agg{round_index}"


def _round_seed(seed: int, round_index: int) -> int:
    return int(np.random.SeedSequence([seed, round_index]).generate_state(1)[0])


def _visited_states(directory: str | Path) -> NDArray[np.float64]:
    """(N, 5) rows (k, d1, v1, d2, v2) of the visited-state test set in ``directory`` (empty if absent)."""
    from training.dataset.visited import load_visited

    rows = []
    for theta in THETA_PAIRS:
        if (Path(directory) / f"{theta}.npz").is_file():
            d = load_visited(directory, theta)
            rows.append(np.column_stack([np.rint(d["t"] / DEFAULT_PARAMS.dt), d["x"]]))
    return np.unique(np.concatenate(rows), axis=0) if rows else np.empty((0, 5))


def draw_round_states(
    value_set: Any,
    n_states: int,
    seed: int,
    t_max: float = 1.5,
    exclude: NDArray[np.float64] | None = None,
    params: GameParams = DEFAULT_PARAMS,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """States the agents reach with ``value_set``: (x (n, 4), t0 (n,)) drawn without replacement.

    The candidates are :func:`training.dataset.visited.query_states`' (distinct rollout states at t = k·dt
    in (0, t_max] before a car left the zone, in the seed's random order); rows of ``exclude``
    (N, 5) = (k, d1, v1, d2, v2) are left out, and the first ``n_states`` of the rest are taken.
    """
    from training.dataset.visited import VisitedConfig, query_states

    everything = VisitedConfig(n_states=10**9, n_x0=0, n_q=0, seed=seed, t_max=t_max)
    q = query_states(everything, value_set, params)
    rows = np.column_stack([q.k, q.x])
    keep = np.ones(len(rows), dtype=bool)
    if exclude is not None and len(exclude):
        keep = ~(np.abs(rows[:, None, :] - exclude[None, :, :]) <= 1e-12).all(axis=-1).any(axis=-1)
    rows = rows[keep][:n_states]
    return rows[:, 1:].copy(), rows[:, 0] * params.dt


def is_aggregate_run(directory: str | os.PathLike) -> bool:
    """Whether ``directory`` holds an aggregation run (the recogniser :func:`training.io.claim_output_dir` is given):
    its ``aggregate.json`` is a log with a ``rounds`` table, or it has none yet and holds only ``round<r>/``
    directories (a run stopped during its first round)."""
    directory = Path(directory)
    if (directory / LOG_FILE).exists():
        try:
            return isinstance(_load_log(directory).get("rounds"), dict)
        except (OSError, ValueError):
            return False
    names = [p for p in directory.iterdir() if not p.name.startswith(".")]
    return bool(names) and all(p.is_dir() and _ROUND_DIR.fullmatch(p.name) for p in names)


def _load_log(out: Path) -> dict[str, Any]:
    path = out / LOG_FILE
    if not path.is_file():
        return {"rounds": {}}
    if path.stat().st_size > MAX_LOG_BYTES:
        raise ValueError(f"{path} has {path.stat().st_size} bytes, more than an aggregation log's {MAX_LOG_BYTES}")
    try:
        log = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); move it away to start a new log") from None
    if not isinstance(log, dict) or not isinstance(log.get("rounds"), dict):
        raise ValueError(f"{path} is not an aggregation log (no 'rounds' table)")
    return log


def _save_log(out: Path, log: dict[str, Any]) -> None:
    atomic_write_json(out / LOG_FILE, log)


def check_inputs(config: AggregateConfig, params: GameParams = DEFAULT_PARAMS, force: bool = False) -> None:
    """Refuse, before anything is rolled out, solved or written, what ``run_aggregate(config)`` could not use.

    Each ``ValueError`` / ``OSError`` names the flag: ``--out`` and ``--data`` holding something else than an
    aggregation run and a Nash data set (unless ``force``, which never replaces another kind's files);
    ``--data`` missing while ``--base-splits`` are to be read from it (a missing ``--data`` is a new data set
    only when ``base_splits`` is empty: then nothing is read from it before the first round writes it, so it
    cannot be a typo that silently changes what is trained on); a base split without certified cases of
    every θ pair there; ``--visited`` not a visited-state set; ``--models`` without a network of every θ
    pair; ``--address`` without ``--backend ray`` or where no Ray cluster answers.
    """
    from agents.value_net import load_value_models, model_path
    from training.dataset.visited_store import FORMAT_NAME as VISITED_FORMAT
    from training.pool import check_ray_address, import_ray

    rounds = tuple(f"round{r}" for r in range(1, config.rounds + 1))
    claim_output_dir(config.out, RUN_KIND, is_aggregate_run, force=force, flag="--out", protect=(LOG_FILE, *rounds))
    claim_output_dir(config.data, DATA_KIND, is_nash_data_dir, force=force, flag="--data", protect=PROTECTED)
    # a damaged manifest, or one of other game constants, is refused now, not after the first round's rollouts
    manifest = load_manifest(config.data, params) if (Path(config.data) / "manifest.json").is_file() else None
    if config.base_splits:
        if manifest is None:
            raise FileNotFoundError(
                f"--data {config.data} holds no Nash data set (no manifest.json), so --base-splits "
                f"{' '.join(config.base_splits)} cannot be read from it; give the data set's directory"
            )
        for split in config.base_splits:
            missing = [th for th in THETA_PAIRS if not split_cases(manifest, th, split, True)]
            if missing:
                names = sorted({e["split"] for e in manifest["cases"].values()})
                have = [s for s in names if all(split_cases(manifest, th, s, True) for th in THETA_PAIRS)]
                raise ValueError(
                    f"--base-splits {split}: the data set at {config.data} has no certified case of "
                    f"{', '.join(missing)} in it; accepted (certified cases of every θ pair): "
                    f"{', '.join(have) or 'none'}"
                )
    if config.visited is not None and manifest_format(Path(config.visited) / "manifest.json") != VISITED_FORMAT:
        what = "a manifest.json of another kind" if (Path(config.visited) / "manifest.json").exists() else "none"
        raise FileNotFoundError(
            f"--visited {config.visited} holds no finished visited-state set (its manifest: {what}); give the "
            "directory of one, or build it with `python -m training visited --out DIR`"
        )
    if config.models is not None:
        absent = [th for th in THETA_PAIRS if not model_path(th, config.models).is_file()]
        if absent:
            raise FileNotFoundError(
                f"--models {config.models} has no network of {', '.join(absent)} "
                f"(expected {', '.join(th + '.pt' for th in absent)} there)"
            )
        try:
            load_value_models(directory=config.models, params=params)
        except (OSError, ValueError, RuntimeError) as err:
            raise ValueError(f"--models {config.models}: {err}") from None
    if config.address is not None and config.backend != "ray":
        raise ValueError("--address is a Ray cluster's address: pass it with --backend ray")
    if config.backend == "ray":
        import_ray()
        if config.address is not None:
            check_ray_address(config.address)


def run_aggregate(
    config: AggregateConfig, params: GameParams = DEFAULT_PARAMS, progress: bool = True, force: bool = False
) -> dict:
    """Run (or resume) ``config.rounds`` rounds; returns the log (also written to ``out/aggregate.json``).

    Everything is checked first (:func:`check_inputs`; ``force``: write into foreign directories); ``out``
    and ``data`` are then locked against a second writer for the whole run.
    """
    check_inputs(config, params, force)
    out = Path(config.out)
    with write_lock(out, "aggregate"), write_lock(config.data, "aggregate"):
        return _run_locked(config, out, params, progress)


def _run_locked(config: AggregateConfig, out: Path, params: GameParams, progress: bool) -> dict:
    """The rounds of :func:`run_aggregate`, run with ``out`` and the data set locked."""
    from agents.value_net import load_value_models
    from training.dataset.generate import run_generate
    from training.dataset.starts import split_starts, write_starts
    from training.dataset.visited import visited_accuracy

    log = _load_log(out)
    log["config"] = asdict(config)
    exclude = _visited_states(config.visited) if config.visited is not None else np.empty((0, 5))
    for r in range(1, config.rounds + 1):
        entry = log["rounds"].setdefault(str(r), {})
        split = split_name(r)
        round_dir = out / f"round{r}"
        t_round = time.perf_counter()
        # 1-2: the start set (reused when a killed run already drew it)
        try:
            x, t0 = split_starts(split, THETA_PAIRS[0], params, directory=config.data)
        except (ValueError, FileNotFoundError):
            previous = config.models if r == 1 else str(out / f"round{r - 1}")
            value_set = load_value_models(directory=previous) if previous else load_value_models()
            x, t0 = draw_round_states(value_set, config.n_states, _round_seed(config.seed, r), config.t_max, exclude)
            for theta in THETA_PAIRS:
                write_starts(config.data, theta, split, x, t0)
        entry["states"] = len(x)
        # 3: certified equilibria from them (resumes: solved cases are kept)
        t_gen = time.perf_counter()
        manifest = run_generate(
            config.data,
            list(THETA_PAIRS),
            split,
            workers=config.workers,
            params=params,
            progress=progress,
            backend=config.backend,
            address=config.address,
        )
        cases = [c for c in manifest["cases"].values() if c.get("split") == split]
        entry["cases"] = len(cases)
        entry["certified"] = int(sum(bool(c["certified"]) for c in cases))
        entry.setdefault("generate_seconds", time.perf_counter() - t_gen)
        # 4: retrain on the base splits and every aggregated one so far
        splits = (*config.base_splits, *(split_name(k) for k in range(1, r + 1)))
        if config.train.get("value_gradient"):  # the gradient targets of the new round's cases (and any missing)
            from training.dataset.gradients import build_gradients

            build_gradients(config.data, THETA_PAIRS, splits, config.workers, params, progress)
        todo = round_trainings(config, round_dir, splits)
        entry.setdefault("train_seconds", {}).update(train_networks(todo, config.workers, params, progress))
        entry["splits"] = list(splits)
        # 5: where the agents look
        if config.visited is not None:
            entry["visited"] = visited_accuracy(load_value_models(directory=round_dir), config.visited)
        entry["seconds"] = entry.get("seconds", 0.0) + (time.perf_counter() - t_round)
        _save_log(out, log)
        if progress:
            _print_round(r, entry)
    return log


def round_trainings(config: AggregateConfig, round_dir: Path, splits: tuple[str, ...]) -> list[Any]:
    """The :class:`~training.value_nets.config.TrainConfig` of every network a round still has to train.

    With ``swap_twin`` in ``config.train`` the run of the first pair of each mirror pair (a_na) also writes the
    other (na_a) as its swap twin, so that one is not trained; a twin missing beside its trained network (a run
    stopped between the two files) is written from it; a_a and na_na train without the flag.
    """
    from agents.value_net import load_value_model, model_path, swap_twin
    from training.value_nets.config import TrainConfig

    todo: list[Any] = []
    for theta in THETA_PAIRS:
        if model_path(theta, round_dir).is_file():
            continue
        train = {**TRAIN_DEFAULTS, **config.train}
        mirror = mirror_theta_pair(theta)
        if train.get("swap_twin"):
            if mirror == theta:
                train["swap_twin"] = False
            elif any(c.theta == mirror for c in todo):
                continue  # that run writes this pair as its twin
            elif model_path(mirror, round_dir).is_file():
                swap_twin(load_value_model(mirror, directory=round_dir, params=None)).save(model_path(theta, round_dir))
                continue
        todo.append(TrainConfig(theta=theta, data=config.data, out=str(round_dir), splits=splits, **train))
    return todo


def _train_one(args: tuple[Any, GameParams, bool]) -> tuple[str, float]:
    from training.value_nets.fit import run_train

    config, params, progress = args
    return config.theta, float(run_train(config, params, progress=progress).metrics["train_seconds"])


def train_networks(configs: list[Any], workers: int, params: GameParams, progress: bool) -> dict[str, float]:
    """Train every :class:`~training.value_nets.config.TrainConfig` in ``configs``, ``workers`` at a time (one torch
    thread each, as the trainer sets); returns the training seconds by θ pair. Each run is seeded on its own,
    so ``workers`` changes nothing but the wall time (unless a run stops on its time budget, which depends on
    how fast the machine is)."""
    seconds: dict[str, float] = {}
    parallel = workers > 1 and len(configs) > 1
    tasks = [(c, params, progress and not parallel) for c in configs]
    run_pool(_train_one, tasks, min(workers, len(configs)), seconds.__setitem__)
    return seconds


def _print_round(r: int, entry: dict[str, Any]) -> None:
    print(f"round {r}: {entry['states']} states, {entry['certified']}/{entry['cases']} cases certified")
    acc = entry.get("visited")
    if not acc:
        return
    print("theta   visited V rel MAE  co-state  V>V_free  Q agree  x0 V rel MAE")
    for theta, m in acc.items():
        print(
            f"{theta:6s}  {m['visited_value_rel_mae']:16.2%}  {m['visited_costate_rel_err']:8.2%}"
            f"  {m['visited_free_value_violations']:8.1%}  {m['visited_q_agreement']:7.1%}"
            f"  {m['x0_value_rel_mae']:11.2%}"
        )


# ----------------------------------------------------------------------------------- CLI
def _cmd_aggregate(args: argparse.Namespace) -> int:
    train: dict[str, Any] = dict(TRAIN_DEFAULTS)
    if args.max_minutes is not None:
        train["max_minutes"] = args.max_minutes
    if args.train_seed is not None:
        if args.train_seed < 0:
            raise CLIError(f"--train-seed must be a non-negative integer (got {args.train_seed})")
        train["seed"] = args.train_seed
    if args.value_gradient:
        train["value_gradient"] = True
    config = config_from_args(AggregateConfig, args, train=train)
    run_aggregate(config, progress=not args.no_progress, force=args.force)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``aggregate``."""
    p = subparsers.add_parser(
        "aggregate",
        help="rounds of roll out -> solve at visited states -> retrain (training data where the agents look)",
        description=__doc__.splitlines()[0],
    )
    add_config_arguments(p, AggregateConfig)
    p.add_argument(
        "--max-minutes",
        type=positive_float,
        default=None,
        help="training budget per network [min] (default: the aggregate recipe's)",
    )
    p.add_argument("--train-seed", type=int, default=None, help="training seed (default: TrainConfig's)")
    p.add_argument(
        "--value-gradient",
        action="store_true",
        help="fit the networks' gradients to the value gradients ∇ₓV (computed for each round's cases), not λ",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="write into a non-empty --out or --data that holds something else (never replacing its "
        "aggregate.json, round directories, manifest.json or cases/)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_aggregate)
