"""The pictures of the harness, every one written atomically (:func:`save_figure`).

The evaluation's (paper figure numbers in brackets; :func:`evaluation_figures`): each ``plot_*`` function
writes one PNG and returns its path. They read only a :class:`training.evaluation.store.EvalResult` (its
arrays) and the Nash data set, so they can be re-run from saved outputs (``EvalResult.load(out)``).

The study's (:func:`study_figures`): a forest plot of every H1 / H2 comparison, where in (d1, d2) empathy
helps, H3's gain against ΔT and the policies' correct-estimate shares, from the study's analysis.

Figures are built with ``matplotlib.figure.Figure`` (no pyplot state, no backend change for the caller).
"""

from __future__ import annotations

import io
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize, SymLogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import NDArray

from intersection_env.params import DEFAULT_PARAMS, GameParams, theta_pair
from intersection_env.rewards import collision_term
from training.dataset.format import default_data_dir
from training.evaluation.store import EvalResult
from training.io import atomic_write

__all__ = [
    "FIGURE_FILES",
    "STUDY_FIGURE_FILES",
    "evaluation_figures",
    "forest_plot",
    "h3_plot",
    "plot_belief_over_time",
    "plot_collision_term",
    "plot_correct_policy",
    "plot_equilibria",
    "plot_interactions",
    "plot_social_value_heatmap",
    "plot_value_over_time",
    "policy_plot",
    "save_figure",
    "study_figures",
    "where_map",
]

DEFAULT_DATA = default_data_dir()
FIGURES: tuple[str, ...] = (
    "collision_term", "value_over_time", "equilibria", "interactions", "correct_policy_e", "correct_policy_ne",
    "social_value_difference", "belief_over_time",
)  # fmt: skip
"""Names of the pictures :func:`evaluation_figures` may draw (each into ``<name>.png``)."""
FIGURE_FILES: tuple[str, ...] = tuple(f"{name}.png" for name in FIGURES)
_LIMITS = (14.0, 70.0)
_TICKS = (20.0, 40.0, 60.0)
_RIGHT, _WRONG = "#440154", "#fde725"  # viridis' ends: a right estimate purple, a wrong one yellow
_TITLE_Y = 1.0
"""Titles sit just above the axes: a fixed position spares matplotlib measuring the axes for each title."""


def save_figure(fig: Figure, path: Path, dpi: int) -> Path:
    """Write ``fig`` as a PNG at ``path`` atomically (a temporary file in the same directory, then renamed)."""
    atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi))
    return Path(path)


def _zones(ax: Axes, params: GameParams, theta: tuple[float, float]) -> None:
    """Danger zone of each car (hollow) and the physical collision box (solid)."""
    lo, hi = params.physical_zone
    ax.add_patch(Rectangle((lo, lo), hi - lo, hi - lo, color="k", alpha=0.25, lw=0))
    e1, e2 = params.zone_entry(theta[0]), params.zone_entry(theta[1])
    ax.add_patch(Rectangle((e1, e2), hi - e1, hi - e2, fill=False, ec="k", lw=0.8, ls="--"))


def _lines(ax: Axes, xy: NDArray, colour: NDArray, cmap: str, norm: Any, lw: float = 1.0) -> LineCollection:
    """Trajectories xy (S, K, 2) as line segments coloured per trajectory (S,)."""
    segs = [np.column_stack([p[:, 0], p[:, 1]]) for p in xy]
    lc = LineCollection(segs, cmap=cmap, norm=norm, linewidths=lw)
    lc.set_array(np.asarray(colour))
    ax.add_collection(lc)
    return lc


def _figure(
    nrows: int, ncols: int, figsize: tuple[float, float], share: bool = False, **kwargs: Any
) -> tuple[Figure, Any]:
    """A figure of nrows × ncols axes with a fixed layout: margins in inches (0.55 above the first row, for
    two-line titles), a colorbar taking its room from the axes (``fig.colorbar(ax=axes)``). Constrained layout
    measured every tick label and took half the harness's drawing time. ``share``: one x and y range for all,
    tick labels on the outer axes only."""
    w, h = figsize
    fig = Figure(figsize=figsize)
    fig.subplots_adjust(left=0.7 / w, right=1.0 - 0.3 / w, bottom=0.55 / h, top=1.0 - 0.55 / h, wspace=0.3, hspace=0.45)
    axes = fig.subplots(nrows, ncols, sharex=share, sharey=share, **kwargs)
    return fig, axes


