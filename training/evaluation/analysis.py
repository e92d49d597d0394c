"""The analysis of the harness: every hypothesis test of a run in one family, under one verdict rule.

The hypotheses (paper, Sec. IV-C), compared on the social value v1 + v2 of (e, e) against (ne, ne) for the
same x0, per network seed (and pooled over seeds when there are several) and per reward mode:

- **H1**, belief wrong (θ* = (a, a) believed na, or (na, na) believed a): (e, e) does *better*;
- **H2**, belief right: (e, e) does *not worse*;
- **H3** (with further decision intervals ΔT): the H1 gain grows with ΔT, tested on adjacent ΔT pairs.

Every comparison joins one :class:`training.evaluation.stats.TestFamily` (bootstrap interval of the mean
difference; Holm over all its Wilcoxon and sign-test p-values), and every verdict is
:func:`training.evaluation.stats.holds` of its claim. The x0 where (e, e) wins are reported as counts
(``wins`` / ``losses`` / ``ties``), never as a verdict.

:func:`analyse` is the study's content (``study.json``); :func:`summarise` is the evaluation's
(``summary.json``: the same family and rule, plus every empathy setting against (ne, ne) and per-setting means).
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from training.evaluation.config import REPORT_MODES, WRONG, EvalConfig
from training.evaluation.stats import CLAIMS, TestFamily, firm_gain, firm_loss, holds, paired_comparison

__all__ = ["CLAIM", "COLUMNS", "STATEMENTS", "analyse", "hypothesis_family", "summarise"]

CLAIM = {"H1": "better", "H2": "not_worse"}
"""The claim (a key of :data:`training.evaluation.stats.CLAIMS`) each hypothesis makes about (e,e) − (ne,ne)."""
STATEMENTS = {
    "H1": "belief wrong: (e,e) has a higher mean social value than (ne,ne)",
    "H2": "belief right: (e,e) is not significantly worse than (ne,ne)",
}
HYPOTHESIS_NEEDS = {
    "H1": "needs e_e and ne_ne with a wrong-belief prior: θ* a_a with prior na, or na_na with prior a",
    "H2": "needs e_e and ne_ne with a right-belief prior: θ* a_a with prior a, or na_na with prior na",
}
"""Why a hypothesis is "not tested" when the run's settings lack the comparison it rests on."""
COLUMNS: dict[str, str] = {"sampled": "social_value", "integrated": "social_value_integrated"}
"""The ``episodes.csv`` column of the social value of each reward mode."""


def _belief(theta: str, prior: str) -> str:
    return "wrong" if theta.split("_") != [prior, prior] else "right"


def _values(data: dict, config: EvalConfig, seed: Any, dt: float, theta: str, prior: str, emp: str, mode: str):
    """Social values over x0 (N,); ``seed="pooled"``: the mean over the seeds at each x0."""
    if seed == "pooled":
        return np.mean([data[(s, dt, theta, prior, emp)][mode] for s in config.seeds], axis=0)
    return data[(seed, dt, theta, prior, emp)][mode]


def _has(data: dict, config: EvalConfig, dt: float, theta: str, prior: str) -> bool:
    return all((s, dt, theta, prior, e) in data for s in config.seeds for e in ("e_e", "ne_ne"))


