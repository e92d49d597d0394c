"""What an evaluation run is and what it leaves behind: :class:`EvalConfig`, :class:`EvalResult` and its files.

:mod:`training.evaluation.evaluate` computes an :class:`EvalResult`; :mod:`training.evaluation.figures` and
:mod:`training.evaluation.report` only read one. None of the three imports another through this
module, so there is no import circle, and ``EvalResult.load(out)`` rebuilds a result from
the directory ``EvalResult.save`` wrote, so pictures and report can be redrawn without
re-running the sweep. The evaluation itself is described in docs/evaluation.md.

Files of one run (all in one directory; ``config.json`` lists the ones the run wrote, so a
rerun into the same directory removes exactly the stale ones it wrote before):

- ``episodes.csv``: one row per episode (:data:`CSV_COLUMNS`);
- ``trajectories.npz``: per step states, actions, beliefs, estimates, rewards; per episode
  values, collision, closest approach, correct-estimate fractions;
- ``summary.json``: hypotheses, paired comparisons, per-setting means, timings (strict JSON);
- ``config.json``: the :class:`EvalConfig`, the game constants and the list of written files;
- ``report.md`` and the PNG pictures when plots are on.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from agents.hypotheses import EMPATHY_PAIRS, PRIOR_NAMES, empathy_pair
from agents.q_values import check_grid
from agents.rollout import RolloutBatch, Scenario
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, GameParams, parse_theta_pair
from training.io import atomic_write, atomic_write_text, strict_json

__all__ = [
    "CONFIG_FILE",
    "CSV_COLUMNS",
    "WRITTEN_BY",
    "EvalConfig",
    "EvalResult",
    "build_scenarios",
    "previous_run_files",
    "remove_stale_files",
]

CONFIG_FILE = "config.json"
WRITTEN_BY = "python -m training evaluate"
"""Marker in ``config.json`` of a directory written by :meth:`EvalResult.save`."""


def _unique(name: str, values: Iterable[str]) -> tuple[str, ...]:
    out = tuple(values)
    if not out:
        raise ValueError(f"{name} must not be empty")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has duplicates (got {list(out)!r})")
    return out


def _named(field_name: str, parse: Any, value: Any) -> str:
    try:
        return parse(value)[0]
    except ValueError as err:
        raise ValueError(f"{field_name}: {err}") from None


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation run: the interaction space and the agents' settings (docs/evaluation.md)."""

    d_values: tuple[float, ...] = (15.0, 16.0, 17.0, 18.0, 19.0, 20.0)
    """Initial positions [m]; x0 runs over d_values² with both speeds ``v0``."""
    v0: float = DEFAULT_PARAMS.v0
    """Initial speed of both cars [m/s]."""
    priors: tuple[str, ...] = PRIOR_NAMES
    """Common priors p0 (names of :data:`agents.hypotheses.PRIOR_NAMES`: ``na`` and/or ``a``)."""
    thetas: tuple[str, ...] = ("a_a", "na_na")
    """True θ* pairs (car 1 first), any spelling :func:`intersection_env.params.parse_theta_pair` accepts;
    stored as names (``a_na`` and ``na_a`` are available too)."""
    empathy: tuple[str, ...] = tuple(EMPATHY_PAIRS)
    """Empathy settings (names of :data:`agents.hypotheses.EMPATHY_PAIRS`); ``e_e`` and ``ne_ne`` are
    needed for H1/H2."""
    lam: tuple[str, str] = ("ln", "ln")
    """True rationality λ* of the two cars."""
    action_grid: tuple[float, ...] = DEFAULT_ACTION_GRID
    """Acceleration grid U_d of both cars [m/s²]."""
    epsilon: float = 0.05
    """Mixing weight ε of the belief update."""
    tie_tolerance: float = 1e-6
    """Two social values closer than this (absolute) are a tie."""
    models: str | None = None
    """Directory of value networks; None = the shipped ones."""
    plots: bool = True
    """Write the pictures and report.md."""

    def __post_init__(self) -> None:
        d_values = tuple(float(d) for d in self.d_values)
        if not d_values or not all(math.isfinite(d) for d in d_values):
            raise ValueError(f"d_values must be a non-empty list of finite positions (got {self.d_values!r})")
        thetas = _unique("thetas", (_named("thetas", parse_theta_pair, t) for t in self.thetas))
        priors = _unique("priors", self.priors)
        bad = [p for p in priors if p not in PRIOR_NAMES]
        if bad:
            raise ValueError(f"priors must be names from {PRIOR_NAMES} (got {list(priors)!r})")
        empathy = _unique("empathy", (_named("empathy", empathy_pair, e) for e in self.empathy))
        bad = [e for e in empathy if e not in EMPATHY_PAIRS]
        if bad:
            raise ValueError(f"empathy must be settings from {list(EMPATHY_PAIRS)} (got {bad!r})")
        grid = tuple(float(u) for u in check_grid(self.action_grid, DEFAULT_PARAMS))
        if not (isinstance(self.epsilon, (int, float)) and 0.0 <= self.epsilon <= 1.0):
            raise ValueError(f"epsilon must be in [0, 1] (got {self.epsilon})")
        for name, value in (("d_values", d_values), ("thetas", thetas), ("priors", priors), ("empathy", empathy)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "action_grid", grid)
        object.__setattr__(self, "lam", tuple(self.lam))

    @classmethod
    def quick(cls, **overrides: Any) -> EvalConfig:
        """A small space for smoke tests: x0 on {15, 17.5, 20}², both priors, the paper's θ*, e_e / ne_ne."""
        base = {"d_values": (15.0, 17.5, 20.0), "empathy": ("e_e", "ne_ne", "complete")}
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        """Inverse of ``dataclasses.asdict``; keys that are not fields (e.g. the file list) are ignored."""
        names = {f.name for f in fields(cls)}
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in names}
        return cls(**kwargs)


