"""The study: the paper's hypotheses made firm over a dense interaction space (docs/study.md).

``python -m training study [--quick] [--out DIR]`` runs, for every shipped network seed:

1. **H1 / H2** over the dense x0 grid (d1, d2 on [15, 20] in 0.25 m steps, both cars at each speed of
   ``speeds``), both priors, θ* a_a and na_na, (e, e) and (ne, ne), at the env's 0.05 s step. Every
   comparison (e, e) − (ne, ne) is paired over x0: mean difference, bootstrap 95 % interval,
   wins / losses / ties, Wilcoxon signed-rank and sign tests (:mod:`training.evaluation.stats`), per seed and
   pooled (the per-x0 mean over seeds), under both reward modes (integrated: the headline).
2. **H3**, the paper's dropped hypothesis: the decision / belief-update interval ΔT ∈ ``h3_dts``
   (plus the 0.05 s of item 1) in the two wrong-belief settings; Δv̄_ΔT = mean over x0 of the
   (e, e) − (ne, ne) social value; "it grows with ΔT" is tested on adjacent ΔT pairs, paired over x0.
3. **Policies**: each car's share of steps with the correct estimate of the other's θ (= the correct
   policy), split by leader / trailer (:func:`intersection_env.game.first_to_zone`), per setting.
4. **Closed loop** (:func:`training.value_nets.closed_loop.closed_loop_report`): complete information, argmax Q
   on a 0.1 m/s² grid, at 0.01 s and at 0.05 s, both reward modes, per seed.

Every p-value of items 1-2 is also given Holm-adjusted over the whole family of those tests.
The outputs (``report.md``, ``study.json``, ``config.json``, pictures) are written by
:mod:`training.evaluation.study_report`.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.hypotheses import EMPATHY_PAIRS
from intersection_env.game import first_to_zone
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, THETA_PAIRS
from training.errors import CLIError
from training.evaluation.stats import holm, paired_stats

__all__ = ["StudyConfig", "analyse", "register", "run_tasks", "study"]

REWARD_MODES = ("integrated", "sampled")
"""Reward modes of every social value, the headline first (docs/game.md)."""

WRONG = (("a_a", "na"), ("na_na", "a"))
"""The wrong-belief settings (θ*, common prior) of H1 and H3."""


def _grid(lo: float, hi: float, step: float) -> tuple[float, ...]:
    return tuple(float(v) for v in np.round(np.arange(lo, hi + step / 2, step), 10))


@dataclass(frozen=True)
class StudyConfig:
    """Everything that defines a study run (written to ``config.json``)."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Shipped value-network seeds (:func:`agents.value_net.seed_model_dir`)."""
    d_values: tuple[float, ...] = _grid(15.0, 20.0, 0.25)
    """Initial positions [m] of both cars; x0 runs over d_values² × speeds."""
    speeds: tuple[float, ...] = (16.0, 18.0, 20.0)
    """Initial speed [m/s], the same for both cars."""
    thetas: tuple[str, ...] = ("a_a", "na_na")
    priors: tuple[str, ...] = ("na", "a")
    empathy: tuple[str, ...] = ("e_e", "ne_ne")
    dt: float = DEFAULT_PARAMS.dt
    """Decision step [s] of H1 / H2 / policies (the env's)."""
    h3_dts: tuple[float, ...] = (0.01, 0.25, 1.0)
    """Further decision / belief-update intervals ΔT [s] of H3 (run for the wrong-belief settings)."""
    h3_speeds: tuple[float, ...] | None = (18.0,)
    """Initial speeds of the H3 runs (None: ``speeds``); H3 at ``dt`` uses the same subset of x0. Default the
    paper's 18 m/s: ΔT = 0.01 s has 300 steps, and all three speeds would triple the study's longest runs."""
    lam: tuple[str, str] = ("ln", "ln")
    epsilon: float = 0.05
    action_grid: tuple[float, ...] = DEFAULT_ACTION_GRID
    tie_tolerance: float = 1e-6
    n_boot: int = 2000
    """Bootstrap resamples of each interval."""
    rng_seed: int = 20260613
    """Seed of the bootstrap generators (comparison k uses ``default_rng([rng_seed, k])``)."""
    alpha: float = 0.05
    closed_loop_dts: tuple[float, ...] = (0.01, 0.05)
    closed_loop_grid_step: float = 0.1
    """Step [m/s²] of the closed loop's grid over [u_min, u_max]."""
    closed_loop_seeds: tuple[int, ...] = (0,)
    """Network seeds of the closed loop (default the shipped default set, the one ``closed-loop`` checks)."""
    workers: int = 2
    """Worker processes of the rollouts (1: in this process)."""

    def __post_init__(self) -> None:
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and non-empty (got {self.seeds!r})")
        if len(self.d_values) < 2 or not self.speeds:
            raise ValueError("d_values needs at least 2 positions and speeds at least one speed")
        for dt in (self.dt, *self.h3_dts, *self.closed_loop_dts):
            replace(DEFAULT_PARAMS, dt=dt)  # must divide the horizon
        if self.dt in self.h3_dts or len(set(self.h3_dts)) != len(self.h3_dts):
            raise ValueError(f"h3_dts must be distinct and not include dt = {self.dt} (got {self.h3_dts!r})")
        bad = [e for e in self.empathy if e not in EMPATHY_PAIRS]
        if bad or set(self.empathy) != {"e_e", "ne_ne"}:
            raise ValueError(f"empathy must be ('e_e', 'ne_ne') (got {self.empathy!r})")
        if self.h3_speeds is not None and (not self.h3_speeds or not set(self.h3_speeds) <= set(self.speeds)):
            raise ValueError(f"h3_speeds must be a non-empty subset of speeds {self.speeds} (got {self.h3_speeds!r})")
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 8):
            raise ValueError(f"workers must be an integer in 1..8 (got {self.workers!r})")

    @classmethod
    def quick(cls, **overrides: Any) -> StudyConfig:
        """The smoke-test study: seeds 0 and 1, x0 on {15, ..., 20}² at 18 m/s, closed loop at 0.05 s only."""
        base: dict[str, Any] = {
            "seeds": (0, 1),
            "d_values": _grid(15.0, 20.0, 1.0),
            "speeds": (18.0,),
            "n_boot": 500,
            "closed_loop_dts": (0.05,),
        }
        base.update(overrides)
        return cls(**base)

    def x0(self, dt: float | None = None) -> NDArray[np.float64]:
        """(N, 3) rows (d1, d2, v) of the x0 grid at decision step ``dt`` (None: ``self.dt``; the H3 steps use
        ``h3_speeds``), speed slowest, then d1, then d2."""
        speeds = self.speeds if dt is None or dt == self.dt else self.h3_speed_values
        return np.array([(d1, d2, v) for v in speeds for d1 in self.d_values for d2 in self.d_values])

    @property
    def h3_speed_values(self) -> tuple[float, ...]:
        return self.speeds if self.h3_speeds is None else self.h3_speeds

    def h3_mask(self) -> NDArray[np.bool_]:
        """(N,) the x0 of :meth:`x0` that H3 uses (its speeds)."""
        return np.isin(self.x0()[:, 2], self.h3_speed_values)

    def settings(self) -> list[tuple[str, str]]:
        """(θ*, prior) of H1 / H2."""
        return [(th, p) for th in self.thetas for p in self.priors]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ----------------------------------------------------------------------------- rollouts
