"""The one configuration of the harness (``evaluate`` and ``study``) and its presets.

An :class:`EvalConfig` is everything that defines a run: the interaction space (x0 grid × speeds, true θ*,
common priors, empathy settings), the agents (λ, ε, action grid), the network sets (shipped seeds or a
directory), the decision steps (the main ΔT and the further ΔT of H3), the closed-loop check and the
statistics (bootstrap, tie tolerance, α). :data:`PRESETS` names the runs the commands make:

- ``paper``: the paper's evaluation, 36 x0 on {15, …, 20}² m at 18 m/s, every empathy setting, one network
  set (``python -m training evaluate``; the default ``EvalConfig()``);
- ``paper_small``: the same on 9 x0 (``evaluate --quick``);
- ``dense``: the study, 21² x0 at 16, 18 and 20 m/s, three network seeds, H3 at ΔT ∈ {0.01, 0.25, 1} s,
  the closed loop at 0.01 and 0.05 s (``python -m training study``);
- ``quick``: the study on 36 x0 at 18 m/s, two seeds (``study --quick``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agents.decision import DECISION_RULES, DEFAULT_DECISION_RULE, check_decision_rule
from agents.hypotheses import EMPATHY_PAIRS, PRIOR_NAMES, empathy_pair, hypothesis_set
from agents.q_values import check_grid
from agents.rollout import Scenario
from intersection_env.game import REWARD_MODES
from intersection_env.params import DEFAULT_ACTION_GRID, DEFAULT_PARAMS, paper_theta_pair, theta_pair
from training.cli import THETA_HELP, non_negative_int, option, positive_int

__all__ = [
    "PRESETS",
    "REPORT_MODES",
    "WRONG",
    "EvalConfig",
    "add_run_flags",
    "build_scenarios",
    "grid",
    "rule_runs",
]

REPORT_MODES: tuple[str, ...] = ("integrated", *(m for m in REWARD_MODES if m != "integrated"))
"""The game's reward modes (:data:`intersection_env.game.REWARD_MODES`) in the order the harness reports every
social value, the study's headline first: "integrated" ∫ f over each step (the game's value, comparable across
ΔT), "sampled" dt·f(x_k, u_k) per step (the paper's simulation)."""

WRONG = (("a_a", "na"), ("na_na", "a"))
"""The wrong-belief settings (θ*, common prior) of H1 and H3."""


def grid(lo: float, hi: float, step: float) -> tuple[float, ...]:
    """lo, lo + step, …, hi (rounded to 10 decimals)."""
    return tuple(float(v) for v in np.round(np.arange(lo, hi + step / 2, step), 10))


def _unique(name: str, values: Iterable[Any]) -> tuple[Any, ...]:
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


def _numbers(name: str, values: Iterable[Any]) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite numbers (got {list(out)!r})")
    return out


@dataclass(frozen=True)
class EvalConfig:
    """One run of the harness (written to ``config.json``); the defaults are the paper's evaluation."""

    seeds: tuple[int, ...] = option(
        (0,), "shipped network seeds (0: the default set)", type=non_negative_int, metavar="K"
    )
    """Shipped value-network seeds (:func:`agents.value_net.seed_model_dir`; 0 = the default set)."""
    models: str | None = option(None, "directory of value networks <pair>.pt", shown="the shipped ones")
    """Directory of value networks ``<pair>.pt`` used instead of the shipped set (needs a single seed, its label)."""
    decision_rule: str = DEFAULT_DECISION_RULE
    """How the cars act (:mod:`agents.decision`): ``"costate"`` (clip(λ̂[v]/2) of the co-state networks, continuous
    actions) or ``"value"`` (the paper's argmax over ``action_grid`` of dt·f + V̂(x⁺))."""
    costate_models: str | None = option(None, "directory of co-state networks <pair>.pt", shown="the shipped ones")
    """Directory of co-state networks ``<pair>.pt`` used instead of the shipped set (needs a single seed)."""
    d_values: tuple[float, ...] = option(
        (15.0, 16.0, 17.0, 18.0, 19.0, 20.0), "initial positions [m] of both cars", metavar="D", shown="15 16 ... 20"
    )
    """Initial positions [m] of both cars; x0 runs over d_values² × speeds."""
    speeds: tuple[float, ...] = (DEFAULT_PARAMS.v0,)
    """Initial speeds [m/s], the same for both cars."""
    thetas: tuple[str, ...] = option(
        ("a_a", "na_na"), f"true θ* pairs, car 1 first: {THETA_HELP}", type=str, flag="--theta", metavar="T"
    )
    """True θ* pairs (car 1 first), any spelling :func:`intersection_env.params.parse_theta_pair` accepts;
    stored as names. H1 / H2 speak of the same-type pairs a_a and na_na."""
    priors: tuple[str, ...] = option(
        PRIOR_NAMES, f"common priors from {', '.join(PRIOR_NAMES)}", flag="--prior", metavar="PRIOR"
    )
    """Common priors p0 (names of :data:`agents.hypotheses.PRIOR_NAMES`)."""
    empathy: tuple[str, ...] = option(
        tuple(EMPATHY_PAIRS),
        f"empathy settings from {', '.join(EMPATHY_PAIRS)} or mode pairs such as e,ne",
        metavar="SETTING",
        shown="all",
    )
    """Empathy settings (names of :data:`agents.hypotheses.EMPATHY_PAIRS`); H1 / H2 need ``e_e`` and ``ne_ne``."""
    hypotheses: str = option(
        "paper",
        "the belief's type set: paper, lattice (θ ∈ {1, …, 5} × {n, ln}) or θ,θ,…[/λ,…]; beyond the paper's four "
        "θ pairs the cars plan with the θ-conditioned networks",
        metavar="SET",
    )
    """The types each car's belief ranges over (:func:`agents.hypotheses.hypothesis_set`); the true θ* must be in it."""
    lam: tuple[str, str] = ("ln", "ln")
    """True rationality λ* of the two cars."""
    epsilon: float = option(0.05, "belief mixing weight in [0, 1]", metavar="EPS")
    """Mixing weight ε of the belief update."""
    action_grid: tuple[float, ...] = option(
        DEFAULT_ACTION_GRID,
        f"acceleration grid [m/s²] in [{DEFAULT_PARAMS.u_min:g}, {DEFAULT_PARAMS.u_max:g}]",
        flag="--grid",
        metavar="U",
    )
    """Acceleration grid U_d of both cars [m/s²]."""
    tie_tolerance: float = 1e-6
    """Two social values closer than this (absolute) are a tie."""
    dt: float = DEFAULT_PARAMS.dt
    """Decision step [s] of H1 / H2 and the policies (the env's)."""
    h3_dts: tuple[float, ...] = ()
    """Further decision / belief-update intervals ΔT [s] of H3 (run for the wrong-belief settings; none: no H3)."""
    h3_speeds: tuple[float, ...] | None = None
    """Initial speeds of the H3 runs (None: ``speeds``); H3 at ``dt`` uses the same subset of x0."""
    n_boot: int = 2000
    """Bootstrap resamples of each interval."""
    rng_seed: int = 20260613
    """Seed of the bootstrap generators (comparison k uses ``default_rng([rng_seed, k])``)."""
    alpha: float = 0.05
    """Family-wise error rate of the verdicts (Holm over the run's hypothesis tests)."""
    closed_loop_dts: tuple[float, ...] = ()
    """Decision steps [s] of the closed-loop check of the networks (none: no closed loop)."""
    closed_loop_grid_step: float = 0.1
    """Step [m/s²] of the closed loop's grid over [u_min, u_max]."""
    closed_loop_seeds: tuple[int, ...] = (0,)
    """Network seeds of the closed loop (default the shipped default set, the one ``closed-loop`` checks)."""
    workers: int = option(1, "rollout worker processes (1: in this process)", type=positive_int, metavar="N")
    """Worker processes of the engine (1: in this process)."""
    plots: bool = option(True, "write the pictures and report.md")
    """Write the pictures and report.md (``evaluate``; the study always draws its pictures)."""

    def __post_init__(self) -> None:
        seeds = _unique("seeds", self.seeds)
        if not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0 for s in seeds):
            raise ValueError(f"seeds must be non-negative integers (got {list(seeds)!r})")
        check_decision_rule(self.decision_rule)
        if self.costate_models is not None and len(seeds) != 1:
            raise ValueError(f"costate_models (a network directory) needs a single seed (got seeds {list(seeds)!r})")
        if self.models is not None and len(seeds) != 1:
            raise ValueError(f"models (a network directory) needs a single seed (got seeds {list(seeds)!r})")
        d_values = _unique("d_values", _numbers("d_values", self.d_values))
        speeds = _unique("speeds", _numbers("speeds", self.speeds))
        thetas = _unique("thetas", (_named("thetas", paper_theta_pair, t) for t in self.thetas))
        priors = _unique("priors", self.priors)
        if any(p not in PRIOR_NAMES for p in priors):
            raise ValueError(f"priors must be names from {PRIOR_NAMES} (got {list(priors)!r})")
        try:
            hyp = hypothesis_set(self.hypotheses)
        except (TypeError, ValueError) as err:
            raise ValueError(f"hypotheses: {err}") from None
        outside = [t for t in thetas if not set(theta_pair(t)) <= set(hyp.thetas)]
        if outside:
            raise ValueError(f"thetas {outside} are not types of the hypothesis set {self.hypotheses!r} ({hyp.thetas})")
        modes = (tuple(m.strip() for m in e.split(",")) if isinstance(e, str) and "," in e else e for e in self.empathy)
        empathy = _unique("empathy", (_named("empathy", empathy_pair, e) for e in modes))
        bad = [e for e in empathy if e not in EMPATHY_PAIRS]
        if bad:
            raise ValueError(f"empathy must be settings from {list(EMPATHY_PAIRS)} (got {bad!r})")
        try:
            action_grid = tuple(float(u) for u in check_grid(self.action_grid, DEFAULT_PARAMS))
        except ValueError as err:
            raise ValueError(f"action_grid: {err}") from None
        if not (isinstance(self.epsilon, (int, float)) and 0.0 <= self.epsilon <= 1.0):
            raise ValueError(f"epsilon must be in [0, 1] (got {self.epsilon})")
        h3_dts = tuple(float(d) for d in self.h3_dts)
        for dt in (self.dt, *h3_dts, *self.closed_loop_dts):
            replace(DEFAULT_PARAMS, dt=dt)  # must divide the horizon
        if self.dt in h3_dts or len(set(h3_dts)) != len(h3_dts):
            raise ValueError(f"h3_dts must be distinct and not include dt = {self.dt} (got {self.h3_dts!r})")
        if self.h3_speeds is not None and (not self.h3_speeds or not set(self.h3_speeds) <= set(speeds)):
            raise ValueError(f"h3_speeds must be a non-empty subset of speeds {speeds} (got {self.h3_speeds!r})")
        if not (isinstance(self.n_boot, int) and self.n_boot >= 1) or not 0.0 < self.alpha < 1.0:
            raise ValueError(f"n_boot must be an integer ≥ 1 and alpha in (0, 1) (got {self.n_boot!r}, {self.alpha!r})")
        if not (isinstance(self.workers, int) and 1 <= self.workers <= 8):
            raise ValueError(f"workers must be an integer in 1..8 (got {self.workers!r})")
        values = {"seeds": tuple(int(s) for s in seeds), "d_values": d_values, "speeds": speeds, "thetas": thetas}
        values.update(priors=priors, empathy=empathy, action_grid=action_grid, lam=tuple(self.lam), h3_dts=h3_dts)
        values.update(closed_loop_dts=tuple(self.closed_loop_dts), closed_loop_seeds=tuple(self.closed_loop_seeds))
        if self.h3_speeds is not None:
            values["h3_speeds"] = tuple(float(v) for v in self.h3_speeds)
        for name, value in values.items():
            object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ presets
    @classmethod
    def preset(cls, name: str, **overrides: Any) -> EvalConfig:
        """The configuration of preset ``name`` (a key of :data:`PRESETS`) with ``overrides`` applied."""
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {', '.join(PRESETS)} (got {name!r})")
        return cls(**{**PRESETS[name], **overrides})

    def preset_name(self) -> str | None:
        """The preset this configuration is (``workers`` aside), or None for a custom one."""
        return next((n for n in PRESETS if replace(self, workers=1) == EvalConfig.preset(n, workers=1)), None)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EvalConfig:
        """Inverse of :meth:`to_dict`; keys that are not fields are ignored (an older run's ``v0`` is its speed)."""
        names = {f.name for f in fields(cls)}
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in names}
        if "speeds" not in kwargs and "v0" in data:
            kwargs["speeds"] = (data["v0"],)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    # ------------------------------------------------------------------ the space
    @property
    def v0(self) -> float:
        """The initial speed [m/s] of a single-speed configuration (``ValueError`` with several speeds)."""
        if len(self.speeds) != 1:
            raise ValueError(f"this configuration has several initial speeds {self.speeds}, not one v0")
        return self.speeds[0]

    @property
    def h3_speed_values(self) -> tuple[float, ...]:
        return self.speeds if self.h3_speeds is None else self.h3_speeds

    def x0(self, dt: float | None = None) -> NDArray[np.float64]:
        """(N, 3) rows (d1, d2, v) of the x0 grid at decision step ``dt`` (None: ``self.dt``; the H3 steps use
        ``h3_speeds``), speed slowest, then d1, then d2."""
        speeds = self.speeds if dt is None or dt == self.dt else self.h3_speed_values
        return np.array([(d1, d2, v) for v in speeds for d1 in self.d_values for d2 in self.d_values])

    def h3_mask(self) -> NDArray[np.bool_]:
        """(N,) the x0 of :meth:`x0` that H3 uses (its speeds)."""
        return np.isin(self.x0()[:, 2], self.h3_speed_values)

    def settings(self) -> list[tuple[str, str]]:
        """(θ*, prior) of the run, θ* slowest."""
        return [(th, p) for th in self.thetas for p in self.priors]

    def hypothesis_settings(self) -> list[tuple[str, str]]:
        """The (θ*, prior) of H1 / H2: same-type θ* (a_a, na_na) when the run has both (e,e) and (ne,ne)."""
        if not {"e_e", "ne_ne"} <= set(self.empathy):
            return []
        return [(th, p) for th, p in self.settings() if th in ("a_a", "na_na")]

    def seed_keys(self) -> list[int | str]:
        """The network sets each comparison is made for: every seed, and ``"pooled"`` (the per-x0 mean over the
        seeds) when there are several."""
        return [*self.seeds, "pooled"] if len(self.seeds) > 1 else list(self.seeds)

    @property
    def headline_seed(self) -> int | str:
        """The key of :meth:`seed_keys` a summary shows: ``"pooled"``, or the single seed."""
        return self.seed_keys()[-1]


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "paper_small": {"d_values": (15.0, 17.5, 20.0), "empathy": ("e_e", "ne_ne", "complete")},
    "dense": {
        "seeds": (0, 1, 2),
        "d_values": grid(15.0, 20.0, 0.25),
        "speeds": (16.0, 18.0, 20.0),
        "empathy": ("e_e", "ne_ne"),
        "h3_dts": (0.01, 0.25, 1.0),
        # the paper's 18 m/s: ΔT = 0.01 s has 300 steps, and all three speeds would triple the longest runs
        "h3_speeds": (18.0,),
        "closed_loop_dts": (0.01, 0.05),
        "workers": 2,
    },
}
"""Named configurations: {name: the fields that differ from ``EvalConfig()``}."""
PRESETS["quick"] = {
    **PRESETS["dense"],
    "seeds": (0, 1),
    "d_values": grid(15.0, 20.0, 1.0),
    "speeds": (18.0,),
    "n_boot": 500,
    "closed_loop_dts": (0.05,),
}


