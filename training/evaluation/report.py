"""``report.md``: the evaluation's tables and pictures in one Markdown page."""

from __future__ import annotations

from pathlib import Path

from training.evaluation.store import EvalResult

__all__ = ["REPORT_FILE", "write_report"]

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


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _fmt_p(p: float) -> str:
    return f"{p:.3g}"


_MODE_NOTE = {
    "sampled": "dt·f(x_k, u_k) per step, the paper's simulation",
    "integrated": "∫ f over each step, the game's value; docs/game.md",
}


def _hypothesis_tables(hyps: dict) -> list[str]:
    """The markdown lines of one reward mode's H1/H2 verdicts and case tables."""
    parts: list[str] = []
    for name, h in hyps.items():
        if not h.get("tested", True):
            parts += [f"**{name}** — {h['statement']}: **not tested** ({h['not_tested']})", ""]
            continue
        parts.append(f"**{name}** — {h['statement']}: **{'supported' if h['supported'] else 'not supported'}**")
        parts.append("")
        rows = [
            [
                c["theta"],
                c["prior"],
                f"{c['wins']}/{c['losses']}/{c['ties']}",
                f"{c['mean_difference']:+.2f}",
                f"{c['median_difference']:+.2f}",
                _fmt_p(c["wilcoxon_p"]),
                _fmt_p(c["sign_test_p"]),
                "yes" if c["supported"] else "no",
            ]
            for c in h["cases"]
        ]
        parts.append(
            _table(
                ["θ*", "prior", "wins/losses/ties", "mean diff", "median diff", "Wilcoxon p", "sign p", "supported"],
                rows,
            )
        )
        parts.append("")
    return parts


def write_report(result: EvalResult, out: Path, figures: dict[str, Path]) -> Path:
    """Write ``out/report.md`` from an evaluation result and its figures; returns the path."""
    cfg, summary, seconds = result.config, result.summary, result.seconds
    grid = ", ".join(f"{d:g}" for d in cfg.d_values)
    parts = [
        "# Empathy at an uncontrolled intersection: evaluation report",
        "",
        f"{len(result.rows)} episodes: x0 on {{{grid}}}² m at v0 = {cfg.v0:g} m/s; "
        f"priors {', '.join(cfg.priors)}; true θ* {', '.join(cfg.thetas)}; empathy settings {', '.join(cfg.empathy)}; "
        f"action grid {list(cfg.action_grid)} m/s²; ε = {cfg.epsilon}. "
        f"Sweep {seconds.get('sweep', float('nan')):.1f} s.",
        "",
        "## Hypotheses",
        "",
        "Paired over x0: (e, e) vs (ne, ne) social value; a tie is a difference within "
        f"{cfg.tie_tolerance:g}. p-values: two-sided Wilcoxon signed-rank over non-tied pairs, and sign test.",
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
            _fmt_p(c["wilcoxon_p"]),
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
    parts += [
        _table(
            [
                "θ*",
                "prior",
                "empathy",
                "episodes",
                "mean social value (sampled)",
                "(integrated)",
                "collisions",
                "mean closest [m]",
                "car 1 correct",
                "car 2 correct",
            ],
            rows,
        ),
        "",
        "## Pictures",
        "",
    ]
    for name, path in figures.items():
        parts += [f"![{name}]({Path(path).name})", "", _CAPTIONS.get(name, name), ""]
    path = Path(out) / REPORT_FILE
    path.write_text("\n".join(parts))
    return path