_MODELS: dict[int, Any] = {}


def _models(seed: int) -> Any:
    if seed not in _MODELS:
        from agents.value_net import load_value_models

        _MODELS[seed] = load_value_models(seed=seed)
    return _MODELS[seed]


def _run_task(task: dict[str, Any]) -> dict[str, Any]:
    """One engine run: seed, ΔT and (θ*, prior) settings × both empathy pairs over all x0; compact outcomes."""
    from agents.rollout import Scenario, run_scenarios

    config: StudyConfig = task["config"]
    params = replace(DEFAULT_PARAMS, dt=task["dt"])
    scenarios = []
    keys = []
    for theta, prior in task["settings"]:
        for emp in config.empathy:
            keys.append((theta, prior, emp))
            th = tuple(theta.split("_"))
            for d1, d2, v in config.x0(task["dt"]):
                scenarios.append(Scenario((d1, v, d2, v), prior, th, config.lam, EMPATHY_PAIRS[emp]))
    t0 = time.perf_counter()
    batch = run_scenarios(scenarios, _models(task["seed"]), config.action_grid, config.epsilon, params)
    first = first_to_zone(np.arange(params.n_steps + 1) * params.dt, batch.states, params)
    n = len(config.x0(task["dt"]))
    out = {}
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
        "seed": task["seed"],
        "dt": task["dt"],
        "out": out,
        "seconds": time.perf_counter() - t0,
        "scenarios": len(scenarios),
        "settings": task["settings"],
    }


