"""The one engine of the harness: every rollout and closed-loop check a configuration asks for.

:func:`run` turns an :class:`training.evaluation.config.EvalConfig` into tasks, runs them through
:func:`training.pool.run_pool` (spawned workers with one torch thread each that die with this process, or in
this process with ``workers=1``) and gathers the outcomes by task index, so the order never depends on which
worker finished first:

- a rollout task is one :func:`agents.rollout.run_scenarios` batch of one network seed and decision step ΔT:
  one (θ*, prior) setting × every empathy setting × every x0 (``keep_batch``: every setting in one batch, and
  the batch itself is kept for the episode files and pictures of ``evaluate``);
- a closed-loop task is :func:`training.value_nets.report.closed_loop_reports` of one seed, ΔT and θ pair.

The outcome of a rollout, per (seed, ΔT, θ*, prior, empathy), is the arrays over x0 (N,) the analysis reads:
``sampled`` and ``integrated`` social value, ``first`` (the car that reached the crossing first), ``correct``
(N, 2) and ``collision``.
"""

from __future__ import annotations

import pickle
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from intersection_env.game import first_to_zone
from intersection_env.params import DEFAULT_PARAMS, THETA_PAIRS
from training.evaluation.config import REPORT_MODES, WRONG, EvalConfig, build_scenarios, grid
from training.pool import run_pool

__all__ = ["Outcomes", "load_costate_networks", "load_networks", "rule_networks", "run", "run_task", "tasks"]

SECONDS_PER_STEP = {"rollout": 3.4e-5, "closed_loop": 4e-3}
"""Measured cost [s] of one scenario-step of a rollout (shared states deduplicated) and of one step of a
closed-loop θ pair (36 x0 × 151 actions), to start the longest tasks first."""

_NETWORKS: dict[tuple[int, str | None, str, tuple[str, ...] | None], Any] = {}
"""Networks a process has loaded, by (seed, directory, decision rule, θ pairs of a conditioned set)."""