def _outer_labels(axes: Any) -> None:
    """Axis and tick labels on the left column and the bottom row only (axes that share their ranges)."""
    for ax in np.ravel(axes):
        ax.label_outer()


def _square(ax: Axes, title: str) -> None:
    ax.set_xlim(*_LIMITS)
    ax.set_ylim(*_LIMITS)
    ax.set_xticks(_TICKS)  # few ticks: each one is several artists to lay out and draw
    ax.set_yticks(_TICKS)
    ax.set_aspect("equal")
    ax.set_xlabel("$d_1$ [m]")
    ax.set_ylabel("$d_2$ [m]")
    ax.set_title(title, fontsize=9, y=_TITLE_Y)


def plot_collision_term(path: Path, params: GameParams = DEFAULT_PARAMS) -> Path:
    """[3a] the collision term C(d1, d2) for (a, a) and (na, na) (drawn once per process and constants: it depends
    on nothing else, and ``evaluate`` writes it for both rules)."""
    png = _collision_term_png(params)
    atomic_write(path, lambda fh: fh.write(png))
    return Path(path)


@lru_cache(maxsize=4)
def _collision_term_png(params: GameParams) -> bytes:
    d = np.linspace(25, 45, 401)
    g1, g2 = np.meshgrid(d, d, indexing="xy")
    fig, axes = _figure(1, 2, figsize=(9, 4))
    for ax, name in zip(axes, ("a_a", "na_na"), strict=True):
        x = np.stack([g1, np.full_like(g1, 18.0), g2, np.full_like(g1, 18.0)], axis=-1)
        c = collision_term(x, theta_pair(name), params)
        half = 0.5 * (d[1] - d[0])
        im = ax.imshow(c, origin="lower", cmap="magma", extent=(d[0] - half, d[-1] + half, d[0] - half, d[-1] + half))
        ax.set_title(f"collision term C, θ = ({name.replace('_', ', ')})", fontsize=9, y=_TITLE_Y)
        ax.set_xlabel("$d_1$ [m]")
        ax.set_ylabel("$d_2$ [m]")
    fig.colorbar(im, ax=axes, shrink=0.8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def _dataset(data_dir: Path | None, theta: str, params: GameParams) -> Any:
    if data_dir is None or not (Path(data_dir) / "manifest.json").is_file():
        return None
    from training.dataset.format import load_split

    try:
        return load_split(data_dir, theta, "test", params)
    except ValueError:
        return None


def plot_value_over_time(path: Path, value_set: Any, data_dir: Path | None, params: GameParams) -> Path | None:
    """[3b] equilibrium value of each car along time, BVP (data set) vs value network, (na, na)."""
    data = _dataset(data_dir, "na_na", params)
    if data is None:
        return None
    fig, axes = _figure(1, 2, figsize=(10, 3.6))
    picks = [0, len(data.case_ids) // 2 + 1]
    for ax, case in zip(axes, picks, strict=True):
        sel = data.case == case
        t, x, v = data.t[sel].astype(np.float64), data.x[sel].astype(np.float64), data.value[sel]
        inside = t < params.horizon - 1e-9
        pairs = list(value_set.theta_pairs)
        p = pairs.index("na_na")
        xx = np.zeros((len(pairs), inside.sum(), 4))
        tt = np.zeros((len(pairs), inside.sum()))
        xx[p], tt[p] = x[inside], t[inside]
        vhat = value_set.values(xx, tt)[p]
        for i, colour in ((0, "tab:blue"), (1, "tab:orange")):
            ax.plot(t, v[:, i], color=colour, label=f"car {i + 1} BVP")
            ax.plot(t[inside], vhat[:, i], color=colour, ls="--", label=f"car {i + 1} network")
        x0 = data.x0[case]
        ax.set_title(f"(na, na), x0 = ({x0[0]:.0f}, {x0[2]:.0f}) m", fontsize=9, y=_TITLE_Y)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("value-to-go V")
        ax.legend(fontsize=7)
    save_figure(fig, path, 110)
    return path


def plot_equilibria(path: Path, result: EvalResult, data_dir: Path | None) -> Path | None:
    """[4] equilibrium trajectories in (d1, d2) coloured by car 1's value: BVP vs value networks.

    The network panels are the complete-information episodes of the sweep (both cars argmax
    Q with the true θ*), so they exist only when ``complete`` is among the empathy settings.
    """
    batch, params = result.batch, result.batch.params
    thetas = [t for t in result.config.thetas if t in ("a_a", "na_na")] or list(result.config.thetas)
    have_complete = "complete" in result.config.empathy
    rows = [r for r in ("bvp", "network") if r == "bvp" or have_complete]
    fig, axes = _figure(len(rows), len(thetas), figsize=(4.2 * len(thetas), 4.0 * len(rows)), squeeze=False, share=True)
    drew = False
    norm = Normalize(-2500.0, 0.0)
    for j, theta in enumerate(thetas):
        th = theta_pair(theta)
        for r, kind in enumerate(rows):
            ax = axes[r, j]
            _zones(ax, params, th)
            if kind == "bvp":
                data = _dataset(data_dir, theta, params)
                if data is None:
                    ax.text(0.5, 0.5, "no data set", transform=ax.transAxes, ha="center")
                    _square(ax, f"BVP equilibria ({theta})")
                    continue
                xy = np.stack(
                    [
                        np.column_stack([data.x[data.case == c, 0], data.x[data.case == c, 2]])
                        for c in range(len(data.case_ids))
                    ]
                )
                v1 = np.array([data.value[data.case == c][0, 0] for c in range(len(data.case_ids))])
                lc = _lines(ax, xy, v1, "viridis", norm)
                _square(ax, f"BVP equilibria, θ* = ({theta.replace('_', ', ')})")
            else:
                sel = [
                    s
                    for s, row in enumerate(result.rows)
                    if row["theta"] == theta
                    and row["empathy"] == "complete"
                    and row["prior"] == result.config.priors[0]
                ]
                xy = batch.states[sel][:, :, [0, 2]]
                lc = _lines(ax, xy, batch.values[sel, 0], "viridis", norm)
                _square(ax, f"value networks (argmax Q), θ* = ({theta.replace('_', ', ')})")
            drew = True
    if not drew:
        return None
    _outer_labels(axes)
    fig.colorbar(lc, ax=axes, shrink=0.7, label="$V_1$ at t = 0")
    save_figure(fig, path, 110)
    return path


def _groups(result: EvalResult) -> list[tuple[str, str]]:
    return [(t, p) for t in result.config.thetas for p in result.config.priors]


def _select(result: EvalResult, theta: str, prior: str, empathy: str) -> list[int]:
    return [
        s for s, r in enumerate(result.rows) if r["theta"] == theta and r["prior"] == prior and r["empathy"] == empathy
    ]


def plot_interactions(path: Path, result: EvalResult, empathies: tuple[str, ...] = ("e_e", "ne_ne")) -> Path | None:
    """[5, 6] interaction trajectories in (d1, d2) per (θ*, prior), one row per empathy setting.

    Colour = social value; a red end marker = physical collision.
    """
    empathies = tuple(e for e in empathies if e in result.config.empathy)
    if not empathies:
        return None
    groups = _groups(result)
    batch = result.batch
    fig, axes = _figure(
        len(empathies),
        len(groups),
        figsize=(3.6 * len(groups), 3.6 * len(empathies)),
        squeeze=False,
        share=True,
    )
    norm = Normalize(-4000.0, 0.0)
    for j, (theta, prior) in enumerate(groups):
        for r, emp in enumerate(empathies):
            ax = axes[r, j]
            sel = _select(result, theta, prior, emp)
            _zones(ax, batch.params, theta_pair(theta))
            lc = _lines(ax, batch.states[sel][:, :, [0, 2]], batch.social_value[sel], "viridis", norm)
            hit = [s for s in sel if batch.collision[s]]
            if hit:
                ax.plot(batch.states[hit, -1, 0], batch.states[hit, -1, 2], "rx", ms=4)
            n_col = len(hit)
            _square(ax, f"{emp}: θ*=({theta.replace('_', ',')}), prior {prior}\n{n_col}/{len(sel)} collisions")
    _outer_labels(axes)
    fig.colorbar(lc, ax=axes, shrink=0.7, label="social value $v_1+v_2$")
    save_figure(fig, path, 100)
    return path


def plot_correct_policy(path: Path, result: EvalResult, empathy: str) -> Path | None:
    """[7, 8] which steps chose the correct policy: trajectory points coloured by whether each car's
    estimate of the other's θ was right (1, purple) or wrong (0, yellow); one row per car."""
    if empathy not in result.config.empathy:
        return None
    groups = _groups(result)
    batch = result.batch
    fig, axes = _figure(2, len(groups), figsize=(3.6 * len(groups), 7.2), squeeze=False, share=True)
    for j, (theta, prior) in enumerate(groups):
        sel = _select(result, theta, prior, empathy)
        true_other = np.array([[1 if theta.split("_")[1] == "na" else 0, 1 if theta.split("_")[0] == "na" else 0]])
        for i in (0, 1):
            ax = axes[i, j]
            pts = batch.states[sel, :-1][:, :, [0, 2]].reshape(-1, 2)
            ok = (batch.other_theta[sel, :, i] == true_other[0, i]).reshape(-1)
            _zones(ax, batch.params, theta_pair(theta))
            for sel_ok, colour in ((~ok, _WRONG), (ok, _RIGHT)):  # markers of a line: half a scatter's drawing time
                ax.plot(pts[sel_ok, 0], pts[sel_ok, 1], ls="", marker="o", ms=1.4, mew=0, color=colour)
            _square(
                ax,
                f"{empathy}, car {i + 1}: θ*=({theta.replace('_', ',')}), prior {prior}\n"
                f"correct {ok.mean():.0%} of steps",
            )
    _outer_labels(axes)
    save_figure(fig, path, 100)
    return path


def plot_social_value_heatmap(path: Path, result: EvalResult, a: str = "e_e", b: str = "ne_ne") -> Path | None:
    """Heat map over x0 of the social-value difference (a − b) per (θ*, prior); symmetric-log colour scale
    (linear within ±10) because a few collisions dominate the differences."""
    if a not in result.config.empathy or b not in result.config.empathy:
        return None
    groups = _groups(result)
    d = np.array(result.config.d_values)
    fig, axes = _figure(1, len(groups), figsize=(3.8 * len(groups), 3.6), squeeze=False, share=True)
    diffs = []
    for theta, prior in groups:
        grid = np.full((d.size, d.size), np.nan)
        va = {
            (r["d1"], r["d2"]): r["social_value"]
            for r in result.rows
            if r["theta"] == theta and r["prior"] == prior and r["empathy"] == a
        }
        vb = {
            (r["d1"], r["d2"]): r["social_value"]
            for r in result.rows
            if r["theta"] == theta and r["prior"] == prior and r["empathy"] == b
        }
        for (d1, d2), v in va.items():
            if (d1, d2) in vb:
                grid[np.searchsorted(d, d2), np.searchsorted(d, d1)] = v - vb[(d1, d2)]
        diffs.append(grid)
    lim = max(1.0, float(np.nanmax(np.abs(np.stack(diffs)))))
    for ax, (theta, prior), grid in zip(axes[0], groups, diffs, strict=True):
        im = ax.imshow(
            grid,
            origin="lower",
            cmap="RdBu",
            norm=SymLogNorm(linthresh=10.0, vmin=-lim, vmax=lim),
            extent=(d[0] - 0.5, d[-1] + 0.5, d[0] - 0.5, d[-1] + 0.5) if d.size > 1 else None,
        )
        belief = "wrong" if theta.split("_") != [prior, prior] else "right"
        ax.set_title(f"θ*=({theta.replace('_', ',')}), prior {prior} ({belief})", fontsize=9, y=_TITLE_Y)
        ax.set_xlabel("$d_1(0)$ [m]")
        ax.set_ylabel("$d_2(0)$ [m]")
    _outer_labels(axes)
    fig.colorbar(im, ax=axes, shrink=0.8, label=f"social value {a} − {b}")
    save_figure(fig, path, 110)
    return path


def plot_belief_over_time(path: Path, result: EvalResult) -> Path | None:
    """Belief over time: probability the common belief gives each car's true θ, per (θ*, prior),
    averaged over x0, for (e, e) and (ne, ne) (the belief is common, the actions differ)."""
    groups = _groups(result)
    batch = result.batch
    t = np.arange(batch.beliefs.shape[1]) * batch.params.dt
    fig, axes = _figure(1, len(groups), figsize=(3.8 * len(groups), 3.2), squeeze=False, share=True)
    for ax, (theta, prior) in zip(axes[0], groups, strict=True):
        th1, th2 = theta.split("_")
        rows1 = [0, 1] if th1 == "a" else [2, 3]
        cols2 = [0, 1] if th2 == "a" else [2, 3]
        for emp, style in (("e_e", "-"), ("ne_ne", "--")):
            sel = _select(result, theta, prior, emp)
            if not sel:
                continue
            p = batch.beliefs[sel]
            p1 = p[:, :, rows1, :].sum(axis=(2, 3)).mean(axis=0)
            p2 = p[:, :, :, cols2].sum(axis=(2, 3)).mean(axis=0)
            ax.plot(t, p1, "tab:blue", ls=style, label=f"{emp}: Pr(θ1 true)")
            ax.plot(t, p2, "tab:orange", ls=style, label=f"{emp}: Pr(θ2 true)")
        ax.set_ylim(0, 1)
        ax.set_xlabel("t [s]")
        ax.set_title(f"θ*=({theta.replace('_', ',')}), prior {prior}", fontsize=9, y=_TITLE_Y)
    axes[0, 0].set_ylabel("mean belief in the truth")
    _outer_labels(axes)
    axes[0, -1].legend(fontsize=6)
    save_figure(fig, path, 110)
    return path


def evaluation_figures(
    result: EvalResult, out: Path, value_set: Any = None, data_dir: Path | None = DEFAULT_DATA
) -> dict[str, Path]:
    """Write every picture into ``out``; returns {name: path} of those that were drawn."""
    out = Path(out)
    params = result.batch.params
    path = {name: out / file for name, file in zip(FIGURES, FIGURE_FILES, strict=True)}
    figs: dict[str, Path | None] = {
        "collision_term": plot_collision_term(path["collision_term"], params),
        "value_over_time": plot_value_over_time(path["value_over_time"], value_set, data_dir, params)
        if value_set is not None
        else None,
        "equilibria": plot_equilibria(path["equilibria"], result, data_dir),
        "interactions": plot_interactions(path["interactions"], result),
        "correct_policy_e": plot_correct_policy(path["correct_policy_e"], result, "e_e"),
        "correct_policy_ne": plot_correct_policy(path["correct_policy_ne"], result, "ne_ne"),
        "social_value_difference": plot_social_value_heatmap(path["social_value_difference"], result),
        "belief_over_time": plot_belief_over_time(path["belief_over_time"], result),
    }
    return {k: v for k, v in figs.items() if v is not None}


# ----------------------------------------------------------------------------- the study's pictures
STUDY_FIGURES: dict[str, str] = {
    "forest": "forest.png",
    "where_empathy_helps": "where_empathy_helps.png",
    "h3_delta_T": "h3_delta_T.png",
    "correct_policy": "correct_policy.png",
}
"""The study's pictures by name, and their files."""
STUDY_FIGURE_FILES: tuple[str, ...] = tuple(STUDY_FIGURES.values())
_MODE_LABEL = {"integrated": "integrated (game value)", "sampled": "sampled (paper's simulation)"}


def _seed_label(seed: Any) -> str:
    return "pooled" if seed == "pooled" else f"seed {seed}"


def forest_plot(result: dict[str, Any], config: Any) -> Figure:
    """(e,e) − (ne,ne) mean social value with its bootstrap 95 % interval per case, seed and pooled."""
    rows = [c for c in result["h1_h2"] if c["speed"] == "all"]
    cases = list(dict.fromkeys((c["theta"], c["prior"], c["hypothesis"]) for c in rows))
    cases.sort(key=lambda c: c[2])  # H1 first
    seeds = config.seed_keys()
    fig = Figure(figsize=(9, 0.5 + 0.32 * max(1, len(cases)) * len(seeds)))
    axes = fig.subplots(1, 2, sharey=True)
    for ax, mode in zip(axes, ("integrated", "sampled"), strict=True):
        labels, y = [], 0
        for theta, prior, hyp in cases:
            for seed in seeds:
                c = next(
                    r
                    for r in rows
                    if r["theta"] == theta and r["prior"] == prior and r["mode"] == mode and r["seed"] == seed
                )
                headline = seed == config.headline_seed
                ax.errorbar(
                    c["mean_difference"],
                    -y,
                    xerr=[[c["mean_difference"] - c["ci_low"]], [c["ci_high"] - c["mean_difference"]]],
                    fmt="D" if headline else "o",
                    color="k" if headline else "tab:blue",
                    ms=4,
                    capsize=2,
                )
                labels.append(f"{hyp} θ*={theta} p0={prior} {_seed_label(seed)}")
                y += 1
        ax.axvline(0, color="grey", lw=0.8)
        ax.set_yticks([-k for k in range(len(labels))], labels, fontsize=7)
        ax.set_xlabel("mean (e,e) − (ne,ne) social value, 95 % CI")
        ax.set_title(_MODE_LABEL[mode], fontsize=9, y=_TITLE_Y)
        ax.set_xscale("symlog", linthresh=10)
    fig.tight_layout()
    return fig


def where_map(result: dict[str, Any], config: Any) -> Figure:
    """Mean (e,e) − (ne,ne) per (d1, d2) cell for each wrong-belief setting; dots: the sign of every seed agrees."""
    keys = list(result["maps"])
    fig = Figure(figsize=(4.2 * max(1, len(keys) // 2), 7.4))
    axes = np.atleast_2d(fig.subplots(2, max(1, len(keys) // 2), squeeze=False))
    d = np.asarray(config.d_values)
    step = d[1] - d[0] if d.size > 1 else 1.0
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
        ax.set_title(f"θ*={theta}, p0={prior}, {mode}", fontsize=8, y=_TITLE_Y)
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
            for n_seed, seed in enumerate(config.seed_keys()):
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
                    label=f"{_seed_label(seed)}, {mode}",
                )
        ax.set_xscale("log")
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_xlabel("decision / belief-update interval ΔT [s]")
        ax.set_ylabel("Δv̄_ΔT = mean (e,e) − (ne,ne)")
        ax.set_title(f"θ*={theta}, prior {prior}", fontsize=9, y=_TITLE_Y)
        ax.legend(fontsize=5)
    fig.tight_layout()
    return fig


def policy_plot(result: dict[str, Any], config: Any) -> Figure:
    """Correct-estimate share of the leader and the trailer per setting (pooled over seeds)."""
    rows = [r for r in result["policies"]["rows"] if r["seed"] == config.headline_seed]
    fig = Figure(figsize=(8, 3.4))
    ax = fig.subplots()
    x = np.arange(len(rows))
    ax.bar(x - 0.2, [r["leader_correct"] for r in rows], 0.4, label="leader")
    ax.bar(x + 0.2, [r["trailer_correct"] for r in rows], 0.4, label="trailer")
    ax.set_xticks(x, [f"{r['theta']}/p0 {r['prior']}\n{r['empathy']} ({r['belief']})" for r in rows], fontsize=6)
    ax.set_ylabel("share of steps with the correct estimate")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=7)
    where = "pooled over seeds" if config.headline_seed == "pooled" else f"seed {config.headline_seed}"
    ax.set_title(f"correct policy by who passes first ({where}, {config.dt:g} s)", fontsize=9, y=_TITLE_Y)
    fig.tight_layout()
    return fig


def study_figures(result: dict[str, Any], config: Any, out: Path) -> dict[str, Path]:
    """Write the study's pictures into ``out``; returns {name: path}."""
    draw = {"forest": forest_plot, "where_empathy_helps": where_map, "h3_delta_T": h3_plot}
    draw["correct_policy"] = policy_plot
    return {name: save_figure(draw[name](result, config), Path(out) / file, 90) for name, file in STUDY_FIGURES.items()}