def _closed_loop_task(task: dict[str, Any]) -> dict[str, Any]:
    """The closed-loop check of one seed, ΔT and θ pair under both reward modes (rows of ``closed_loop``)."""
    from agents.value_net import seed_model_dir
    from training.value_nets.closed_loop import closed_loop_reports

    config: StudyConfig = task["config"]
    grid = _grid(DEFAULT_PARAMS.u_min, DEFAULT_PARAMS.u_max, config.closed_loop_grid_step)
    t0 = time.perf_counter()
    params = replace(DEFAULT_PARAMS, dt=task["dt"])
    reports = closed_loop_reports(
        models=seed_model_dir(task["seed"]),
        thetas=(task["theta"],),
        params=params,
        grid=grid,
        reward_modes=REWARD_MODES,
    )
    rows = []
    for mode, per_theta in reports.items():
        for theta, r in per_theta.items():
            d = r.to_dict()
            d.pop("cases")
            rows.append({"seed": task["seed"], "dt": task["dt"], "mode": mode, "theta": theta, **d})
    return {"kind": "closed_loop", "rows": rows, "seconds": time.perf_counter() - t0, **_label(task)}


def _label(task: dict[str, Any]) -> dict[str, Any]:
    return {k: task[k] for k in ("seed", "dt") if k in task}


def _run(task: dict[str, Any]) -> dict[str, Any]:
    if task["kind"] == "closed_loop":
        return _closed_loop_task(task)
    return {"kind": "rollout", **_run_task(task)}


_SECONDS_PER_STEP = {"rollout": 3.4e-5, "closed_loop": 4e-3}
"""Measured cost [s] of one scenario-step of a study rollout (shared states deduplicated) and of one step of
a closed-loop θ pair (36 x0 × 151 actions), to start the longest tasks first."""


def _tasks(config: StudyConfig) -> list[dict[str, Any]]:
    """Every engine run, one per (seed, ΔT, setting) and per closed-loop (seed, ΔT, θ pair), longest first."""
    tasks = []
    for seed in config.seeds:
        for theta, prior in config.settings():
            tasks.append({"kind": "rollout", "seed": seed, "dt": config.dt, "settings": [(theta, prior)]})
        for dt in config.h3_dts:
            for theta, prior in WRONG:
                if (theta, prior) in config.settings():
                    tasks.append({"kind": "rollout", "seed": seed, "dt": dt, "settings": [(theta, prior)]})
    for seed in config.closed_loop_seeds:
        for dt in config.closed_loop_dts:
            tasks.extend({"kind": "closed_loop", "seed": seed, "dt": dt, "theta": th} for th in THETA_PAIRS)

    def cost(t: dict[str, Any]) -> float:
        steps = round(DEFAULT_PARAMS.horizon / t["dt"])
        n_x0 = len(config.x0(t["dt"])) * len(config.empathy)
        return steps * _SECONDS_PER_STEP[t["kind"]] * (n_x0 if t["kind"] == "rollout" else 1)

    for t in tasks:
        t["config"] = config
        t["cost"] = cost(t)
    return sorted(tasks, key=lambda t: -t["cost"])


def _worker_init() -> None:
    import torch

    torch.set_num_threads(1)


