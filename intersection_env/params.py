"""Constants of the uncontrolled-intersection game, with units.

Everything that the environment, the Nash solver and the agents share about the
game lives in :class:`GameParams`. It is frozen: a value network or a data set
records the ``GameParams`` it was made under (:meth:`GameParams.to_dict`) and is
refused when loaded under different constants.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

__all__ = [
    "ACTION_TYPES",
    "AGENTS",
    "DECISION_FIELDS",
    "DEFAULT_ACTION_GRID",
    "DEFAULT_PARAMS",
    "HELD_OUT_THETA_PAIRS",
    "LAMBDA_VALUES",
    "THETA_LATTICE",
    "THETA_PAIRS",
    "THETA_RANGE",
    "THETA_RESOLUTION",
    "THETA_VALUES",
    "GameParams",
    "mirror_theta_pair",
    "paper_theta_pair",
    "parse_theta_pair",
    "theta_pair",
    "theta_pair_name",
]


@dataclass(frozen=True)
class GameParams:
    """Constants of the two-car intersection game.

    Defaults are the paper's values. Derived quantities are
    properties so that they can never disagree with the fields.
    """

    road_length: float = 70.0
    """R: length of both roads [m]; they cross at R/2."""
    car_length: float = 3.0
    """L: car length [m]."""
    car_width: float = 1.5
    """W: car width [m]."""
    horizon: float = 3.0
    """T: episode horizon [s]."""
    dt: float = 0.05
    """Decision step of the environment and the agents [s]."""
    sigmoid_sharpness: float = 10.0
    """γ: sharpness of the collision sigmoids [1/m]."""
    collision_weight: float = 1e4
    """b: weight of the collision penalty [reward/s]."""
    progress_weight: float = 1e-6
    """α: terminal reward per metre travelled [1/m]."""
    u_min: float = -5.0
    """Lower bound of the admissible acceleration [m/s²]."""
    u_max: float = 10.0
    """Upper bound of the admissible acceleration [m/s²]."""
    v_ref: float = 18.0
    """Speed each car wants back at T [m/s] (terminal reward)."""
    d0_low: float = 15.0
    """Lower bound of the initial positions [m]."""
    d0_high: float = 20.0
    """Upper bound of the initial positions [m]."""
    v0: float = 18.0
    """Initial speed of both cars [m/s]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"GameParams.{f.name} must be a finite number (got {value!r})")
        positive = ("road_length", "car_length", "car_width", "horizon", "dt", "sigmoid_sharpness")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"GameParams.{name} must be > 0 (got {getattr(self, name)!r})")
        if self.collision_weight < 0 or self.progress_weight < 0:
            raise ValueError("GameParams.collision_weight and progress_weight must be >= 0")
        if not self.u_min < self.u_max:
            raise ValueError(f"GameParams needs u_min < u_max (got [{self.u_min}, {self.u_max}])")
        if not self.d0_low <= self.d0_high:
            raise ValueError(f"GameParams needs d0_low <= d0_high (got [{self.d0_low}, {self.d0_high}])")
        steps = self.horizon / self.dt
        if abs(steps - round(steps)) > 1e-9 * max(1.0, steps):
            raise ValueError(
                f"GameParams.horizon must be a whole multiple of dt (got T={self.horizon}, dt={self.dt}, "
                f"T/dt={steps:.6g}); pass e.g. dt=0.05 with T=3.0"
            )

    # ----------------------------------------------------------------- derived
    @property
    def n_steps(self) -> int:
        """Number of decision steps in an episode, T/dt (60 by default)."""
        return round(self.horizon / self.dt)

    @property
    def crossing(self) -> float:
        """R/2: position of the crossing point on each road [m]."""
        return self.road_length / 2.0

    @property
    def zone_exit(self) -> float:
        """R/2 + W/2 + L: a car's rear has left the crossing once its front is past this [m]."""
        return self.crossing + self.car_width / 2.0 + self.car_length

    def zone_entry(self, theta: float) -> float:
        """R/2 − θ·W/2: front position where a car of aggressiveness θ starts to worry [m]."""
        return self.crossing - theta * self.car_width / 2.0

    @property
    def physical_zone(self) -> tuple[float, float]:
        """[R/2 − W/2, R/2 + W/2 + L]: front positions at which a car occupies the crossing [m]."""
        return (self.crossing - self.car_width / 2.0, self.zone_exit)

    # ----------------------------------------------------------- persistence
    def to_dict(self) -> dict[str, float]:
        """All fields as a plain dict (JSON-serialisable)."""
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GameParams:
        """Inverse of :meth:`to_dict`; unknown keys are an error, not ignored."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown GameParams field(s) {unknown}; accepted: {sorted(names)}")
        return cls(**{k: float(v) for k, v in data.items()})

    def mismatch(
        self, other: dict[str, Any] | GameParams, ignore: tuple[str, ...] = ()
    ) -> dict[str, tuple[float, float]]:
        """Fields whose values differ from ``other`` as {name: (ours, theirs)}; empty when equal.

        ``ignore``: field names left out of the comparison.
        """
        theirs = other.to_dict() if isinstance(other, GameParams) else dict(other)
        ours = self.to_dict()
        out = {}
        for k in sorted((set(ours) | set(theirs)) - set(ignore)):
            a, b = ours.get(k, math.nan), theirs.get(k, math.nan)
            if not (isinstance(b, (int, float)) and math.isclose(a, float(b), rel_tol=1e-12, abs_tol=0.0)):
                out[k] = (a, b)
        return out

    def remaining(self, steps_left: int) -> GameParams:
        """The game that is left with ``steps_left`` decision steps to go: horizon ``steps_left``·dt [s].

        Dynamics and rewards do not depend on t, so V(x, t; T) = V(x, 0; T − t): the equilibrium from a
        state at t = k·dt is a solve of ``remaining(n_steps − k)`` from that state.
        """
        return replace(self, horizon=round(steps_left * self.dt, 12))

    def game_mismatch(self, other: dict[str, Any] | GameParams) -> dict[str, tuple[float, float]]:
        """:meth:`mismatch` of the continuous-time game only (leaves out :data:`DECISION_FIELDS`).

        What value networks and Nash data sets must agree on: their values and co-states are
        functions of (x, t) in continuous time, the same whatever step the env and agents decide at.
        """
        return self.mismatch(other, ignore=DECISION_FIELDS)


DECISION_FIELDS: tuple[str, ...] = ("dt",)
"""Fields that set how often the env and agents decide, not the continuous-time game."""

DEFAULT_PARAMS = GameParams()
"""The paper's game."""

