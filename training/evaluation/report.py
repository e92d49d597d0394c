"""``report.md`` and the terminal summaries of the harness, with one wording of the verdicts.

:func:`evaluation_report` / :func:`evaluation_summary` are the evaluation's (from an
:class:`training.evaluation.store.EvalResult`), :func:`study_report` / :func:`study_summary` the study's
(from its analysis). Both state the method with :func:`method_text` and every verdict with :func:`verdict`:
"holds" only when the claim holds under the rule of :func:`training.evaluation.stats.holds`; the x0 where
(e, e) wins are shown as counts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from training.evaluation.config import EvalConfig
from training.evaluation.stats import CLAIMS
from training.evaluation.store import STUDY, EvalResult

__all__ = [
    "REPORT_FILE",
    "evaluation_report",
    "evaluation_summary",
    "headline_table",
    "method_text",
    "study_report",
    "study_summary",
    "verdict",
]

REPORT_FILE = "report.md"

_CAPTIONS = {
    "collision_term": "Collision term C over (d1, d2) for (a, a) and (na, na) [paper Fig. 3a].",
    "value_over_time": "Equilibrium value-to-go along time, BVP vs value network, (na, na) [Fig. 3b].",
    "equilibria": "Equilibrium trajectories in (d1, d2) coloured by V1: BVP solutions and the value networks "
    "in closed loop (complete information) [Fig. 4].",
    "interactions": "Interaction trajectories for (e, e) and (ne, ne) per true θ* and prior; red x = physical "
    "collision; dashed box = danger zones, grey = physical collision box [Figs. 5, 6].",
    "correct_policy_e": "Steps at which empathetic cars held the correct estimate of the other's θ "
    "(purple = correct) [Fig. 7].",
    "correct_policy_ne": "The same for non-empathetic cars [Fig. 8].",
    "social_value_difference": "Social value (e, e) − (ne, ne) over the initial states (blue: empathy better).",
    "belief_over_time": "Mean probability the common belief puts on each car's true θ, over time.",
}
_MODE_NOTE = {
    "sampled": "dt·f(x_k, u_k) per step, the paper's simulation",
    "integrated": "∫ f over each step, the game's value",
}


_RULE_WORDS = {
    "costate": "the equilibrium's own control clip(λ̂[v]/2) of the co-state networks, continuous actions",
    "value": "the paper's argmax over the grid of dt·f + V̂(x⁺) of the value networks",
}
"""How the report names each decision rule."""


def verdict(holds: bool | None) -> str:
    """The one wording of a verdict: "holds", "does NOT hold", or "not tested" (None)."""
    return "not tested" if holds is None else ("holds" if holds else "does NOT hold")


def fmt_p(p: float) -> str:
    """A p-value in a table: 2 significant digits, exponent below 1e-4."""
    if p == 0.0:
        return "< 1e-300"  # below the smallest double scipy returns
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def method_text(config: EvalConfig, family: dict[str, Any]) -> str:
    """One paragraph: how every comparison is made and when a hypothesis holds."""
    which = "H1, H2 and H3" if config.h3_dts else "H1 and H2"
    pooled = " *Pooled* = the mean over the seeds at each x0." if len(config.seeds) > 1 else ""
    return (
        "Paired over x0: the (e,e) − (ne,ne) social value; mean difference with a percentile bootstrap 95 % CI "
        f"({config.n_boot} resamples, seeded), wins/losses/ties (tie: |Δ| ≤ {config.tie_tolerance:g}), two-sided "
        "Wilcoxon signed-rank (over the non-tied pairs) and sign tests; in brackets the p-value after the Holm "
        f"correction over all {family['tests']} tests of {which} (both reward modes).{pooled} A hypothesis holds "
        f"only when its claim does, at α = {config.alpha:g}: H1 (belief wrong, (e,e) better): "
        f"{CLAIMS['better']}; H2 (belief right, (e,e) not worse): {CLAIMS['not_worse']}. The x0 where (e,e) wins "
        "are counts, not a verdict."
    )


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _g(p: float) -> str:
    return f"{p:.3g}"


# ----------------------------------------------------------------------------- the evaluation
def _hypothesis_tables(hyps: dict) -> list[str]:
    """The markdown lines of one reward mode's H1/H2 verdicts and case tables."""
    parts: list[str] = []
    for name, h in hyps.items():
        if not h["tested"]:
            parts += [f"**{name}** — {h['statement']}: **not tested** ({h['not_tested']})", ""]
            continue
        parts += [f"**{name}** — {h['statement']}: **{verdict(h['holds'])}**", ""]
        rows = [
            [
                c["theta"],
                c["prior"],
                f"{c['wins']}/{c['losses']}/{c['ties']}",
                f"{c['mean_difference']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}]",
                f"{c['median_difference']:+.2f}",
                f"{_g(c['wilcoxon_p'])} ({_g(c['wilcoxon_p_holm'])})",
                f"{_g(c['sign_test_p'])} ({_g(c['sign_test_p_holm'])})",
                verdict(c["holds"]),
            ]
            for c in h["cases"]
        ]
        header = ["θ*", "prior", "wins/losses/ties", "mean diff [95 % CI]", "median diff", "Wilcoxon p (Holm)"]
        parts += [_table([*header, "sign p (Holm)", "verdict"], rows), ""]
    return parts