def hypothesis_family(data: dict, config: EvalConfig) -> dict[str, Any]:
    """H1 / H2 (and H3 when the run has further ΔT) as one corrected family, with their verdicts.

    Returns ``h1_h2``, ``h3_levels``, ``h3_trend`` (corrected comparisons), ``h3_dts``, ``verdicts`` and
    ``family`` (number of tests, the correction, α). Comparisons are made, in this order, per (θ*, prior) of
    :meth:`EvalConfig.hypothesis_settings`, reward mode and seed key (plus per speed for the headline seed with
    several speeds), then H3's levels and trend; a setting without outcomes in ``data`` is left out.
    """
    family = TestFamily(config.rng_seed, config.n_boot, config.tie_tolerance)
    x0 = config.x0()
    h12 = []
    for theta, prior in config.hypothesis_settings():
        if not _has(data, config, config.dt, theta, prior):
            continue
        hyp = "H1" if _belief(theta, prior) == "wrong" else "H2"
        for mode in REPORT_MODES:
            for seed in config.seed_keys():
                a = _values(data, config, seed, config.dt, theta, prior, "e_e", mode)
                b = _values(data, config, seed, config.dt, theta, prior, "ne_ne", mode)
                c = family.compare(a, b, hypothesis=hyp, theta=theta, prior=prior, mode=mode, seed=seed)
                c["speed"] = "all"
                h12.append(c)
                if seed == config.headline_seed and len(config.speeds) > 1:
                    for v in config.speeds:
                        m = x0[:, 2] == v
                        cv = family.compare(a[m], b[m], hypothesis=hyp, theta=theta, prior=prior, mode=mode)
                        cv.update(seed=seed, speed=v)
                        h12.append(cv)
    dts = sorted({config.dt, *config.h3_dts})
    h3_levels, h3_trend = [], []
    for theta, prior in WRONG if config.h3_dts else ():
        if (theta, prior) not in config.hypothesis_settings() or not all(
            _has(data, config, dt, theta, prior) for dt in dts
        ):
            continue
        for mode in REPORT_MODES:
            for seed in config.seed_keys():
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
    return {
        "h1_h2": h12,
        "h3_levels": h3_levels,
        "h3_trend": h3_trend,
        "h3_dts": dts if config.h3_dts else [],
        "verdicts": _verdicts(config, h12, h3_trend),
        "family": {
            "tests": family.tests,
            "correction": "Holm (step-down, family-wise error rate) over every Wilcoxon and sign-test p-value of "
            + ("h1_h2, h3_levels and h3_trend" if config.h3_dts else "h1_h2"),
            "alpha": config.alpha,
        },
    }


def _verdicts(config: EvalConfig, h12: list, trend: list) -> dict[str, Any]:
    """Per (θ*, prior, mode, seed): whether H1 / H2 holds (with the win / loss / tie counts), and H3's verdict."""
    alpha = config.alpha
    out: dict[str, Any] = {}
    for name in ("H1", "H2"):
        out[name] = {
            f"{c['theta']}/{c['prior']}/{c['mode']}/{c['seed']}": {
                "holds": holds(c, CLAIM[name], alpha),
                "wins": c["wins"],
                "losses": c["losses"],
                "ties": c["ties"],
            }
            for c in h12
            if c["hypothesis"] == name and c["speed"] == "all"
        }
    rows = {}
    for theta, prior in WRONG:
        for mode in REPORT_MODES:
            for seed in config.seed_keys():
                cs = [
                    c
                    for c in trend
                    if c["theta"] == theta and c["prior"] == prior and c["mode"] == mode and c["seed"] == seed
                ]
                if not cs:
                    continue
                if all(firm_gain(c, alpha) for c in cs):
                    verdict = "holds (grows at every step, significant)"
                elif all(c["mean_difference"] > 0 for c in cs):
                    verdict = "does NOT hold (grows at every step, not significantly at every step)"
                elif any(firm_loss(c, alpha) for c in cs):
                    verdict = "does NOT hold (significantly smaller at a larger ΔT)"
                else:
                    verdict = "does NOT hold (not monotone)"
                rows[f"{theta}/{prior}/{mode}/{seed}"] = verdict
    out["H3"] = rows
    return out


def analyse(data: dict[tuple, dict[str, Any]], config: EvalConfig) -> dict[str, Any]:
    """Every number of the study from the engine's outcomes (the content of ``study.json`` but the closed loop)."""
    return {
        **hypothesis_family(data, config),
        "policies": _policies(data, config),
        "maps": _maps(data, config),
        "mode_gap": _mode_gap(data),
        "collisions": _collisions(data),
    }