def build_scenarios(config: EvalConfig) -> tuple[list[Scenario], list[dict[str, Any]]]:
    """All scenarios of the interaction space and a label dict for each (same order)."""
    scenarios, labels = [], []
    for theta in config.thetas:
        th1, th2 = theta.split("_")
        for prior in config.priors:
            for emp in config.empathy:
                for d1 in config.d_values:
                    for d2 in config.d_values:
                        scenarios.append(
                            Scenario(
                                x0=(d1, config.v0, d2, config.v0),
                                prior=prior,
                                theta=(th1, th2),
                                lam=config.lam,
                                empathy=EMPATHY_PAIRS[emp],
                            )
                        )
                        labels.append({"d1": d1, "d2": d2, "prior": prior, "theta": theta, "empathy": emp})
    return scenarios, labels


CSV_COLUMNS: dict[str, type] = {
    "d1": float, "d2": float, "prior": str, "theta": str, "empathy": str, "value_1": float, "value_2": float,
    "social_value": float, "value_1_integrated": float, "value_2_integrated": float,
    "social_value_integrated": float, "collision": int, "min_distance": float, "correct_1": float, "correct_2": float,
    "first": int,
}  # fmt: skip
"""Columns of ``episodes.csv`` and the type of each. ``first`` is the car (1 or 2) whose front reached
the crossing first (:func:`intersection_env.game.first_to_zone` on the states at t = k·dt)."""

_LABELS = ("d1", "d2", "prior", "theta", "empathy")


@dataclass
class EvalResult:
    """Outputs of :func:`training.evaluation.evaluate.evaluate`: the run's settings, every episode and the verdicts."""

    config: EvalConfig
    batch: RolloutBatch
    rows: list[dict[str, Any]]
    """One dict per episode with the columns :data:`CSV_COLUMNS` (order of ``batch``)."""
    summary: dict[str, Any]
    """Hypotheses, comparisons and per-setting means (see :func:`training.evaluation.evaluate.summarise`)."""
    seconds: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    """Names of the files the run wrote into its directory (empty when not saved)."""
    removed: list[str] = field(default_factory=list)
    """Names of the previous run's files there that this run removed as stale."""

    def save(self, out: str | Path, extra_files: Iterable[str] = ()) -> list[str]:
        """Write episodes.csv, trajectories.npz, summary.json and config.json into ``out``.

        ``config.json`` lists every file of the run: these four and ``extra_files`` (names in
        ``out``, e.g. the pictures and report.md). Returns that list.
        """
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=list(CSV_COLUMNS))
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(out / "episodes.csv", text.getvalue())
        b = self.batch
        atomic_write(
            out / "trajectories.npz",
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
                labels=np.array([json.dumps({k: r[k] for k in _LABELS}) for r in self.rows]),
            ),
        )
        summary = {**self.summary, "seconds": self.seconds, "episodes": len(self.rows)}
        atomic_write_text(out / "summary.json", strict_json(summary))
        files = sorted({"episodes.csv", "trajectories.npz", "summary.json", CONFIG_FILE, *extra_files})
        config = {**asdict(self.config), "game_params": b.params.to_dict(), "written_by": WRITTEN_BY, "files": files}
        atomic_write_text(out / CONFIG_FILE, strict_json(config))
        return files

    @classmethod
    def load(cls, out: str | Path) -> EvalResult:
        """The result a run saved into ``out`` (beliefs come back as float32-rounded float64)."""
        out = Path(out)
        meta = json.loads((out / CONFIG_FILE).read_text())
        if meta.get("written_by") != WRITTEN_BY:
            raise ValueError(f"{out / CONFIG_FILE} was not written by `{WRITTEN_BY}`")
        config = EvalConfig.from_dict(meta)
        params = GameParams.from_dict(meta["game_params"])
        with (out / "episodes.csv").open(newline="") as fh:
            rows = [{k: CSV_COLUMNS[k](v) for k, v in r.items()} for r in csv.DictReader(fh)]
        summary = json.loads((out / "summary.json").read_text())
        seconds = summary.pop("seconds", {})
        summary.pop("episodes", None)
        scenarios, labels = build_scenarios(config)
        if labels != [{k: r[k] for k in _LABELS} for r in rows]:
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


def previous_run_files(
    out: str | Path, force: bool = False, written_by: str = WRITTEN_BY, kind: str = "evaluation"
) -> list[str]:
    """Check that ``out`` may receive a run; return the files an earlier run wrote there.

    Accepted: a path that does not exist, an empty directory, or a directory whose
    ``config.json`` was written by a run of ``written_by`` (its file list is returned). A non-empty directory
    without such a file is refused unless ``force`` (then nothing in it is ever removed).
    A path that is a file is refused. Raises ``NotADirectoryError`` / ``FileExistsError``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file, not a directory; give a new or {_article(kind)} directory")
    if not out.exists() or not any(out.iterdir()):
        return []
    try:
        meta = json.loads((out / CONFIG_FILE).read_text())
        if not isinstance(meta, dict) or meta.get("written_by") != written_by:
            raise ValueError("no marker")
        files = [str(f) for f in meta.get("files", [])]
    except (OSError, ValueError):
        if force:
            return []
        raise FileExistsError(
            f"--out {out} is a non-empty directory that `{written_by}` did not write (no {CONFIG_FILE} with "
            "its file list); choose another directory or pass --force to write into it (nothing is removed)"
        ) from None
    return [f for f in files if f == Path(f).name and not f.startswith(".")]


def _article(word: str) -> str:
    return f"an {word}" if word[:1] in "aeiou" else f"a {word}"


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