def load_networks(seed: int = 0, models: str | Path | None = None) -> Any:
    """The value networks of every θ pair: from directory ``models``, else the shipped set of ``seed``.

    A missing directory, one without ``<pair>.pt`` for each of the four θ pairs, or a file that does not load
    is a ValueError naming the directory (the ``--models`` flag).
    """
    from agents.value_net import load_value_models

    if models is None:
        return load_value_models(seed=seed)
    where = f"--models {models}"
    path = Path(models)
    if not path.is_dir():
        raise ValueError(f"{where}: not a directory (give a directory of value networks <pair>.pt)")
    missing = [f"{p}.pt" for p in THETA_PAIRS if not (path / f"{p}.pt").is_file()]
    if missing:
        raise ValueError(f"{where}: not a value-network directory, it lacks {', '.join(missing)}")
    try:
        return load_value_models(directory=path)
    except (OSError, ValueError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{where}: the value networks do not load ({first_line})") from err


def load_costate_networks(seed: int = 0, models: str | Path | None = None) -> Any:
    """The co-state networks of every θ pair: from directory ``models``, else the shipped set of ``seed``; a
    directory that lacks one or does not load is a ValueError naming it (the ``--costate-models`` flag)."""
    from agents.costate_net import load_costate_models

    try:
        return load_costate_models(seed=seed) if models is None else load_costate_models(directory=models)
    except (OSError, ValueError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        where = f"seed {seed}" if models is None else f"--costate-models {models}"
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{where}: the co-state networks do not load ({first_line})") from err


def load_conditioned_networks(seed: int, models: str | Path | None, rule: str, theta_pairs: tuple[str, ...]) -> Any:
    """The θ-conditioned network of ``rule`` ("value" or "costate") as a set of ``theta_pairs``: from ``models`` (a
    directory holding ``conditioned.pt`` or the file), else the shipped one of ``seed``; a ValueError names it."""
    from agents.costate_net import load_conditioned_costate_model
    from agents.value_net import load_conditioned_value_model

    load = load_conditioned_value_model if rule == "value" else load_conditioned_costate_model
    try:
        return load(models, theta_pairs, seed=None if models is not None else seed)
    except (OSError, ValueError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        flag = "--models" if rule == "value" else "--costate-models"
        where = f"seed {seed}" if models is None else f"{flag} {models}"
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{where}: the θ-conditioned {rule} network does not load ({first_line})") from err


def _networks(seed: int, models: str | None, rule: str = "value", pairs: tuple[str, ...] | None = None) -> Any:
    key = (seed, models, rule, pairs)
    if key not in _NETWORKS:
        if pairs is not None:
            _NETWORKS[key] = load_conditioned_networks(seed, models, rule, pairs)
        else:
            _NETWORKS[key] = (load_networks if rule == "value" else load_costate_networks)(seed, models)
    return _NETWORKS[key]


def rule_networks(config: EvalConfig, seed: int) -> Any:
    """The networks the run's decision rule acts with for network seed ``seed`` (values or co-states): the
    per-pair ones, or with a hypothesis set beyond the paper's four θ pairs the θ-conditioned one of its pairs."""
    from agents.hypotheses import hypothesis_set

    pairs = hypothesis_set(config.hypotheses).theta_pairs
    beyond = None if set(pairs) <= set(THETA_PAIRS) else pairs
    if config.decision_rule == "value":
        return _networks(seed, config.models, "value", beyond)
    return _networks(seed, config.costate_models, "costate", beyond)


def _rollout(task: dict[str, Any]) -> dict[str, Any]:
    """One engine batch: seed, ΔT and the task's (θ*, prior) settings × every empathy setting × every x0."""
    from agents.rollout import run_scenarios

    config: EvalConfig = task["config"]
    scenarios, _ = build_scenarios(config, task["settings"], task["dt"])
    nets = task.get("networks")
    if nets is None:
        nets = rule_networks(config, task["seed"])
    params = replace(getattr(nets, "params", None) or DEFAULT_PARAMS, dt=task["dt"])  # the networks' game
    key = "value_set" if config.decision_rule == "value" else "costate_set"
    t0 = time.perf_counter()
    batch = run_scenarios(
        scenarios,
        grid=config.action_grid,
        epsilon=config.epsilon,
        params=params,
        progress=task.get("bar", False),
        decision_rule=config.decision_rule,
        **{key: nets},
    )
    first = first_to_zone(np.arange(params.n_steps + 1) * params.dt, batch.states, params)
    n = len(config.x0(task["dt"]))
    out = {}
    keys = [(theta, prior, emp) for theta, prior in task["settings"] for emp in config.empathy]
    for j, key in enumerate(keys):
        sl = slice(j * n, (j + 1) * n)
        out[key] = {
            "sampled": batch.social_value[sl],
            "integrated": batch.social_value_integrated[sl],
            "first": first[sl],
            "correct": batch.correct[sl],
            "collision": batch.collision[sl],
        }
    return {
        "kind": "rollout",
        "seed": task["seed"],
        "dt": task["dt"],
        "out": out,
        "seconds": time.perf_counter() - t0,
        "scenarios": len(scenarios),
        "settings": task["settings"],
        **({"batch": batch} if task.get("keep_batch") else {}),
    }


def _closed_loop(task: dict[str, Any]) -> dict[str, Any]:
    """The closed-loop check of one seed, ΔT and θ pair under both reward modes (rows of ``closed_loop``)."""
    from agents.costate_net import costate_model_dir
    from agents.value_net import seed_model_dir
    from training.value_nets.closed_loop import closed_loop_reports

    config: EvalConfig = task["config"]
    t0 = time.perf_counter()
    value_rule = config.decision_rule == "value"
    reports = closed_loop_reports(
        models=seed_model_dir(task["seed"]) if value_rule else None,
        costate_models=None if value_rule else costate_model_dir(task["seed"]),
        decision_rule=config.decision_rule,
        thetas=(task["theta"],),
        params=replace(DEFAULT_PARAMS, dt=task["dt"]),
        grid=grid(DEFAULT_PARAMS.u_min, DEFAULT_PARAMS.u_max, config.closed_loop_grid_step),
        reward_modes=REPORT_MODES,
    )
    rows = []
    for mode, per_theta in reports.items():
        for theta, r in per_theta.items():
            d = r.to_dict()
            d.pop("cases")
            rows.append({"seed": task["seed"], "dt": task["dt"], "mode": mode, "theta": theta, **d})
    return {"kind": "closed_loop", "seed": task["seed"], "dt": task["dt"], "rows": rows,
            "seconds": time.perf_counter() - t0}  # fmt: skip


def run_task(task: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    """(task index, outcome) of one task of :func:`tasks` (module level: the workers import it)."""
    outcome = _closed_loop(task) if task["kind"] == "closed_loop" else _rollout(task)
    return task["index"], outcome


def tasks(config: EvalConfig, keep_batch: bool = False) -> list[dict[str, Any]]:
    """Every task of ``config``, longest first: rollouts per (seed, ΔT, setting) — per (seed, ΔT) with
    ``keep_batch`` — then the closed loop per (seed, ΔT, θ pair). H3's further ΔT run the wrong-belief settings."""
    out: list[dict[str, Any]] = []
    settings = config.settings()
    for seed in config.seeds:
        groups = [settings] if keep_batch else [[s] for s in settings]
        out.extend({"kind": "rollout", "seed": seed, "dt": config.dt, "settings": g} for g in groups)
        for dt in config.h3_dts:
            wrong = [s for s in WRONG if s in settings]
            groups = [wrong] if keep_batch else [[s] for s in wrong]
            out.extend({"kind": "rollout", "seed": seed, "dt": dt, "settings": g} for g in groups if g)
    for seed in config.closed_loop_seeds:
        for dt in config.closed_loop_dts:
            out.extend({"kind": "closed_loop", "seed": seed, "dt": dt, "theta": th} for th in THETA_PAIRS)

    def cost(t: dict[str, Any]) -> float:
        steps = round(DEFAULT_PARAMS.horizon / t["dt"])
        if t["kind"] == "closed_loop":
            return steps * SECONDS_PER_STEP["closed_loop"]
        n_x0 = len(config.x0(t["dt"])) * len(config.empathy) * len(t["settings"])
        return steps * SECONDS_PER_STEP["rollout"] * n_x0

    for t in out:
        t.update(config=config, cost=cost(t), keep_batch=keep_batch)
    out.sort(key=lambda t: -t["cost"])
    for k, t in enumerate(out):
        t["index"] = k
    return out


@dataclass
class Outcomes:
    """What :func:`run` gathered."""

    data: dict[tuple, dict[str, Any]]
    """{(seed, ΔT, θ*, prior, empathy): {sampled, integrated, first, correct, collision}} arrays over x0."""
    closed_loop: list[dict[str, Any]]
    """Closed-loop rows (seed, ΔT, reward mode, θ pair and the report's shares), sorted."""
    timing: dict[str, float]
    """engine_wall, rollouts_cpu, closed_loop_cpu [s], episodes, scenario_steps."""
    batches: dict[tuple[int, float], Any] = field(default_factory=dict)
    """{(seed, ΔT): RolloutBatch} of every setting (only with ``keep_batch``)."""


def run(
    config: EvalConfig,
    networks: Any = None,
    keep_batch: bool = False,
    bar: bool = False,
    on_result: Callable[[dict[str, Any]], None] | None = None,
) -> Outcomes:
    """Run every task of ``config`` (``config.workers`` processes) and gather the outcomes in task order.

    ``networks``: the value set (rule "value") or co-state set ("costate") of every rollout instead of the seeds'
    (in this process only, ``workers=1``).
    ``keep_batch``: one batch per (seed, ΔT), kept in ``Outcomes.batches``. ``bar``: a progress bar over the
    steps of an in-process batch. ``on_result(outcome)`` is called as each task finishes.
    """
    if networks is not None and config.workers != 1:
        raise ValueError("a networks object runs in this process only: give workers=1")
    todo = tasks(config, keep_batch)
    for t in todo:
        t["bar"] = bar and config.workers == 1
        if networks is not None and t["kind"] == "rollout":
            t["networks"] = networks
    results: list[dict[str, Any] | None] = [None] * len(todo)

    def record(index: int, outcome: dict[str, Any]) -> None:
        results[index] = outcome
        if on_result is not None:
            on_result(outcome)

    t0 = time.perf_counter()
    run_pool(run_task, todo, config.workers, record, torch_threads=True)
    done = [r for r in results if r is not None]
    data: dict[tuple, dict[str, Any]] = {}
    loop_rows: list[dict[str, Any]] = []
    batches = {}
    for res in done:
        if res["kind"] == "closed_loop":
            loop_rows.extend(res["rows"])
            continue
        for key, val in res["out"].items():
            data[(res["seed"], res["dt"], *key)] = val
        if "batch" in res:
            batches[(res["seed"], res["dt"])] = res["batch"]
    roll = [r for r in done if r["kind"] == "rollout"]
    timing = {
        "engine_wall": time.perf_counter() - t0,
        "rollouts_cpu": float(sum(r["seconds"] for r in roll)),
        "closed_loop_cpu": float(sum(r["seconds"] for r in done if r["kind"] == "closed_loop")),
        "episodes": float(sum(r["scenarios"] for r in roll)),
        "scenario_steps": float(sum(r["scenarios"] * round(DEFAULT_PARAMS.horizon / r["dt"]) for r in roll)),
    }
    loop_rows.sort(key=lambda r: (r["seed"], r["dt"], r["mode"], THETA_PAIRS.index(r["theta"])))
    return Outcomes(data, loop_rows, timing, batches)