def _policies(data: dict, config: EvalConfig) -> dict[str, Any]:
    """Correct-estimate shares of the leader and the trailer per (θ*, prior, empathy), per seed and pooled."""
    rows = []
    for theta, prior in config.settings():
        for emp in config.empathy:
            for seed in config.seed_keys():
                seeds = config.seeds if seed == "pooled" else (seed,)
                first = np.concatenate([data[(s, config.dt, theta, prior, emp)]["first"] for s in seeds])
                corr = np.concatenate([data[(s, config.dt, theta, prior, emp)]["correct"] for s in seeds])
                lead = first - 1  # car index of the leader
                n = np.arange(len(first))
                leader, trailer = corr[n, lead], corr[n, 1 - lead]
                diff = trailer - leader
                p = float(stats.wilcoxon(diff[diff != 0]).pvalue) if np.any(diff != 0) else 1.0
                rows.append(
                    {
                        "theta": theta,
                        "prior": prior,
                        "belief": _belief(theta, prior),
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
    wrong_e = [r for r in rows if r["belief"] == "wrong" and r["empathy"] == "e_e"]
    wrong_ne = [r for r in rows if r["belief"] == "wrong" and r["empathy"] == "ne_ne"]
    claims = {
        "empathetic_correct_when_trailing": {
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
        },
        "nonempathetic_never_correct": {
            "statement": "non-empathetic agents never choose the correct policies",
            "test": "wrong-belief settings, (ne,ne): no step of any episode with the correct estimate, in every seed",
            "holds": bool(wrong_ne and all(r["max_correct"] == 0.0 for r in wrong_ne)),
        },
    }
    return {"rows": rows, "claims": claims}


def _maps(data: dict, config: EvalConfig) -> dict[str, Any]:
    """Per (d1, d2) cell of each wrong-belief setting: mean (e,e) − (ne,ne) over seeds and speeds, and whether
    every seed's speed-averaged difference has the same sign (beyond the tie tolerance)."""
    nd = len(config.d_values)
    out = {}
    for theta, prior in WRONG:
        if (theta, prior) not in config.hypothesis_settings():
            continue
        for mode in REPORT_MODES:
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


def _mode_gap(data: dict) -> dict[str, Any]:
    """How the two reward modes differ per ΔT, over every episode of the run."""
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


def _collisions(data: dict) -> list[dict[str, Any]]:
    rows = []
    for (seed, dt, theta, prior, emp), v in sorted(data.items(), key=lambda kv: str(kv[0])):
        rows.append({"seed": seed, "dt": dt, "theta": theta, "prior": prior, "empathy": emp,
                     "collision_rate": float(np.mean(v["collision"]))})  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- the evaluation's summary
def _rows_to_data(rows: list[dict[str, Any]], config: EvalConfig) -> dict[tuple, dict[str, NDArray]]:
    """The episodes of a single-seed, single-ΔT run as engine outcomes: per (θ*, prior, empathy) with every x0,
    the social values of both modes over the x0 sorted by (d1, d2)."""
    keys = sorted({(r["d1"], r["d2"]) for r in rows})
    groups: dict[tuple, dict[tuple, dict]] = {}
    for r in rows:
        groups.setdefault((r["theta"], r["prior"], r["empathy"]), {})[(r["d1"], r["d2"])] = r
    data = {}
    for (theta, prior, emp), by_x0 in groups.items():
        if set(by_x0) == set(keys):
            data[(config.seeds[0], config.dt, theta, prior, emp)] = {
                mode: np.array([by_x0[k][col] for k in keys]) for mode, col in COLUMNS.items()
            }
    return data


def _hypotheses_view(config: EvalConfig, h12: list, mode: str) -> dict[str, Any]:
    """H1 / H2 of one reward mode as ``summary.json`` has them: the cases, whether each holds, and the verdict."""
    out: dict[str, Any] = {}
    for name in ("H1", "H2"):
        cases = []
        for c in h12:
            if c["hypothesis"] != name or c["mode"] != mode or c["speed"] != "all":
                continue
            labels = {"theta": c["theta"], "prior": c["prior"], "belief": _belief(c["theta"], c["prior"])}
            numbers = {k: v for k, v in c.items() if k not in ("hypothesis", "theta", "prior", "mode", "seed", "speed")}
            cases.append({**labels, "compare": "e_e vs ne_ne", **numbers, "holds": holds(c, CLAIM[name], config.alpha)})
        tested = bool(cases)
        out[name] = {
            "statement": STATEMENTS[name],
            "rule": CLAIMS[CLAIM[name]],
            "cases": cases,
            "tested": tested,
            "holds": all(c["holds"] for c in cases) if tested else None,
            **({} if tested else {"not_tested": HYPOTHESIS_NEEDS[name]}),
        }
    return out


def _comparisons(data: dict, config: EvalConfig, mode: str) -> list[dict[str, Any]]:
    """Every empathy setting against (ne, ne) per (θ*, prior), raw paired tests (descriptive, not hypotheses)."""
    out = []
    seed = config.seeds[0]
    for theta, prior in config.settings():
        base = data.get((seed, config.dt, theta, prior, "ne_ne"))
        for emp in config.empathy:
            other = data.get((seed, config.dt, theta, prior, emp))
            if emp == "ne_ne" or base is None or other is None:
                continue
            comp = paired_comparison(other[mode], base[mode], config.tie_tolerance)
            out.append({"theta": theta, "prior": prior, "belief": _belief(theta, prior),
                        "compare": f"{emp} vs ne_ne", **comp})  # fmt: skip
    return out


def _vs_sampled(rows: list[dict[str, Any]]) -> dict[str, float]:
    """How far the sampled social value is from the integrated one over the episodes of a run."""
    sampled = np.array([r["social_value"] for r in rows])
    integrated = np.array([r["social_value_integrated"] for r in rows])
    gap = np.abs(sampled - integrated)
    return {
        "share_over_5_percent": float(np.mean(gap > 0.05 * np.abs(integrated))),
        "mean_abs_difference": float(gap.mean()),
        "max_abs_difference": float(gap.max()),
    }


def summarise(rows: list[dict[str, Any]], config: EvalConfig) -> dict[str, Any]:
    """The evaluation's summary of its episodes (``episodes.csv`` rows) under ``config`` (one seed, one speed).

    ``hypotheses`` / ``comparisons``: H1 / H2 and every empathy setting against (ne, ne) on the sampled social
    value (the paper's simulation); ``integrated`` the same two on the integrated one and ``vs_sampled``;
    ``family`` the correction all H1 / H2 cases of both modes share; ``settings`` per-setting means.
    """
    data = _rows_to_data(rows, config)
    family = hypothesis_family(data, config)
    settings = []
    for theta, prior in config.settings():
        for emp in config.empathy:
            sel = [r for r in rows if r["theta"] == theta and r["prior"] == prior and r["empathy"] == emp]
            if not sel:
                continue
            settings.append(
                {
                    "theta": theta,
                    "prior": prior,
                    "empathy": emp,
                    "episodes": len(sel),
                    "mean_social_value": float(np.mean([r["social_value"] for r in sel])),
                    "mean_social_value_integrated": float(np.mean([r["social_value_integrated"] for r in sel])),
                    "collision_rate": float(np.mean([r["collision"] for r in sel])),
                    "mean_min_distance": float(np.mean([r["min_distance"] for r in sel])),
                    "mean_correct_1": float(np.mean([r["correct_1"] for r in sel])),
                    "mean_correct_2": float(np.mean([r["correct_2"] for r in sel])),
                }
            )
    return {
        "hypotheses": _hypotheses_view(config, family["h1_h2"], "sampled"),
        "comparisons": _comparisons(data, config, "sampled"),
        "settings": settings,
        "integrated": {
            "hypotheses": _hypotheses_view(config, family["h1_h2"], "integrated"),
            "comparisons": _comparisons(data, config, "integrated"),
            "vs_sampled": _vs_sampled(rows),
        },
        "family": family["family"],
    }