def evaluation_report(result: EvalResult, figures: dict[str, Path]) -> str:
    """The evaluation's ``report.md`` (markdown) from its result and the pictures drawn ({name: path})."""
    cfg, summary, seconds = result.config, result.summary, result.seconds
    grid = ", ".join(f"{d:g}" for d in cfg.d_values)
    parts = [
        "# Empathy at an uncontrolled intersection: evaluation report",
        "",
        f"{len(result.rows)} episodes: x0 on {{{grid}}}² m at v0 = {cfg.v0:g} m/s; "
        f"priors {', '.join(cfg.priors)}; true θ* {', '.join(cfg.thetas)}; empathy settings {', '.join(cfg.empathy)}; "
        + (f"beliefs over the hypothesis set {cfg.hypotheses!r}; " if cfg.hypotheses != "paper" else "")
        + f"decision rule {cfg.decision_rule} ({_RULE_WORDS[cfg.decision_rule]}); "
        f"action grid {list(cfg.action_grid)} m/s²; ε = {cfg.epsilon}. "
        f"Sweep {seconds.get('sweep', float('nan')):.1f} s.",
        "",
        "## Hypotheses",
        "",
        method_text(cfg, summary["family"]),
        "",
    ]
    for mode, hyps in (("sampled", summary["hypotheses"]), ("integrated", summary["integrated"]["hypotheses"])):
        parts += [f"### Social value with {mode} rewards ({_MODE_NOTE[mode]})", ""]
        parts += _hypothesis_tables(hyps)
    parts += ["## Every setting against (ne, ne)", ""]
    rows = [
        [
            c["theta"],
            c["prior"],
            c["belief"],
            c["compare"],
            f"{c['wins']}/{c['losses']}/{c['ties']}",
            f"{c['mean_difference']:+.2f}",
            _g(c["wilcoxon_p"]),
        ]
        for c in summary["comparisons"]
    ]
    parts += [_table(["θ*", "prior", "belief", "comparison", "W/L/T", "mean diff", "Wilcoxon p"], rows), ""]
    parts += ["## Per setting", ""]
    rows = [
        [
            s["theta"],
            s["prior"],
            s["empathy"],
            str(s["episodes"]),
            f"{s['mean_social_value']:.1f}",
            f"{s['mean_social_value_integrated']:.1f}",
            f"{s['collision_rate']:.0%}",
            f"{s['mean_min_distance']:.2f}",
            f"{s['mean_correct_1']:.0%}",
            f"{s['mean_correct_2']:.0%}",
        ]
        for s in summary["settings"]
    ]
    header = ["θ*", "prior", "empathy", "episodes", "mean social value (sampled)", "(integrated)", "collisions"]
    parts += [_table([*header, "mean closest [m]", "car 1 correct", "car 2 correct"], rows), "", "## Pictures", ""]
    for name, path in figures.items():
        parts += [f"![{name}]({Path(path).name})", "", _CAPTIONS.get(name, name), ""]
    return "\n".join(parts)


def _case_line(c: dict[str, Any]) -> str:
    return (
        f"  theta*={c['theta']:6s} prior={c['prior']:3s} wins/losses/ties {c['wins']}/{c['losses']}/{c['ties']}"
        f"  mean diff {c['mean_difference']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}]"
        f"  Wilcoxon p={c['wilcoxon_p']:.3g} (Holm {c['wilcoxon_p_holm']:.3g}) -> {verdict(c['holds'])}"
    )