def run_tasks(config: StudyConfig, progress: bool = True) -> tuple[dict[tuple, dict[str, Any]], list, dict[str, float]]:
    """All engine runs of the study: ({(seed, ΔT, θ*, prior, empathy): outcomes over x0}, closed-loop rows,
    timings)."""
    tasks = _tasks(config)
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def show(res: dict[str, Any]) -> None:
        if progress:
            what = res.get("settings") or res["rows"][0]["theta"]
            print(f"  {res['kind']:11s} seed {res['seed']} ΔT {res['dt']:g} s {what}: {res['seconds']:.1f} s")

    if config.workers == 1:
        for task in tasks:
            results.append(_run(task))
            show(results[-1])
    else:
        # one BLAS / torch thread per worker: two workers on two cores, not four threads
        saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update(dict.fromkeys(saved, "1"))
        try:
            with ProcessPoolExecutor(config.workers, get_context("spawn"), initializer=_worker_init) as pool:
                for res in pool.map(_run, tasks):
                    results.append(res)
                    show(res)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    data = {}
    loop_rows = []
    for res in results:
        if res["kind"] == "closed_loop":
            loop_rows.extend(res["rows"])
            continue
        for key, val in res["out"].items():
            data[(res["seed"], res["dt"], *key)] = val
    roll = [r for r in results if r["kind"] == "rollout"]
    timing = {
        "engine_wall": time.perf_counter() - t0,
        "rollouts_cpu": float(sum(r["seconds"] for r in roll)),
        "closed_loop_cpu": float(sum(r["seconds"] for r in results if r["kind"] == "closed_loop")),
        "episodes": float(sum(r["scenarios"] for r in roll)),
        "scenario_steps": float(sum(r["scenarios"] * round(DEFAULT_PARAMS.horizon / r["dt"]) for r in roll)),
    }
    loop_rows.sort(key=lambda r: (r["seed"], r["dt"], r["mode"], THETA_PAIRS.index(r["theta"])))
    return data, loop_rows, timing


# ----------------------------------------------------------------------------- analysis
class _Family:
    """The tests of one family: each comparison gets its own bootstrap generator; Holm at the end."""

    def __init__(self, config: StudyConfig) -> None:
        self.config = config
        self.entries: list[dict[str, Any]] = []

    def compare(self, a: NDArray, b: NDArray, **labels: Any) -> dict[str, Any]:
        rng = np.random.default_rng([self.config.rng_seed, len(self.entries)])
        entry = {**labels, **paired_stats(a, b, rng, self.config.n_boot, self.config.tie_tolerance)}
        self.entries.append(entry)
        return entry

    def correct(self) -> None:
        """Holm over every Wilcoxon and sign-test p-value of the family (2 per comparison)."""
        if not self.entries:
            return
        p = [e["wilcoxon_p"] for e in self.entries] + [e["sign_test_p"] for e in self.entries]
        adj = holm(p)
        n = len(self.entries)
        for k, e in enumerate(self.entries):
            e["wilcoxon_p_holm"] = float(adj[k])
            e["sign_test_p_holm"] = float(adj[n + k])


def _seed_keys(config: StudyConfig) -> list[int | str]:
    return [*config.seeds, "pooled"]


def _values(data: dict, config: StudyConfig, seed: int | str, dt: float, theta: str, prior: str, emp: str, mode: str):
    """Social values over x0 (N,); ``seed="pooled"``: the mean over the seeds at each x0."""
    if seed == "pooled":
        return np.mean([data[(s, dt, theta, prior, emp)][mode] for s in config.seeds], axis=0)
    return data[(seed, dt, theta, prior, emp)][mode]


def _firm_h1(c: dict[str, Any], alpha: float) -> bool:
    return c["mean_difference"] > 0 and c["ci_low"] > 0 and c["wilcoxon_p_holm"] < alpha


def _firm_loss(c: dict[str, Any], alpha: float) -> bool:
    return c["mean_difference"] < 0 and c["ci_high"] < 0 and c["wilcoxon_p_holm"] < alpha