THETA_VALUES: dict[str, float] = {"a": 1.0, "na": 5.0}
"""Aggressiveness θ by name: aggressive (a) = 1, non-aggressive (na) = 5."""

LAMBDA_VALUES: dict[str, float] = {"n": 0.1, "ln": 0.5}
"""Rationality λ by name: noisy (n) = 0.1, less noisy (ln) = 0.5."""

THETA_PAIRS: tuple[str, ...] = ("a_a", "a_na", "na_a", "na_na")
"""Names of the paper's θ pairs, car 1 first (the pairs with per-pair networks)."""

THETA_RANGE: tuple[float, float] = (1.0, 5.0)
"""Accepted θ values of a named pair [-]: the interval the paper's two types span, in steps of
:data:`THETA_RESOLUTION`."""

THETA_RESOLUTION: float = 0.001
"""θ values are multiples of this, so that a pair's name ("2.5_3") gives back its values exactly."""


def _check_theta_value(theta: Any, spelling: Any) -> float:
    try:
        value = float(theta)
    except (TypeError, ValueError):
        raise ValueError(f"θ must be a number; got {theta!r} in {spelling!r}") from None
    low, high = THETA_RANGE
    steps = value / THETA_RESOLUTION
    if not (math.isfinite(value) and low <= value <= high and abs(steps - round(steps)) < 1e-6):
        raise ValueError(
            f"θ must be in [{low:g}, {high:g}] in steps of {THETA_RESOLUTION:g}; got {theta!r} in {spelling!r}"
        )
    return round(round(steps) * THETA_RESOLUTION, 9)


def theta_pair_name(theta1: float, theta2: float) -> str:
    """The name of the θ pair (θ1, θ2): ``"a_na"`` when both values have names (:data:`THETA_VALUES`), else the
    numbers, shortest form, such as ``"2_3"`` or ``"1.5_3.5"``; ``ValueError`` outside :data:`THETA_RANGE`."""
    pair = (theta1, theta2)
    t1, t2 = (_check_theta_value(t, pair) for t in pair)
    names = {v: k for k, v in THETA_VALUES.items()}
    if t1 in names and t2 in names:
        return f"{names[t1]}_{names[t2]}"
    return f"{t1:g}_{t2:g}"


