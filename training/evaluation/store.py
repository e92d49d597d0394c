"""What a run of the harness leaves behind: the one output-directory writer, and the evaluation's episode files.

:class:`OutputDir` is how ``evaluate`` and ``study`` write their directory. Before any work it refuses a path
that is a file and a non-empty directory whose ``config.json`` the same command did not write (unless
``force``; then nothing there is ever removed); on entry it takes the directory's writer lock
(:func:`training.io.write_lock`: one writer per directory, an unwritable directory refused at once) and holds
it for the run. The files are written atomically; the first write is preceded by a provisional
``config.json`` (``"complete": false``) that lists every file this run or the previous one may leave, so a run
killed at any moment leaves a directory the next run recognises and cleans. ``config.json`` is written last
with the list of the run's files, and the previous run's files this run did not write again are removed.

:class:`EvalResult` is the evaluation's result; ``save`` / ``load`` write and read its files:

- ``episodes.csv``: one row per episode (:data:`CSV_COLUMNS`);
- ``trajectories.npz``: per step states, actions, beliefs, estimates, rewards; per episode values, collision,
  closest approach, correct-estimate fractions;
- ``summary.json``: hypotheses, paired comparisons, per-setting means, timings (strict JSON);
- ``config.json``: the :class:`training.evaluation.config.EvalConfig`, the game constants and the file list;
- ``report.md`` and the PNG pictures when plots are on.

``EvalResult.load(out)`` rebuilds a result from its directory, so pictures and report can be redrawn without
re-running the sweep.
"""

from __future__ import annotations

import csv
import io
import json
import platform
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from agents.rollout import RolloutBatch
from intersection_env.params import THETA_PAIRS, GameParams
from training.evaluation.config import EvalConfig, build_scenarios
from training.io import atomic_write, atomic_write_text, claim_output_dir, strict_json, write_lock

__all__ = [
    "CONFIG_FILE",
    "CSV_COLUMNS",
    "EVALUATE",
    "STUDY",
    "WRITTEN_BY",
    "EvalResult",
    "OutputDir",
    "network_hashes",
    "previous_run_files",
    "remove_stale_files",
    "versions",
]

CONFIG_FILE = "config.json"
EVALUATE = "python -m training evaluate"
"""Marker in ``config.json`` of an evaluation's directory."""
STUDY = "python -m training study"
"""Marker in ``config.json`` of a study's directory."""
WRITTEN_BY = EVALUATE


def _marker(out: Path) -> dict[str, Any] | None:
    try:
        meta = json.loads((out / CONFIG_FILE).read_text())
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) else None


def previous_run_files(out: str | Path, force: bool = False, written_by: str = EVALUATE) -> list[str]:
    """Check that ``out`` may receive a run of ``written_by``; return the files an earlier such run wrote there.

    Accepted: a path that does not exist, an empty directory (hidden files such as the lock aside), or a
    directory whose ``config.json`` a run of ``written_by`` wrote (its file list is returned). A non-empty
    directory without it is a ``FileExistsError`` unless ``force`` (then nothing in it is ever removed); a path
    that is a file a ``NotADirectoryError``.
    """
    out = Path(out)
    kind = f"the output of `{written_by}` (a {CONFIG_FILE} it wrote)"
    ours = claim_output_dir(out, kind, lambda d: (_marker(d) or {}).get("written_by") == written_by, force)
    if not ours:
        return []
    files = [str(f) for f in (_marker(out) or {}).get("files", [])]
    return [f for f in files if f == Path(f).name and not f.startswith(".")]


def remove_stale_files(out: str | Path, previous: Iterable[str], current: Iterable[str]) -> list[str]:
    """Delete the files of ``previous`` (names an earlier run listed) that this run did not write; returns them."""
    out, keep = Path(out), set(current)
    removed = []
    for name in previous:
        path = out / name
        if name not in keep and path.is_file():
            path.unlink()
            removed.append(name)
    return sorted(removed)