def analyse(data: dict[tuple, dict[str, Any]], config: StudyConfig) -> dict[str, Any]:
    """Every number of the study from the rollouts (the content of ``study.json``)."""
    family = _Family(config)
    x0 = config.x0()
    alpha = config.alpha
    # H1 / H2: (e,e) vs (ne,ne) per (θ*, prior), mode, seed / pooled; per speed for the pooled ones
    h12 = []
    for theta, prior in config.settings():
        wrong = theta.split("_") != [prior, prior]
        for mode in REWARD_MODES:
            for seed in _seed_keys(config):
                a = _values(data, config, seed, config.dt, theta, prior, "e_e", mode)
                b = _values(data, config, seed, config.dt, theta, prior, "ne_ne", mode)
                c = family.compare(
                    a, b, hypothesis="H1" if wrong else "H2", theta=theta, prior=prior, mode=mode, seed=seed
                )
                c["speed"] = "all"
                h12.append(c)
                if seed == "pooled" and len(config.speeds) > 1:
                    for v in config.speeds:
                        m = x0[:, 2] == v
                        cv = family.compare(
                            a[m], b[m], hypothesis="H1" if wrong else "H2", theta=theta, prior=prior, mode=mode
                        )
                        cv.update(seed="pooled", speed=v)
                        h12.append(cv)
    # H3: Δv̄ per ΔT and the trend over adjacent ΔT
    dts = sorted({config.dt, *config.h3_dts})
    h3_levels, h3_trend = [], []
    for theta, prior in WRONG:
        if (theta, prior) not in config.settings():
            continue
        for mode in REWARD_MODES:
            for seed in _seed_keys(config):
                diff = {}
                for dt in dts:
                    a = _values(data, config, seed, dt, theta, prior, "e_e", mode)
                    b = _values(data, config, seed, dt, theta, prior, "ne_ne", mode)
                    if dt == config.dt:  # the same x0 as the other ΔT
                        a, b = a[config.h3_mask()], b[config.h3_mask()]
                    diff[dt] = a - b
                    c = family.compare(a, b, hypothesis="H3 level", theta=theta, prior=prior, mode=mode, seed=seed)
                    c["dt"] = dt
                    h3_levels.append(c)
                for lo, hi in itertools.pairwise(dts):
                    c = family.compare(
                        diff[hi], diff[lo], hypothesis="H3 trend", theta=theta, prior=prior, mode=mode, seed=seed
                    )
                    c.update(dt_high=hi, dt_low=lo)
                    h3_trend.append(c)
    family.correct()
    verdicts = _verdicts(config, h12, h3_trend, alpha)
    return {
        "h1_h2": h12,
        "h3_levels": h3_levels,
        "h3_trend": h3_trend,
        "h3_dts": dts,
        "verdicts": verdicts,
        "family": {
            "tests": 2 * len(family.entries),
            "correction": "Holm (step-down, family-wise error rate) over every Wilcoxon and sign-test p-value of "
            "h1_h2, h3_levels and h3_trend",
            "alpha": alpha,
        },
        "policies": _policies(data, config),
        "maps": _maps(data, config),
        "mode_gap": _mode_gap(data, config),
        "collisions": _collisions(data, config),
    }


def _verdicts(config: StudyConfig, h12: list, trend: list, alpha: float) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ("H1", "H2"):
        rows = {}
        for c in h12:
            if c["hypothesis"] != name or c["speed"] != "all":
                continue
            key = f"{c['theta']}/{c['prior']}/{c['mode']}/{c['seed']}"
            if name == "H1":
                rows[key] = {
                    "paper_form_some_win": c["wins"] > 0,
                    "firm_mean_better": _firm_h1(c, alpha),
                }
            else:
                rows[key] = {
                    "not_significantly_worse": not _firm_loss(c, alpha),
                    "significantly_better": _firm_h1(c, alpha),
                }
        out[name] = rows
    rows = {}
    for theta, prior in WRONG:
        for mode in REWARD_MODES:
            for seed in _seed_keys(config):
                cs = [
                    c
                    for c in trend
                    if c["theta"] == theta and c["prior"] == prior and c["mode"] == mode and c["seed"] == seed
                ]
                if not cs:
                    continue
                up = [c["mean_difference"] > 0 for c in cs]
                sig_up = [_firm_h1(c, alpha) for c in cs]
                sig_down = [_firm_loss(c, alpha) for c in cs]
                if all(sig_up):
                    verdict = "supported (grows at every step, significant)"
                elif all(up):
                    verdict = "grows at every step, not all steps significant"
                elif any(sig_down):
                    verdict = "NOT supported (significantly smaller at a larger ΔT)"
                else:
                    verdict = "NOT supported (not monotone)"
                rows[f"{theta}/{prior}/{mode}/{seed}"] = verdict
    out["H3"] = rows
    return out