def theta_pair(name: str) -> tuple[float, float]:
    """(θ1, θ2) of a θ-pair name: ``"a_na"`` (car 1 aggressive, car 2 not) or numbers such as ``"2_3"``.

    Only the canonical name of a pair (:func:`theta_pair_name`) is accepted: names are keys of files.
    """
    parts = name.split("_") if isinstance(name, str) else []
    if len(parts) == 2:
        try:
            values = tuple(THETA_VALUES[p] if p in THETA_VALUES else float(p) for p in parts)
            if theta_pair_name(*values) == name:
                return values  # type: ignore[return-value]
            canonical = theta_pair_name(*values)
        except ValueError:
            canonical = None
        if canonical is not None:
            raise ValueError(f"theta pair {name!r} is spelled {canonical!r}")
    raise ValueError(
        f"unknown theta pair {name!r}; accepted: {', '.join(THETA_PAIRS)} or two θ in "
        f"[{THETA_RANGE[0]:g}, {THETA_RANGE[1]:g}] such as '2_3' or '1.5_3.5'"
    )


THETA_LATTICE: tuple[str, ...] = tuple(theta_pair_name(a, b) for a in range(1, 6) for b in range(1, 6))
"""The 25 θ pairs of {1, …, 5}², car 1's θ major ("a_a", "a_2", …, "na_na")."""

HELD_OUT_THETA_PAIRS: tuple[str, ...] = ("1.5_3.5", "2.5_2.5", "4.5_1.5")
"""θ pairs off the lattice whose certified equilibria test the θ-conditioned networks."""


def mirror_theta_pair(name: str) -> str:
    """The θ pair with the cars swapped, (θ2, θ1), by name (``"a_na"`` → ``"na_a"``, ``"a_a"`` → ``"a_a"``)."""
    theta1, theta2 = theta_pair(name)
    return theta_pair_name(theta2, theta1)


AGENTS: tuple[str, str] = ("car_1", "car_2")
"""Agent names; ``car_1`` drives the horizontal road (position d1), ``car_2`` the vertical one (d2)."""

ACTION_TYPES: tuple[str, str] = ("continuous", "discrete")
"""Action types of the environment and the policies."""

DEFAULT_ACTION_GRID: tuple[float, ...] = (-5.0, 0.0, 3.0, 7.0, 10.0)
"""Accelerations [m/s²] of the discrete actions: the paper's grid U_d."""


def parse_theta_pair(value: Any) -> tuple[str, tuple[float, float]]:
    """Any spelling of a θ pair as (name, (θ1, θ2)): the one θ parser of every public entry point.

    Accepted: a pair name (``"a_na"``, ``"2_3"``); two names or numbers ``("a", "na")``, ``"a,na"``, ``(1, 5)``,
    ``"1.5,3.5"``, ``"2_3.0"``, each θ in :data:`THETA_RANGE` (1 = a, 5 = na). Anything else is a ValueError
    that says what is accepted.
    """
    accepted = (
        f"a pair name ({', '.join(THETA_PAIRS)}), two names such as ('a', 'na') or 'a,na', "
        f"or two θ in [{THETA_RANGE[0]:g}, {THETA_RANGE[1]:g}] such as (1, 5), '2,3' or '1.5_3.5'"
    )
    if isinstance(value, str):
        text = value.strip()
        if text in THETA_PAIRS:
            return text, theta_pair(text)
        parts = [p.strip() for p in text.replace(" ", ",").replace("_", ",").split(",") if p.strip()]
    elif isinstance(value, (tuple, list)) or hasattr(value, "tolist"):
        parts = list(value.tolist() if hasattr(value, "tolist") else value)
    else:
        raise ValueError(f"theta pair must be {accepted}; got {value!r}")
    if len(parts) != 2:
        raise ValueError(f"theta pair must be {accepted}; got {value!r}")
    numbers = []
    for part in parts:
        if isinstance(part, str) and part in THETA_VALUES:
            numbers.append(THETA_VALUES[part])
            continue
        if isinstance(part, bool):
            raise ValueError(f"theta pair must be {accepted}; got {value!r}")
        try:
            numbers.append(float(part))
        except (TypeError, ValueError):
            raise ValueError(f"theta pair must be {accepted}; got {value!r}") from None
    try:
        name = theta_pair_name(*numbers)
    except ValueError as err:
        raise ValueError(f"theta pair must be {accepted}; got {value!r} ({err})") from None
    return name, theta_pair(name)


def paper_theta_pair(value: Any) -> tuple[str, tuple[float, float]]:
    """:func:`parse_theta_pair` limited to the paper's pairs (:data:`THETA_PAIRS`): what takes per-pair networks.

    A pair of other types is a ValueError that names the four.
    """
    name, pair = parse_theta_pair(value)
    if name not in THETA_PAIRS:
        raise ValueError(
            f"theta pair {name!r} is not one of the paper's pairs ({', '.join(THETA_PAIRS)}), the only ones with "
            "per-pair networks"
        )
    return name, pair