class OutputDir:
    """The output directory of one run of ``written_by`` (a context manager holding its writer lock).

    Construction checks ``out`` (:func:`previous_run_files`) and changes nothing; ``with`` takes the lock
    (creating the directory; an unwritable one is a ``ValueError`` here, a busy one
    :class:`training.io.DirectoryBusy`). :meth:`begin` precedes the first file; :meth:`write` writes one file
    atomically; :meth:`finish` writes ``config.json`` and removes the previous run's stale files. A directory
    this run created and left empty (it failed before writing) is removed on exit.
    """

    def __init__(self, out: str | Path, written_by: str, force: bool = False) -> None:
        self.out, self.written_by, self.force = Path(out), written_by, force
        self.previous = previous_run_files(self.out, force, written_by)
        self.written: list[str] = []
        self.removed: list[str] = []
        self._lock: Any = None
        self._created = False

    def __enter__(self) -> OutputDir:
        self._created = not self.out.exists()
        lock = write_lock(self.out, self.written_by)
        try:
            lock.__enter__()
        except BaseException:
            self._drop_if_created_empty()
            raise
        self._lock = lock
        try:
            self.previous = previous_run_files(self.out, self.force, self.written_by)  # again, now that it is ours
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self._lock.__exit__(*exc)
        self._drop_if_created_empty()

    def _drop_if_created_empty(self) -> None:
        try:
            if self._created and self.out.is_dir() and not any(self.out.iterdir()):
                self.out.rmdir()
        except OSError:
            pass

    def begin(self, planned: Iterable[str], meta: dict[str, Any]) -> None:
        """Before the first file: remove temporary files a killed writer left of ``planned`` or the previous run's
        files, and write a provisional ``config.json`` (``meta`` with ``"complete": false``) listing them all."""
        names = sorted({*self.previous, *planned, CONFIG_FILE})
        for name in names:
            for tmp in self.out.glob(f".{name}.*.tmp"):
                tmp.unlink(missing_ok=True)
        atomic_write_text(self.out / CONFIG_FILE, strict_json(self._meta(meta, names, complete=False)))

    def write(self, name: str, data: bytes | str | Callable[[BinaryIO], Any]) -> str:
        """Write file ``name`` atomically (bytes, text, or a function writing to a binary file); returns ``name``."""
        if isinstance(data, str):
            atomic_write_text(self.out / name, data)
        else:
            atomic_write(self.out / name, data)
        self.written.append(name)
        return name

    def wrote(self, names: Iterable[str]) -> None:
        """Count files that a helper wrote atomically into the directory (e.g. the pictures) as this run's."""
        self.written.extend(names)

    def finish(self, meta: dict[str, Any]) -> list[str]:
        """Write ``config.json`` (``meta``, the marker and the sorted list of the run's files) and remove the
        previous run's files this run did not write (``self.removed``); returns the file list."""
        files = sorted({*self.written, CONFIG_FILE})
        atomic_write_text(self.out / CONFIG_FILE, strict_json(self._meta(meta, files)))
        self.removed = remove_stale_files(self.out, self.previous, files)
        return files

    def _meta(self, meta: dict[str, Any], files: list[str], complete: bool = True) -> dict[str, Any]:
        if self.written_by == EVALUATE:  # the evaluation's config.json: the config's fields at the top
            out = {**meta, "written_by": self.written_by, "files": files}
        else:
            out = {"written_by": self.written_by, **meta, "files": files}
        return out if complete else {**out, "complete": False}


def versions() -> dict[str, Any]:
    """Python, numpy, scipy, torch and matplotlib versions and the git commit (and whether the tree is dirty)."""
    import subprocess

    import matplotlib
    import scipy
    import torch

    out: dict[str, Any] = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__}
    out.update({"torch": torch.__version__, "matplotlib": matplotlib.__version__})
    here = Path(__file__).parent
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False, cwd=here)
        out["git_commit"] = rev.stdout.strip() or "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=False,
            cwd=here,
        )
        out["git_dirty"] = bool(dirty.stdout.strip()) if dirty.returncode == 0 else "unknown"
    except OSError:
        out["git_commit"] = "unknown"
    return out


def network_hashes(seeds: Iterable[int]) -> dict[str, dict[str, str]]:
    """sha256 of every shipped value-network file of ``seeds``, by seed and θ pair (which networks made the numbers)."""
    import hashlib

    from agents.value_net import seed_model_dir

    out: dict[str, dict[str, str]] = {}
    for seed in seeds:
        directory = seed_model_dir(int(seed))
        out[str(seed)] = {th: hashlib.sha256((directory / f"{th}.pt").read_bytes()).hexdigest() for th in THETA_PAIRS}
    return out


# ----------------------------------------------------------------------------- the evaluation's files
CSV_COLUMNS: dict[str, type] = {
    "d1": float, "d2": float, "prior": str, "theta": str, "empathy": str, "value_1": float, "value_2": float,
    "social_value": float, "value_1_integrated": float, "value_2_integrated": float,
    "social_value_integrated": float, "collision": int, "min_distance": float, "correct_1": float, "correct_2": float,
    "first": int,
}  # fmt: skip
"""Columns of ``episodes.csv`` and the type of each. ``first`` is the car (1 or 2) whose front reached
the crossing first (:func:`intersection_env.game.first_to_zone` on the states at t = k·dt)."""