def _policies(data: dict, config: StudyConfig) -> dict[str, Any]:
    """Correct-estimate shares of the leader and the trailer per (θ*, prior, empathy), per seed and pooled."""
    rows = []
    for theta, prior in config.settings():
        for emp in config.empathy:
            for seed in _seed_keys(config):
                seeds = config.seeds if seed == "pooled" else (seed,)
                first = np.concatenate([data[(s, config.dt, theta, prior, emp)]["first"] for s in seeds])
                corr = np.concatenate([data[(s, config.dt, theta, prior, emp)]["correct"] for s in seeds])
                lead = first - 1  # car index of the leader
                n = np.arange(len(first))
                leader, trailer = corr[n, lead], corr[n, 1 - lead]
                from scipy import stats

                diff = trailer - leader
                p = float(stats.wilcoxon(diff[diff != 0]).pvalue) if np.any(diff != 0) else 1.0
                rows.append(
                    {
                        "theta": theta,
                        "prior": prior,
                        "belief": "wrong" if theta.split("_") != [prior, prior] else "right",
                        "empathy": emp,
                        "seed": seed,
                        "episodes": len(first),
                        "leader_correct": float(leader.mean()),
                        "trailer_correct": float(trailer.mean()),
                        "trailer_minus_leader_wilcoxon_p": p,
                        "episodes_any_correct": float(np.mean(corr.max(axis=1) > 0)),
                        "max_correct": float(corr.max()),
                        "car_1_leads": float(np.mean(first == 1)),
                    }
                )
    claims = {}
    wrong_e = [r for r in rows if r["belief"] == "wrong" and r["empathy"] == "e_e"]
    wrong_ne = [r for r in rows if r["belief"] == "wrong" and r["empathy"] == "ne_ne"]
    claims["empathetic_correct_when_trailing"] = {
        "statement": "empathetic agents tend to choose the correct policies when they are trailing",
        "test": "wrong-belief settings, (e,e): trailer's correct share > leader's and > 0.5, Wilcoxon p < alpha "
        "over episodes, in every seed and pooled",
        "holds": bool(
            wrong_e
            and all(
                r["trailer_correct"] > r["leader_correct"]
                and r["trailer_correct"] > 0.5
                and r["trailer_minus_leader_wilcoxon_p"] < config.alpha
                for r in wrong_e
            )
        ),
    }
    claims["nonempathetic_never_correct"] = {
        "statement": "non-empathetic agents never choose the correct policies",
        "test": "wrong-belief settings, (ne,ne): no step of any episode with the correct estimate, in every seed",
        "holds": bool(wrong_ne and all(r["max_correct"] == 0.0 for r in wrong_ne)),
    }
    return {"rows": rows, "claims": claims}


def _maps(data: dict, config: StudyConfig) -> dict[str, Any]:
    """Per (d1, d2) cell of each wrong-belief setting: mean (e,e) − (ne,ne) over seeds and speeds, and whether
    every seed's speed-averaged difference has the same sign (beyond the tie tolerance)."""
    nd = len(config.d_values)
    out = {}
    for theta, prior in WRONG:
        if (theta, prior) not in config.settings():
            continue
        for mode in REWARD_MODES:
            per_seed = []
            for s in config.seeds:
                d = _values(data, config, s, config.dt, theta, prior, "e_e", mode) - _values(
                    data, config, s, config.dt, theta, prior, "ne_ne", mode
                )
                per_seed.append(d.reshape(len(config.speeds), nd, nd).mean(axis=0))
            per_seed_arr = np.array(per_seed)  # (seeds, d1, d2)
            tol = config.tie_tolerance
            consistent = np.all(per_seed_arr > tol, axis=0) | np.all(per_seed_arr < -tol, axis=0)
            out[f"{theta}/{prior}/{mode}"] = {
                "mean": per_seed_arr.mean(axis=0).tolist(),
                "consistent": consistent.tolist(),
                "share_consistent_positive": float(np.mean(np.all(per_seed_arr > tol, axis=0))),
                "share_consistent_negative": float(np.mean(np.all(per_seed_arr < -tol, axis=0))),
            }
    return out


