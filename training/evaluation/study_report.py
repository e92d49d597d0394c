"""What ``python -m training study`` leaves behind: pictures, ``report.md``, ``study.json``, ``config.json``.

Every file is written atomically (a hidden temporary file in the directory, then renamed); ``config.json``
(the run's :class:`training.evaluation.study.StudyConfig`, versions, timings and the list of files) is written last. A
rerun into the same directory removes the files of the previous study there that it did not write again
(:func:`training.evaluation.store.remove_stale_files`); a non-empty directory no study wrote is refused unless
``force`` (then nothing is removed), as ``evaluate`` refuses one.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from training.evaluation.store import (
    CONFIG_FILE,
    previous_run_files,
    remove_stale_files,
)
from training.io import atomic_write, atomic_write_text, strict_json

__all__ = ["FIGURE_FILES", "REPORT_FILE", "STUDY_WRITTEN_BY", "previous_study_files", "summary_text", "write_study"]

STUDY_WRITTEN_BY = "python -m training study"
"""Marker in ``config.json`` of a study directory."""
REPORT_FILE = "report.md"
FIGURE_FILES = ("forest.png", "where_empathy_helps.png", "h3_delta_T.png", "correct_policy.png")
_MODE_LABEL = {"integrated": "integrated (game value)", "sampled": "sampled (paper's simulation)"}


def previous_study_files(out: str | Path | None, force: bool = False) -> list[str]:
    """Check that ``out`` may receive a study; return the files the previous study there wrote.

    Accepted: a missing path, an empty directory, or one whose ``config.json`` a study wrote. A file is a
    ``NotADirectoryError``; a non-empty directory without the marker a ``FileExistsError`` unless ``force``.
    """
    return [] if out is None else previous_run_files(out, force, STUDY_WRITTEN_BY, "study")


def _atomic_figure(fig: Figure, path: Path, dpi: int = 90) -> str:
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
    return path.name


def _versions() -> dict[str, str]:
    import matplotlib
    import scipy
    import torch

    out = {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__}
    out.update({"torch": torch.__version__, "matplotlib": matplotlib.__version__})
    try:
        import subprocess

        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False, cwd=Path(__file__).parent
        )
        out["git_commit"] = rev.stdout.strip() or "unknown"
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=False,
            cwd=Path(__file__).parent,
        )
        out["git_dirty"] = bool(dirty.stdout.strip()) if dirty.returncode == 0 else "unknown"
    except OSError:
        out["git_commit"] = "unknown"
    return out


def network_hashes(seeds: Any) -> dict[str, dict[str, str]]:
    """sha256 of every value-network file the study read, by seed and θ pair (which networks made the numbers)."""
    import hashlib

    from agents.value_net import seed_model_dir
    from intersection_env.params import THETA_PAIRS

    out: dict[str, dict[str, str]] = {}
    for seed in seeds:
        directory = seed_model_dir(int(seed))
        out[str(seed)] = {th: hashlib.sha256((directory / f"{th}.pt").read_bytes()).hexdigest() for th in THETA_PAIRS}
    return out


def write_study(
    out: str | Path, config: Any, result: dict[str, Any], timing: dict[str, float], previous: list[str], t0: float
) -> list[str]:
    """Write pictures, report.md, study.json and (last) config.json into ``out``; returns the file names.

    The git state is read before anything is written, so a study writing into a tracked directory (docs/study)
    does not count its own new files as a dirty tree."""
    versions = _versions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [
        _atomic_figure(forest_plot(result, config), out / "forest.png"),
        _atomic_figure(where_map(result, config), out / "where_empathy_helps.png"),
        _atomic_figure(h3_plot(result, config), out / "h3_delta_T.png"),
        _atomic_figure(policy_plot(result, config), out / "correct_policy.png"),
    ]
    atomic_write_text(out / "study.json", strict_json(result))
    files.append("study.json")
    timing = {**timing, "until_report": time.perf_counter() - t0}
    atomic_write_text(out / REPORT_FILE, report_markdown(result, config, timing))
    files.append(REPORT_FILE)
    files = sorted({*files, CONFIG_FILE})
    from intersection_env.params import DEFAULT_PARAMS

    meta = {
        "written_by": STUDY_WRITTEN_BY,
        "config": config.to_dict(),
        "x0": {"n": len(config.x0()), "d_values": list(config.d_values), "speeds": list(config.speeds)},
        "game_params": DEFAULT_PARAMS.to_dict(),
        "versions": versions,
        "networks_sha256": network_hashes(sorted({*config.seeds, *config.closed_loop_seeds})),
        "seconds": {**timing, "total": time.perf_counter() - t0},
        "files": files,
    }
    atomic_write_text(out / CONFIG_FILE, strict_json(meta))
    remove_stale_files(out, previous, files)
    return files


# ----------------------------------------------------------------------------- pictures
def _cases(result: dict[str, Any], hypothesis: str) -> list[tuple[str, str]]:
    seen = []
    for c in result["h1_h2"]:
        key = (c["theta"], c["prior"])
        if c["hypothesis"] == hypothesis and key not in seen:
            seen.append(key)
    return seen


def forest_plot(result: dict[str, Any], config: Any) -> Figure:
    """(e,e) − (ne,ne) mean social value with its bootstrap 95 % interval per case, seed and pooled."""
    rows = [c for c in result["h1_h2"] if c["speed"] == "all"]
    cases = _cases(result, "H1") + _cases(result, "H2")
    fig = Figure(figsize=(9, 0.5 + 0.32 * len(cases) * (len(config.seeds) + 1)))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, mode in zip(axes, ("integrated", "sampled"), strict=True):
        labels, y = [], 0
        for theta, prior in cases:
            hyp = "H1" if theta.split("_") != [prior, prior] else "H2"
            for seed in [*config.seeds, "pooled"]:
                c = next(
                    r
                    for r in rows
                    if r["theta"] == theta and r["prior"] == prior and r["mode"] == mode and r["seed"] == seed
                )
                colour = "k" if seed == "pooled" else "tab:blue"
                ax.errorbar(
                    c["mean_difference"],
                    -y,
                    xerr=[[c["mean_difference"] - c["ci_low"]], [c["ci_high"] - c["mean_difference"]]],
                    fmt="D" if seed == "pooled" else "o",
                    color=colour,
                    ms=4,
                    capsize=2,
                )
                labels.append(f"{hyp} θ*={theta} p0={prior} " + ("pooled" if seed == "pooled" else f"seed {seed}"))
                y += 1
        ax.axvline(0, color="grey", lw=0.8)
        ax.set_yticks([-k for k in range(len(labels))], labels, fontsize=7)
        ax.set_xlabel("mean (e,e) − (ne,ne) social value, 95 % CI")
        ax.set_title(_MODE_LABEL[mode], fontsize=9)
        ax.set_xscale("symlog", linthresh=10)
    fig.tight_layout()
    return fig


def where_map(result: dict[str, Any], config: Any) -> Figure:
    """Mean (e,e) − (ne,ne) per (d1, d2) cell for each wrong-belief setting; dots: the sign of every seed agrees."""
    from matplotlib.colors import SymLogNorm

    keys = list(result["maps"])
    fig = Figure(figsize=(4.2 * len(keys) / 2, 7.4))
    axes = np.atleast_2d(fig.subplots(2, max(1, len(keys) // 2), squeeze=False))
    d = np.asarray(config.d_values)
    step = d[1] - d[0]
    extent = (d[0] - step / 2, d[-1] + step / 2, d[0] - step / 2, d[-1] + step / 2)
    for k, key in enumerate(keys):
        theta, prior, mode = key.split("/")
        ax = axes[0 if mode == "integrated" else 1, k // 2]
        m = np.asarray(result["maps"][key]["mean"])
        lim = max(float(np.abs(m).max()), 1.0)
        im = ax.imshow(
            m.T, origin="lower", extent=extent, cmap="RdBu", norm=SymLogNorm(linthresh=1.0, vmin=-lim, vmax=lim)
        )
        cons = np.asarray(result["maps"][key]["consistent"])
        i, j = np.nonzero(cons)
        ax.plot(d[i], d[j], "k.", ms=2)
        ax.set_title(f"θ*={theta}, p0={prior}, {mode}", fontsize=8)
        ax.set_xlabel("d1 [m]")
        ax.set_ylabel("d2 [m]")
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle("where empathy helps: mean (e,e) − (ne,ne) over seeds and speeds (dots: all seeds agree)", fontsize=8)
    fig.tight_layout()
    return fig


def h3_plot(result: dict[str, Any], config: Any) -> Figure:
    """Δv̄_ΔT with its 95 % interval against ΔT per wrong-belief setting (integrated and sampled)."""
    fig = Figure(figsize=(9, 3.6))
    axes = fig.subplots(1, 2)
    settings = sorted({(c["theta"], c["prior"]) for c in result["h3_levels"]})
    for ax, (theta, prior) in zip(axes, settings, strict=False):
        for mode, ls in (("integrated", "-"), ("sampled", ":")):
            for n_seed, seed in enumerate([*config.seeds, "pooled"]):
                rows = sorted(
                    (
                        c
                        for c in result["h3_levels"]
                        if c["theta"] == theta and c["prior"] == prior and c["mode"] == mode and c["seed"] == seed
                    ),
                    key=lambda c: c["dt"],
                )
                x = np.array([c["dt"] for c in rows])
                y = np.array([c["mean_difference"] for c in rows])
                err = np.array(
                    [[c["mean_difference"] - c["ci_low"], c["ci_high"] - c["mean_difference"]] for c in rows]
                )
                pooled = seed == "pooled"
                ax.errorbar(
                    x * (1.0 + 0.04 * (n_seed - len(config.seeds) / 2) * (not pooled)),
                    y,
                    yerr=err.T,
                    ls=ls,
                    marker="D" if pooled else "o",
                    ms=4 if pooled else 2,
                    lw=1.6 if pooled else 0.7,
                    color="k" if pooled else None,
                    alpha=1.0 if pooled else 0.6,
                    capsize=2,
                    label=f"{'pooled' if pooled else f'seed {seed}'}, {mode}",
                )
        ax.set_xscale("log")
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_xlabel("decision / belief-update interval ΔT [s]")
        ax.set_ylabel("Δv̄_ΔT = mean (e,e) − (ne,ne)")
        ax.set_title(f"θ*={theta}, prior {prior}", fontsize=9)
        ax.legend(fontsize=5)
    fig.tight_layout()
    return fig


def policy_plot(result: dict[str, Any], config: Any) -> Figure:
    """Correct-estimate share of the leader and the trailer per setting (pooled over seeds)."""
    rows = [r for r in result["policies"]["rows"] if r["seed"] == "pooled"]
    fig = Figure(figsize=(8, 3.4))
    ax = fig.subplots()
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["leader_correct"] for r in rows], 0.4, label="leader")
    ax.bar(x + 0.2, [r["trailer_correct"] for r in rows], 0.4, label="trailer")
    ax.set_xticks(x, [f"{r['theta']}/p0 {r['prior']}\n{r['empathy']} ({r['belief']})" for r in rows], fontsize=6)
    ax.set_ylabel("share of steps with the correct estimate")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    ax.set_title("correct policy by who passes first (pooled over seeds, 0.05 s)", fontsize=9)
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- text
def _p(p: float) -> str:
    if p == 0.0:
        return "< 1e-300"  # below the smallest double scipy returns
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _cmp_row(c: dict[str, Any]) -> str:
    return (
        f"{c['mean_difference']:+.1f} [{c['ci_low']:+.1f}, {c['ci_high']:+.1f}] | {c['wins']}/{c['losses']}/{c['ties']}"
        f" | {_p(c['wilcoxon_p'])} ({_p(c['wilcoxon_p_holm'])}) | {_p(c['sign_test_p'])} ({_p(c['sign_test_p_holm'])})"
    )


def headline_table(result: dict[str, Any], config: Any) -> list[str]:
    """The pooled H1/H2/H3 lines (integrated rewards), for the README."""
    lines = [
        "| hypothesis | setting | pooled (e,e) − (ne,ne), 95 % CI | wins/losses/ties | verdict (every seed) |",
        "| --- | --- | --- | --- | --- |",
    ]
    v = result["verdicts"]
    for c in result["h1_h2"]:
        if c["seed"] != "pooled" or c["speed"] != "all" or c["mode"] != "integrated":
            continue
        keys = [f"{c['theta']}/{c['prior']}/integrated/{s}" for s in config.seeds]
        if c["hypothesis"] == "H1":
            ok = [v["H1"][k]["firm_mean_better"] for k in keys]
            verdict = f"significantly better in {sum(ok)}/{len(ok)} seeds"
        else:
            ok = [v["H2"][k]["not_significantly_worse"] for k in keys]
            verdict = f"not significantly worse in {sum(ok)}/{len(ok)} seeds"
        lines.append(
            f"| {c['hypothesis']} | θ* {c['theta']}, prior {c['prior']} | {c['mean_difference']:+.1f} "
            f"[{c['ci_low']:+.1f}, {c['ci_high']:+.1f}] | {c['wins']}/{c['losses']}/{c['ties']} | {verdict} |"
        )
    for key, verdict in v["H3"].items():
        theta, prior, mode, seed = key.split("/")
        if seed == "pooled" and mode == "integrated":
            levels = [
                c
                for c in result["h3_levels"]
                if c["theta"] == theta and c["prior"] == prior and c["mode"] == mode and c["seed"] == "pooled"
            ]
            dv = ", ".join(f"{c['dt']:g}: {c['mean_difference']:+.0f}" for c in sorted(levels, key=lambda c: c["dt"]))
            lines.append(f"| H3 | θ* {theta}, prior {prior} | Δv̄ by ΔT [s] {dv} | – | {verdict} |")
    return lines


def summary_text(result: dict[str, Any], config: Any) -> str:
    """A few lines for the terminal."""
    lines = headline_table(result, config)
    for name, claim in result["policies"]["claims"].items():
        lines.append(f"{name}: {'holds' if claim['holds'] else 'does NOT hold'}")
    for r in result["closed_loop"]:
        if r["mode"] == ("sampled" if r["dt"] < 0.05 else "integrated") and r["seed"] == config.closed_loop_seeds[0]:
            lines.append(
                f"closed loop seed {r['seed']} {r['dt']:g} s {r['mode']} {r['theta']}: same first & within 5 % "
                f"{100 * r['both_excl_ties']:.1f} % (no ties)"
            )
    return "\n".join(lines)


def report_markdown(result: dict[str, Any], config: Any, timing: dict[str, float]) -> str:
    """The study's report (markdown): every table the study computes, with the pictures."""
    from training.evaluation.study import StudyConfig

    n_x0 = len(config.x0())
    if config == StudyConfig(workers=config.workers):
        which = f"`{STUDY_WRITTEN_BY}` (the full study)"
    elif config == StudyConfig.quick(workers=config.workers):
        which = f"`{STUDY_WRITTEN_BY} --quick`"
    else:
        which = f"`{STUDY_WRITTEN_BY}` with a custom configuration"
    out = [
        "# When shall I be empathetic? The study",
        "",
        f"Written by {which}; every number is in `study.json`, the exact run in `config.json`; docs/study.md "
        "explains the method.",
        "",
        f"- x0: d1, d2 ∈ {{{config.d_values[0]:g}, …, {config.d_values[-1]:g}}} ({len(config.d_values)} values), both "
        f"cars at {', '.join(f'{v:g}' for v in config.speeds)} m/s: {n_x0} x0 per setting; network seeds "
        f"{', '.join(map(str, config.seeds))}; λ = {config.lam}, ε = {config.epsilon}, grid {config.action_grid}.",
        f"- H1/H2 at ΔT = {config.dt:g} s for θ* × prior ∈ {config.settings()}, (e,e) and (ne,ne); H3 at ΔT ∈ "
        f"{result['h3_dts']} s in the two wrong-belief settings (same x0, same seeds).",
        f"- Episodes: {timing['episodes']:.0f} ({timing['scenario_steps']:.3g} scenario-steps); engine "
        f"{timing['engine_wall']:.0f} s wall with {config.workers} worker(s) (rollouts {timing['rollouts_cpu']:.0f} s, "
        f"closed loop {timing['closed_loop_cpu']:.0f} s of worker time); up to the report "
        f"{timing['until_report']:.0f} s.",
        f"- Tests: paired over x0; mean difference with a percentile bootstrap 95 % CI ({config.n_boot} resamples, "
        f"seeded), wins/losses/ties (tie: |Δ| ≤ {config.tie_tolerance:g}), two-sided Wilcoxon signed-rank and sign "
        f"tests; in brackets the p-value after the Holm correction over all {result['family']['tests']} tests of "
        "H1, H2 and H3. *Pooled* = the mean over the seeds at each x0.",
        "",
        "## Headline (integrated rewards, pooled over seeds)",
        "",
        *headline_table(result, config),
        "",
        "## H1 and H2: (e,e) − (ne,ne) social value",
        "",
        "![forest plot](forest.png)",
        "",
        "| hyp. | θ* | prior | rewards | seed | mean Δ [95 % CI] | W/L/T | Wilcoxon p (Holm) | sign p (Holm) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for c in result["h1_h2"]:
        if c["speed"] == "all":
            out.append(
                f"| {c['hypothesis']} | {c['theta']} | {c['prior']} | {c['mode']} | {c['seed']} | {_cmp_row(c)} |"
            )
    by_speed = [c for c in result["h1_h2"] if c["speed"] != "all"]
    if by_speed:
        out += [
            "",
            "Pooled, per initial speed:",
            "",
            "| hyp. | θ* | prior | rewards | speed [m/s] | mean Δ [95 % CI] | W/L/T | Wilcoxon p (Holm) "
            "| sign p (Holm) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for c in by_speed:
            out.append(
                f"| {c['hypothesis']} | {c['theta']} | {c['prior']} | {c['mode']} | {c['speed']:g} | {_cmp_row(c)} |"
            )
    out += ["", "Verdicts per seed (firm H1: mean > 0, CI above 0, Holm Wilcoxon p < α; H2: no such loss):", ""]
    out += ["| hyp. | θ*/prior/rewards/seed | paper's form | firm form |", "| --- | --- | --- | --- |"]
    for key, v in result["verdicts"]["H1"].items():
        out.append(f"| H1 | {key} | some win: {v['paper_form_some_win']} | mean better: {v['firm_mean_better']} |")
    for key, v in result["verdicts"]["H2"].items():
        out.append(
            f"| H2 | {key} | not worse: {v['not_significantly_worse']} | significantly better: "
            f"{v['significantly_better']} |"
        )
    out += ["", "## Where empathy helps", "", "![map](where_empathy_helps.png)", ""]
    out += ["| setting | cells where every seed: (e,e) better | (e,e) worse |", "| --- | --- | --- |"]
    for key, m in result["maps"].items():
        out.append(
            f"| {key} | {100 * m['share_consistent_positive']:.0f} % | {100 * m['share_consistent_negative']:.0f} % |"
        )
    out += ["", "## H3: Δv̄ against the decision / belief-update interval ΔT", "", "![H3](h3_delta_T.png)", ""]
    out += ["| θ* | prior | rewards | seed | ΔT [s] | Δv̄ [95 % CI] | W/L/T | Wilcoxon p (Holm) | sign p (Holm) |"]
    out += ["| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in result["h3_levels"]:
        out.append(f"| {c['theta']} | {c['prior']} | {c['mode']} | {c['seed']} | {c['dt']:g} | {_cmp_row(c)} |")
    out += ["", "Trend: Δv̄ at the larger ΔT minus Δv̄ at the next smaller one, paired over x0:", ""]
    out += [
        "| θ* | prior | rewards | seed | ΔT pair [s] | difference [95 % CI] | W/L/T | Wilcoxon p (Holm) "
        "| sign p (Holm) |"
    ]
    out += ["| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in result["h3_trend"]:
        out.append(
            f"| {c['theta']} | {c['prior']} | {c['mode']} | {c['seed']} | {c['dt_high']:g} − {c['dt_low']:g} | "
            f"{_cmp_row(c)} |"
        )
    out += ["", "| H3 θ*/prior/rewards/seed | verdict |", "| --- | --- |"]
    out += [f"| {k} | {v} |" for k, v in result["verdicts"]["H3"].items()]
    out += ["", "## The paper's claims about policies", "", "![policies](correct_policy.png)", ""]
    out += [
        "Share of steps at which a car's estimate of the other's θ is correct (= it plans with the correct policy), "
        f"split by who passes first (`first_to_zone`), ΔT = {config.dt:g} s:",
        "",
        "| θ* | prior | belief | empathy | seed | leader | trailer | trailer − leader Wilcoxon p | episodes with any "
        "correct step | car 1 leads |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["policies"]["rows"]:
        out.append(
            f"| {r['theta']} | {r['prior']} | {r['belief']} | {r['empathy']} | {r['seed']} | "
            f"{100 * r['leader_correct']:.1f} % | {100 * r['trailer_correct']:.1f} % | "
            f"{_p(r['trailer_minus_leader_wilcoxon_p'])} | {100 * r['episodes_any_correct']:.1f} % | "
            f"{100 * r['car_1_leads']:.0f} % |"
        )
    out.append("")
    for claim in result["policies"]["claims"].values():
        out.append(
            f'- "{claim["statement"]}" — **{"holds" if claim["holds"] else "does not hold"}** ({claim["test"]}).'
        )
    out += ["", "## Closed loop (complete information, argmax Q, 0.1 m/s² grid)", ""]
    out += [
        "Share of the test x0 (symmetric ties d1 = d2 excluded) with the same first car as the BVP equilibrium "
        "and a social value within 5 % of it (target ≥ 90 %); *replay*: the equilibrium's own controls paid the "
        "same way.",
        "",
        "| seed | ΔT [s] | rewards | θ pair | same first | within 5 % | both | both, no ties | median \\|gap\\| | "
        "replay within 5 % |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["closed_loop"]:
        out.append(
            f"| {r['seed']} | {r['dt']:g} | {r['mode']} | {r['theta']} | {100 * r['same_first']:.1f} % | "
            f"{100 * r['within_tolerance']:.1f} % | {100 * r['both']:.1f} % | {100 * r['both_excl_ties']:.1f} % "
            f"({r['n_tie_cases']} ties) | {100 * r['median_abs_gap']:.2f} % | "
            f"{100 * r['replay_within_tolerance']:.1f} % |"
        )
    out += ["", "## Collisions", "", "Share of episodes with a physical collision, mean over the seeds:", ""]
    out += ["| ΔT [s] | θ* | prior | (e,e) | (ne,ne) |", "| --- | --- | --- | --- | --- |"]
    rates: dict[tuple, list[float]] = {}
    for r in result["collisions"]:
        rates.setdefault((r["dt"], r["theta"], r["prior"], r["empathy"]), []).append(r["collision_rate"])
    for dt, theta, prior in sorted({k[:3] for k in rates}):
        e, ne = (np.mean(rates.get((dt, theta, prior, emp), [np.nan])) for emp in ("e_e", "ne_ne"))
        out.append(f"| {dt:g} | {theta} | {prior} | {100 * e:.1f} % | {100 * ne:.1f} % |")
    out += ["", "## Sampled vs integrated social value", ""]
    out += ["| ΔT [s] | episodes | over 5 % apart | median \\|difference\\| | mean sampled | mean integrated |"]
    out += ["| --- | --- | --- | --- | --- | --- |"]
    for dt, g in result["mode_gap"].items():
        out.append(
            f"| {dt} | {g['episodes']} | {100 * g['share_over_5_percent']:.0f} % | {g['median_abs_difference']:.2f} | "
            f"{g['mean_sampled']:.1f} | {g['mean_integrated']:.1f} |"
        )
    out += [
        "",
        "The sampled reward pays ΔT·f(x_k, u_k): the collision term is sampled at the decision instants only, "
        "so it misses or multiplies close encounters between them (the sigmoid edges last ~6 ms at 18 m/s); "
        "the integrated reward is ∫ f over the episode (pieces of ≤ 0.05 s) and is the one comparable across ΔT.",
        "",
    ]
    return "\n".join(out)