def evaluation_summary(result: EvalResult) -> list[str]:
    """The evaluation's lines for the terminal: timings, the verdicts per reward mode, the mode gap."""
    s = result.seconds
    family = result.summary["family"]
    lines = [
        f"{len(result.rows)} episodes, decision rule {result.config.decision_rule}: sweep {s['sweep']:.1f} s "
        f"(models {s['load_models']:.1f} s)",
        f"verdicts: mean difference with its 95 % CI and Holm-adjusted p over the {family['tests']} tests of H1/H2 "
        f"(α = {family['alpha']:g}); wins/losses/ties are counts",
    ]
    for mode, hyps in (
        ("sampled", result.summary["hypotheses"]),
        ("integrated", result.summary["integrated"]["hypotheses"]),
    ):
        lines.append(f"social value with {mode} rewards ({'paper' if mode == 'sampled' else 'game value'}):")
        for name, h in hyps.items():
            if not h["tested"]:
                lines.append(f"{name}: {h['statement']} -> not tested ({h['not_tested']})")
                continue
            k = sum(c["holds"] for c in h["cases"])
            lines.append(f"{name}: {h['statement']} -> {verdict(h['holds'])} ({k} of {len(h['cases'])} cases hold)")
            lines += [_case_line(c) for c in h["cases"]]
    gap = result.summary["integrated"]["vs_sampled"]
    lines.append(
        f"sampled vs integrated social value: over 5 % apart in {gap['share_over_5_percent']:.0%} of episodes "
        f"(mean |diff| {gap['mean_abs_difference']:.1f}, max {gap['max_abs_difference']:.1f})"
    )
    return lines


# ----------------------------------------------------------------------------- the study
def _cmp_row(c: dict[str, Any]) -> str:
    return (
        f"{c['mean_difference']:+.1f} [{c['ci_low']:+.1f}, {c['ci_high']:+.1f}] | {c['wins']}/{c['losses']}/{c['ties']}"
        f" | {fmt_p(c['wilcoxon_p'])} ({fmt_p(c['wilcoxon_p_holm'])}) | {fmt_p(c['sign_test_p'])} "
        f"({fmt_p(c['sign_test_p_holm'])})"
    )


def headline_table(result: dict[str, Any], config: EvalConfig) -> list[str]:
    """The headline H1/H2/H3 lines (integrated rewards, pooled over seeds), for the README and the terminal."""
    head = config.headline_seed
    lines = [
        f"| hypothesis | setting | {'pooled' if head == 'pooled' else f'seed {head}'} (e,e) − (ne,ne), 95 % CI | "
        "wins/losses/ties | verdict (every seed) |",
        "| --- | --- | --- | --- | --- |",
    ]
    v = result["verdicts"]
    for c in result["h1_h2"]:
        if c["seed"] != head or c["speed"] != "all" or c["mode"] != "integrated":
            continue
        ok = [v[c["hypothesis"]][f"{c['theta']}/{c['prior']}/integrated/{s}"]["holds"] for s in config.seeds]
        lines.append(
            f"| {c['hypothesis']} | θ* {c['theta']}, prior {c['prior']} | {c['mean_difference']:+.1f} "
            f"[{c['ci_low']:+.1f}, {c['ci_high']:+.1f}] | {c['wins']}/{c['losses']}/{c['ties']} | "
            f"holds in {sum(ok)}/{len(ok)} seeds |"
        )
    for key, text in v["H3"].items():
        theta, prior, mode, seed = key.split("/")
        if seed == str(head) and mode == "integrated":
            levels = [
                c
                for c in result["h3_levels"]
                if c["theta"] == theta and c["prior"] == prior and c["mode"] == mode and str(c["seed"]) == seed
            ]
            dv = ", ".join(f"{c['dt']:g}: {c['mean_difference']:+.0f}" for c in sorted(levels, key=lambda c: c["dt"]))
            lines.append(f"| H3 | θ* {theta}, prior {prior} | Δv̄ by ΔT [s] {dv} | – | {text} |")
    return lines


def study_summary(result: dict[str, Any], config: EvalConfig) -> str:
    """The study's lines for the terminal: the headline table, the policy claims, the closed loop."""
    lines = headline_table(result, config)
    for name, claim in result["policies"]["claims"].items():
        lines.append(f"{name}: {verdict(claim['holds'])}")
    for r in result["closed_loop"]:
        if r["mode"] == ("sampled" if r["dt"] < 0.05 else "integrated") and r["seed"] == config.closed_loop_seeds[0]:
            lines.append(
                f"closed loop seed {r['seed']} {r['dt']:g} s {r['mode']} {r['theta']}: same first & within 5 % "
                f"{100 * r['both_excl_ties']:.1f} % (no ties)"
            )
    return "\n".join(lines)