def _mode_gap(data: dict, config: StudyConfig) -> dict[str, Any]:
    """How the two reward modes differ per ΔT, over every episode of the study."""
    out = {}
    for dt in sorted({k[1] for k in data}):
        s = np.concatenate([v["sampled"] for k, v in data.items() if k[1] == dt])
        i = np.concatenate([v["integrated"] for k, v in data.items() if k[1] == dt])
        gap = np.abs(s - i)
        out[f"{dt:g}"] = {
            "episodes": len(s),
            "share_over_5_percent": float(np.mean(gap > 0.05 * np.abs(i))),
            "median_abs_difference": float(np.median(gap)),
            "mean_sampled": float(s.mean()),
            "mean_integrated": float(i.mean()),
        }
    return out


def _collisions(data: dict, config: StudyConfig) -> list[dict[str, Any]]:
    rows = []
    for (seed, dt, theta, prior, emp), v in sorted(data.items(), key=lambda kv: str(kv[0])):
        rows.append({"seed": seed, "dt": dt, "theta": theta, "prior": prior, "empathy": emp,
                     "collision_rate": float(np.mean(v["collision"]))})  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- the command
def study(config: StudyConfig, out: str | None = "results/study", force: bool = False, progress: bool = True):
    """Run the study of ``config``; write it into ``out`` (checked before any work) unless None. Returns
    (analysis dict, timings)."""
    from training.evaluation import study_report

    t0 = time.perf_counter()
    previous = study_report.previous_study_files(out, force) if out is not None else []
    data, loop_rows, timing = run_tasks(config, progress)
    t1 = time.perf_counter()
    result = analyse(data, config)
    result["closed_loop"] = loop_rows
    timing["analysis"] = time.perf_counter() - t1
    if out is not None:
        t3 = time.perf_counter()
        study_report.write_study(out, config, result, timing, previous, t0)
        timing["write"] = time.perf_counter() - t3
    timing["total"] = time.perf_counter() - t0
    return result, timing


def _cmd_study(args: argparse.Namespace) -> int:
    kwargs: dict[str, Any] = {}
    if args.workers is not None:
        kwargs["workers"] = args.workers
    if args.seeds:
        kwargs["seeds"] = tuple(args.seeds)
    try:
        config = StudyConfig.quick(**kwargs) if args.quick else StudyConfig(**kwargs)
    except ValueError as err:
        raise CLIError(f"study: {err}") from None
    if any(s != 0 for s in config.seeds):
        from agents.value_net import seed_model_dir

        for s in config.seeds:
            try:
                seed_model_dir(s)
            except (ValueError, FileNotFoundError) as err:
                raise CLIError(f"--seeds: {err}") from None
    from training.evaluation import study_report

    study_report.previous_study_files(args.out, args.force)  # refuse a bad --out before any work
    result, timing = study(config, args.out, args.force, progress=not args.no_progress)
    print(study_report.summary_text(result, config))
    print(f"study took {timing['total']:.1f} s (engine {timing['engine_wall']:.1f} s); wrote {args.out}/")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``study`` subcommand."""
    p = subparsers.add_parser(
        "study",
        help="H1/H2/H3, policy claims and closed loop over a dense space, per seed, with intervals and tests",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--out", default="results/study", help="output directory (default: results/study)")
    p.add_argument("--quick", action="store_true", help="a small study (smoke test, < 30 s)")
    p.add_argument("--force", action="store_true", help="write into a non-empty directory no study wrote")
    p.add_argument("--workers", type=int, help="rollout worker processes (default 2; 1: in this process)")
    p.add_argument("--seeds", type=int, nargs="+", help="shipped network seeds (default 0 1 2; --quick: 0 1)")
    p.add_argument("--no-progress", action="store_true", help="no per-run timing lines")
    p.set_defaults(func=_cmd_study)