def build_scenarios(
    config: EvalConfig, settings: list[tuple[str, str]] | None = None, dt: float | None = None
) -> tuple[list[Scenario], list[dict[str, Any]]]:
    """The scenarios of ``settings`` (default every (θ*, prior) of the run) at decision step ``dt``, and a label
    dict (d1, d2, prior, theta, empathy) for each, in the same order: setting, empathy, then x0 (:meth:`x0`)."""
    scenarios, labels = [], []
    x0 = config.x0(dt)
    hyp = hypothesis_set(config.hypotheses)
    for theta, prior in config.settings() if settings is None else settings:
        th = tuple(theta.split("_"))
        for emp in config.empathy:
            for d1, d2, v in x0:
                scenarios.append(Scenario((d1, v, d2, v), prior, th, config.lam, EMPATHY_PAIRS[emp], hypotheses=hyp))
                labels.append({"d1": float(d1), "d2": float(d2), "prior": prior, "theta": theta, "empathy": emp})
    return scenarios, labels


def rule_runs(choice: str, out: str | Path) -> list[tuple[str, Path]]:
    """(decision rule, output directory) of each run of a ``--decision-rule`` choice (a rule or ``both``): the
    default rule's run fills ``out``; with both rules the other one goes to ``<out>/<rule>``."""
    if choice == "both":
        rules = (DEFAULT_DECISION_RULE, *[r for r in DECISION_RULES if r != DEFAULT_DECISION_RULE])
        return [(r, Path(out) if r == DEFAULT_DECISION_RULE else Path(out) / r) for r in rules]
    return [(check_decision_rule(choice), Path(out))]


def add_run_flags(
    parser: Any, default_out: str, kind: str, quick_help: str, progress_help: str = "no progress bar"
) -> None:
    """The flags ``evaluate`` and ``study`` share: ``--out``, ``--force``, ``--quick``, ``--no-progress``,
    ``--decision-rule``."""
    parser.add_argument(
        "--decision-rule",
        choices=(*DECISION_RULES, "both"),
        default="both",
        help=f"how the cars act: costate (clip(λ̂[v]/2) of the co-state networks, the equilibrium's own control), "
        f"value (the paper's argmax over the grid of dt·f + V̂(x⁺)), or both: the {DEFAULT_DECISION_RULE} run in "
        "--out, the other in <out>/value (default: both)",
    )
    parser.add_argument("--out", default=default_out, help=f"output directory (default: {default_out})")
    parser.add_argument(
        "--force", action="store_true", help=f"write into a non-empty directory no {kind} wrote (nothing removed)"
    )
    parser.add_argument("--quick", action="store_true", help=quick_help)
    parser.add_argument("--no-progress", action="store_true", help=progress_help)