LABELS = ("d1", "d2", "prior", "theta", "empathy")
"""The columns of ``episodes.csv`` that name an episode's scenario."""
EPISODE_FILES = ("episodes.csv", "trajectories.npz", "summary.json")


@dataclass
class EvalResult:
    """Outputs of :func:`training.evaluation.evaluate.evaluate`: the run's settings, every episode and the verdicts."""

    config: EvalConfig
    batch: RolloutBatch
    rows: list[dict[str, Any]]
    """One dict per episode with the columns :data:`CSV_COLUMNS` (order of ``batch``)."""
    summary: dict[str, Any]
    """Hypotheses, comparisons and per-setting means (see :func:`training.evaluation.analysis.summarise`)."""
    seconds: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    """Names of the files the run wrote into its directory (empty when not saved)."""
    removed: list[str] = field(default_factory=list)
    """Names of the previous run's files there that this run removed as stale."""

    def write_episodes(self, out: OutputDir) -> None:
        """Write ``episodes.csv`` and ``trajectories.npz`` into ``out``."""
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=list(CSV_COLUMNS))
        writer.writeheader()
        writer.writerows(self.rows)
        out.write("episodes.csv", text.getvalue())
        b = self.batch
        out.write(
            "trajectories.npz",
            lambda fh: np.savez_compressed(
                fh,
                states=b.states,
                actions=b.actions,
                action_index=b.action_index.astype(np.int16),
                beliefs=b.beliefs.astype(np.float32),
                other_theta=b.other_theta.astype(np.int8),
                planning=b.planning.astype(np.int8),
                rewards=b.rewards,
                values=b.values,
                values_integrated=b.values_integrated,
                collision=b.collision,
                min_distance=b.min_distance,
                correct=b.correct,
                grid=b.grid,
                labels=np.array([json.dumps({k: r[k] for k in LABELS}) for r in self.rows]),
            ),
        )

    def write_summary(self, out: OutputDir) -> None:
        """Write ``summary.json`` (the summary, the timings and the number of episodes) into ``out``."""
        out.write("summary.json", strict_json({**self.summary, "seconds": self.seconds, "episodes": len(self.rows)}))

    def meta(self) -> dict[str, Any]:
        """The content of ``config.json`` but the marker and the file list: the config and the game constants."""
        return {**self.config.to_dict(), "game_params": self.batch.params.to_dict()}

    def save(self, out: str | Path, force: bool = False) -> list[str]:
        """Write episodes.csv, trajectories.npz, summary.json and config.json into ``out`` (an :class:`OutputDir`
        of ``evaluate``); returns the file list."""
        with OutputDir(out, EVALUATE, force) as d:
            d.begin(EPISODE_FILES, self.meta())
            self.write_episodes(d)
            self.write_summary(d)
            self.files = d.finish(self.meta())
        return self.files

    @classmethod
    def load(cls, out: str | Path) -> EvalResult:
        """The result a run saved into ``out`` (beliefs come back as float32-rounded float64)."""
        out = Path(out)
        meta = _marker(out) or {}
        if meta.get("written_by") != EVALUATE:
            raise ValueError(f"{out / CONFIG_FILE} was not written by `{EVALUATE}`")
        if meta.get("complete") is False:
            raise ValueError(f"{out} holds an evaluation that did not finish; run it again")
        config = EvalConfig.from_dict(meta)
        params = GameParams.from_dict(meta["game_params"])
        with (out / "episodes.csv").open(newline="") as fh:
            rows = [{k: CSV_COLUMNS[k](v) for k, v in r.items()} for r in csv.DictReader(fh)]
        summary = json.loads((out / "summary.json").read_text())
        seconds = summary.pop("seconds", {})
        summary.pop("episodes", None)
        scenarios, labels = build_scenarios(config)
        if labels != [{k: r[k] for k in LABELS} for r in rows]:
            raise ValueError(f"{out / 'episodes.csv'} does not hold the episodes of {out / CONFIG_FILE}")
        with np.load(out / "trajectories.npz") as z:
            batch = RolloutBatch(
                scenarios=scenarios,
                grid=z["grid"],
                params=params,
                states=z["states"],
                actions=z["actions"],
                action_index=z["action_index"].astype(np.intp),
                beliefs=z["beliefs"].astype(np.float64),
                other_theta=z["other_theta"].astype(np.intp),
                planning=z["planning"].astype(np.intp),
                rewards=z["rewards"],
                values=z["values"],
                values_integrated=z["values_integrated"],
                collision=z["collision"],
                min_distance=z["min_distance"],
                correct=z["correct"],
            )
        return cls(config, batch, rows, summary, seconds, files=list(meta.get("files", [])))
