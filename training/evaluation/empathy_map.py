"""``python -m training empathy-map``: when does empathy pay, as a function of how wrong the belief is.

Both cars are of one true type θ* and start from one common prior peaked at a believed type θ̄ (per car
Pr(θ̄) = 0.8, the rest spread evenly over the other types; Pr(ln) = 0.8), over the hypothesis set
θ ∈ ``--types`` × {n, ln}. For every (θ*, θ̄) of ``--types``² the same x0 grid is rolled out under (e, e) and
(ne, ne) with the ``"costate"`` rule and the θ-conditioned co-state network (one batch), and the social value
difference (e, e) − (ne, ne) is paired over x0: its mean, bootstrap 95 % interval, wins / losses / ties and the
Wilcoxon p (:func:`training.evaluation.stats.paired_stats`), integrated rewards (the headline) and sampled.
The diagonal θ̄ = θ* is a right belief (the paper's H2); the corners (a, believed na) and (na, believed a) are
the paper's two wrong-belief cases (H1). The trend: Spearman's ρ between the belief error θ̄ − θ* (and its size
|θ̄ − θ*|) and the cells' mean differences.

The directory (``empathy_map.png``, ``map.json``, ``map.md``, ``config.json`` last) is written by the harness's
one writer (:class:`training.evaluation.store.OutputDir`), locked for the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from agents.hypotheses import HypothesisSet
from agents.rollout import Scenario, run_scenarios
from intersection_env.params import DEFAULT_PARAMS, theta_pair_name
from training import cli
from training.errors import CLIError
from training.evaluation.stats import paired_stats
from training.evaluation.store import OutputDir, versions
from training.io import strict_json

__all__ = ["EMPATHY_MAP", "MapConfig", "empathy_map", "map_figure", "map_table", "register"]

EMPATHY_MAP = "python -m training empathy-map"
MAP_JSON, MAP_TABLE, MAP_FIGURE = "map.json", "map.md", "empathy_map.png"
_EMPATHY = (("e", "e"), ("ne", "ne"))


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """What the map covers; every field is a flag of ``empathy-map``."""

    types: tuple[float, ...] = cli.option((1.0, 2.0, 3.0, 4.0, 5.0), "θ values of the true and believed types")
    d_values: tuple[float, ...] = cli.option(
        tuple(15.0 + 0.5 * k for k in range(11)),
        "initial positions [m]; the x0 grid is their square",
        shown="15 15.5 … 20",
    )
    speed: float = cli.option(18.0, "initial speed of both cars [m/s]")
    network_seed: int = cli.option(0, "training seed of the shipped θ-conditioned co-state network")
    seed: int = cli.option(0, "seed of the bootstrap intervals")
    n_boot: int = cli.option(2000, "bootstrap resamples per cell")

    def __post_init__(self) -> None:
        object.__setattr__(self, "types", HypothesisSet(self.types).thetas)  # validated, sorted
        d = np.asarray(self.d_values, dtype=np.float64)
        if d.ndim != 1 or d.size == 0 or not np.isfinite(d).all():
            raise ValueError(f"d_values must be one or more finite positions [m] (got {self.d_values!r})")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be a positive finite speed [m/s] (got {self.speed!r})")
        if self.n_boot < 1:
            raise ValueError(f"n_boot must be at least 1 (got {self.n_boot})")

    @property
    def hypotheses(self) -> HypothesisSet:
        """The belief's types: ``types`` × the paper's rationalities {n, ln}."""
        return HypothesisSet(self.types)

    def x0(self) -> list[tuple[float, float, float, float]]:
        """The initial states (d1, v, d2, v), d1 slowest."""
        v = float(self.speed)
        return [(float(a), v, float(b), v) for a in self.d_values for b in self.d_values]

    def scenarios(self) -> list[Scenario]:
        """Every (θ*, θ̄, empathy, x0), in that order (θ* slowest)."""
        hyp = self.hypotheses
        return [
            Scenario(x0, theta_pair_name(b, b), (t, t), empathy=emp, hypotheses=hyp)
            for t in hyp.theta_names
            for b in hyp.thetas
            for emp in _EMPATHY
            for x0 in self.x0()
        ]


def _cell(config: MapConfig, i: int, j: int, values: dict[str, np.ndarray], extra: dict[str, Any]) -> dict[str, Any]:
    """The paired comparison of one (θ*, θ̄) cell; ``values[mode]`` is (2 empathies, N x0) of social values."""
    true, believed = config.types[i], config.types[j]
    out: dict[str, Any] = {"true": true, "believed": believed, "error": round(believed - true, 9)}
    for mode, v in values.items():
        rng = np.random.default_rng([config.seed, i, j])
        out[mode] = paired_stats(v[0], v[1], rng, config.n_boot)
    return {**out, **extra}


def _trend(cells: list[dict[str, Any]], mode: str) -> dict[str, Any]:
    """Spearman's ρ of the cells' mean difference against the signed and the absolute belief error."""
    err = np.array([c["error"] for c in cells])
    mean = np.array([c[mode]["mean_difference"] for c in cells])
    out = {}
    for name, x in (("signed", err), ("absolute", np.abs(err))):
        rho, p = stats.spearmanr(x, mean) if np.ptp(x) > 0 and np.ptp(mean) > 0 else (float("nan"), 1.0)
        out[name] = {"rho": float(rho), "p": float(p)}
    by = {}
    for e in sorted(set(err.tolist())):
        sel = mean[err == e]
        by[f"{e:g}"] = {"cells": int(sel.size), "mean_difference": float(sel.mean())}
    out["by_error"] = by
    return out


def empathy_map(config: MapConfig, costate_set: Any = None, progress: bool = True) -> dict[str, Any]:
    """Roll the map out and compare (e, e) with (ne, ne) in every (θ*, θ̄) cell; returns what ``map.json`` holds.

    ``costate_set`` defaults to the shipped θ-conditioned network of ``config.network_seed`` over the set's pairs.
    """
    hyp = config.hypotheses
    t0 = time.perf_counter()
    if costate_set is None:
        from agents.costate_net import load_conditioned_costate_model

        costate_set = load_conditioned_costate_model(theta_pairs=hyp.theta_pairs, seed=config.network_seed)
    scenarios = config.scenarios()
    batch = run_scenarios(scenarios, costate_set=costate_set, decision_rule="costate", progress=progress)
    seconds = time.perf_counter() - t0
    t_types, n_x0 = hyp.n_theta, len(config.x0())
    shape = (t_types, t_types, 2, n_x0)
    social = {"integrated": batch.social_value_integrated.reshape(shape), "sampled": batch.social_value.reshape(shape)}
    collision = batch.collision.reshape(shape)
    correct = batch.correct.mean(axis=-1).reshape(shape)
    cells = []
    for i in range(t_types):
        for j in range(t_types):
            extra = {
                "collisions": {"e_e": int(collision[i, j, 0].sum()), "ne_ne": int(collision[i, j, 1].sum())},
                "correct": {"e_e": float(correct[i, j, 0].mean()), "ne_ne": float(correct[i, j, 1].mean())},
            }
            cells.append(_cell(config, i, j, {m: v[i, j] for m, v in social.items()}, extra))
    paper = [c for c in cells if (c["true"], c["believed"]) in ((1.0, 5.0), (5.0, 1.0))]
    return {
        "config": dataclasses.asdict(config),
        "hypotheses": list(hyp.beta_names),
        "episodes": len(scenarios),
        "x0": n_x0,
        "cells": cells,
        "trend": {m: _trend(cells, m) for m in social},
        "paper_cases": [{"true": c["true"], "believed": c["believed"]} for c in paper],
        "seconds": {"rollout": seconds, "per_episode": seconds / len(scenarios)},
    }


def _grid(result: dict[str, Any], mode: str, key: str) -> np.ndarray:
    types = result["config"]["types"]
    out = np.full((len(types), len(types)), np.nan)
    for c in result["cells"]:
        out[types.index(c["true"]), types.index(c["believed"])] = c[mode][key]
    return out


def map_figure(result: dict[str, Any], mode: str = "integrated") -> bytes:
    """PNG: the (θ*, θ̄) map of the mean difference (a cell's interval excluding 0 marked ●/○ for gain/loss, the
    paper's cases boxed), and the mean difference against the belief error θ̄ − θ* with each cell's interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    types = result["config"]["types"]
    names = [f"{t:g}" for t in types]
    mean, lo, hi = (_grid(result, mode, k) for k in ("mean_difference", "ci_low", "ci_high"))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 4.3), gridspec_kw={"width_ratios": [1.1, 1]})
    lim = float(np.nanmax(np.abs(mean))) or 1.0
    im = ax.imshow(mean, cmap="RdBu", vmin=-lim, vmax=lim, origin="lower")
    for i in range(len(types)):
        for j in range(len(types)):
            mark = " ●" if lo[i, j] > 0 else " ○" if hi[i, j] < 0 else ""
            ax.text(j, i, f"{mean[i, j]:.3g}{mark}", ha="center", va="center", fontsize=7)
    for case in result["paper_cases"]:
        i, j = types.index(case["true"]), types.index(case["believed"])
        ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, lw=2.0, ec="k"))
    ax.set_xticks(range(len(types)), names)
    ax.set_yticks(range(len(types)), names)
    ax.set_xlabel("believed θ̄ (prior peaked there)")
    ax.set_ylabel("true θ* of both cars")
    ax.set_title(f"(e,e) − (ne,ne) social value, {mode}\n● interval above 0, ○ below; boxed: the paper's cases")
    fig.colorbar(im, ax=ax, shrink=0.85)
    err = np.array([c["error"] for c in result["cells"]])
    m = np.array([c[mode]["mean_difference"] for c in result["cells"]])
    yerr = np.array(
        [
            [c[mode]["mean_difference"] - c[mode]["ci_low"], c[mode]["ci_high"] - c[mode]["mean_difference"]]
            for c in result["cells"]
        ]
    ).T
    jitter = (np.array([c["true"] for c in result["cells"]]) - np.mean(types)) * 0.04
    bx.errorbar(err + jitter, m, yerr=yerr, fmt="o", ms=4, capsize=2, color="C0", alpha=0.8)
    bx.axhline(0.0, color="k", lw=0.8)
    signed, size = result["trend"][mode]["signed"], result["trend"][mode]["absolute"]
    bx.set_xlabel("belief error θ̄ − θ*")
    bx.set_ylabel("mean difference (95 % interval)")
    bx.set_title(
        f"Spearman ρ against θ̄ − θ*: {signed['rho']:.2f} (p = {signed['p']:.2g})\n"
        f"against |θ̄ − θ*|: {size['rho']:.2f} (p = {size['p']:.2g})"
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def map_table(result: dict[str, Any], mode: str = "integrated") -> str:
    """Markdown: one row per (θ*, θ̄) cell, then the trend."""
    cfg = result["config"]
    lines = [
        f"# Empathy map: (e,e) − (ne,ne) social value over (true θ*, believed θ̄), {mode} rewards",
        "",
        f"{result['episodes']} episodes: {result['x0']} x0 per cell, types {', '.join(f'{t:g}' for t in cfg['types'])}"
        f" × (n, ln); co-state rule, θ-conditioned network seed {cfg['network_seed']}; rollout "
        f"{result['seconds']['rollout']:.1f} s. Command: `{EMPATHY_MAP}`.",
        "",
        "| θ* | θ̄ | mean | 95 % interval | wins / losses / ties | Wilcoxon p | collisions e,e / ne,ne |",
        "| ---: | ---: | ---: | :---: | :---: | ---: | :---: |",
    ]
    for c in result["cells"]:
        s = c[mode]
        paper = " (paper)" if {"true": c["true"], "believed": c["believed"]} in result["paper_cases"] else ""
        lines.append(
            f"| {c['true']:g} | {c['believed']:g}{paper} | {s['mean_difference']:.4g} | [{s['ci_low']:.3g}, "
            f"{s['ci_high']:.3g}] | {s['wins']} / {s['losses']} / {s['ties']} | {s['wilcoxon_p']:.2g} | "
            f"{c['collisions']['e_e']} / {c['collisions']['ne_ne']} |"
        )
    t = result["trend"][mode]
    lines += ["", "Trend over the cells (Spearman):", ""]
    for name in ("signed", "absolute"):
        lines.append(f"- against {name} belief error: ρ = {t[name]['rho']:.3f}, p = {t[name]['p']:.2g}")
    by = ", ".join(f"{e}: {v['mean_difference']:.3g}" for e, v in t["by_error"].items())
    lines += [f"- mean difference by belief error θ̄ − θ*: {by}", ""]
    return "\n".join(lines)


def write_map(out: str | Path, result: dict[str, Any], force: bool = False) -> list[str]:
    """Write the picture, map.json, map.md and (last) config.json into ``out`` (locked; a foreign directory is
    refused)."""
    meta = {"config": result["config"], "game_params": DEFAULT_PARAMS.to_dict(), "versions": versions()}
    with OutputDir(out, EMPATHY_MAP, force) as directory:
        directory.begin([MAP_FIGURE, MAP_JSON, MAP_TABLE], meta)
        directory.write(MAP_FIGURE, map_figure(result))
        directory.write(MAP_JSON, strict_json(result))
        directory.write(MAP_TABLE, map_table(result))
        return directory.finish(meta)


def _cmd(args: argparse.Namespace) -> int:
    config = cli.config_from_args(MapConfig, args)
    try:
        OutputDir(args.out, EMPATHY_MAP, args.force)  # refuse a foreign directory before the work
        t0 = time.perf_counter()
        result = empathy_map(config, progress=not args.no_progress)
        result["seconds"]["total"] = time.perf_counter() - t0
        write_map(args.out, result, args.force)
    except (ValueError, FileNotFoundError, FileExistsError) as err:
        raise CLIError(str(err)) from None
    print(map_table(result))
    print(f"wrote {args.out}/ in {time.perf_counter() - t0:.1f} s")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``empathy-map`` subcommand."""
    p = subparsers.add_parser("empathy-map", help="(e,e) − (ne,ne) over (true θ*, believed θ̄)", description=__doc__)
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("--out", default="results/empathy_map", help="output directory (default: results/empathy_map)")
    p.add_argument("--force", action="store_true", help="write into a non-empty directory another command wrote")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_config_arguments(p, MapConfig)
    p.set_defaults(func=_cmd)