def study_report(result: dict[str, Any], config: EvalConfig, timing: dict[str, float]) -> str:
    """The study's ``report.md`` (markdown): every table the study computes, with the pictures."""
    n_x0 = len(config.x0())
    which = {"dense": f"`{STUDY}` (the full study)", "quick": f"`{STUDY} --quick`"}.get(
        config.preset_name() or "", f"`{STUDY}` with a custom configuration"
    )
    out = [
        "# When shall I be empathetic? The study",
        "",
        f"Written by {which}; every number is in `study.json`, the exact run in `config.json`.",
        "",
        f"- x0: d1, d2 ∈ {{{config.d_values[0]:g}, …, {config.d_values[-1]:g}}} ({len(config.d_values)} values), both "
        f"cars at {', '.join(f'{v:g}' for v in config.speeds)} m/s: {n_x0} x0 per setting; "
        + (f"beliefs over the hypothesis set {config.hypotheses!r}; " if config.hypotheses != "paper" else "")
        + "decision rule "
        f"{config.decision_rule} ({_RULE_WORDS[config.decision_rule]}); network seeds "
        f"{', '.join(map(str, config.seeds))}; λ = {config.lam}, ε = {config.epsilon}, grid {config.action_grid}.",
        f"- H1/H2 at ΔT = {config.dt:g} s for θ* × prior ∈ {config.settings()}, (e,e) and (ne,ne); H3 at ΔT ∈ "
        f"{result['h3_dts']} s in the two wrong-belief settings (same x0, same seeds).",
        f"- Episodes: {timing['episodes']:.0f} ({timing['scenario_steps']:.3g} scenario-steps); engine "
        f"{timing['engine_wall']:.0f} s wall with {config.workers} worker(s) (rollouts {timing['rollouts_cpu']:.0f} s, "
        f"closed loop {timing['closed_loop_cpu']:.0f} s of worker time); up to the report "
        f"{timing['until_report']:.0f} s.",
        f"- Tests: {method_text(config, result['family'])[0].lower()}{method_text(config, result['family'])[1:]}",
        "",
        f"## Headline (integrated rewards, {'pooled over seeds' if len(config.seeds) > 1 else 'one seed'})",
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
    out += ["", "Verdicts per seed (H1: (e,e) better; H2: (e,e) not worse; the rule above):", ""]
    out += ["| hyp. | θ*/prior/rewards/seed | wins/losses/ties | verdict |", "| --- | --- | --- | --- |"]
    for name in ("H1", "H2"):
        for key, v in result["verdicts"][name].items():
            out.append(f"| {name} | {key} | {v['wins']}/{v['losses']}/{v['ties']} | {verdict(v['holds'])} |")
    out += ["", "## Where empathy helps", "", "![map](where_empathy_helps.png)", ""]
    out += ["| setting | cells where every seed: (e,e) better | (e,e) worse |", "| --- | --- | --- |"]
    for key, m in result["maps"].items():
        out.append(
            f"| {key} | {100 * m['share_consistent_positive']:.0f} % | {100 * m['share_consistent_negative']:.0f} % |"
        )
    out += _study_h3(result)
    out += _study_policies(result, config)
    out += _study_closed_loop(result)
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


def _study_h3(result: dict[str, Any]) -> list[str]:
    out = ["", "## H3: Δv̄ against the decision / belief-update interval ΔT", "", "![H3](h3_delta_T.png)", ""]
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
    out += ["", "H3 holds only when Δv̄ grows at every ΔT step by the rule above.", ""]
    out += ["| H3 θ*/prior/rewards/seed | verdict |", "| --- | --- |"]
    out += [f"| {k} | {v} |" for k, v in result["verdicts"]["H3"].items()]
    return out


def _study_policies(result: dict[str, Any], config: EvalConfig) -> list[str]:
    out = ["", "## The paper's claims about policies", "", "![policies](correct_policy.png)", ""]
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
            f"{fmt_p(r['trailer_minus_leader_wilcoxon_p'])} | {100 * r['episodes_any_correct']:.1f} % | "
            f"{100 * r['car_1_leads']:.0f} % |"
        )
    out.append("")
    for claim in result["policies"]["claims"].values():
        out.append(
            f'- "{claim["statement"]}" — **{"holds" if claim["holds"] else "does not hold"}** ({claim["test"]}).'
        )
    return out


def _study_closed_loop(result: dict[str, Any]) -> list[str]:
    out = ["", "## Closed loop (complete information, argmax Q, 0.1 m/s² grid)", ""]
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
    return out
