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
    "LAMBDA_VALUES",
    "THETA_PAIRS",
    "THETA_VALUES",
    "GameParams",
    "mirror_theta_pair",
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
"""Names of the θ pairs, car 1 first."""


def theta_pair(name: str) -> tuple[float, float]:
    """(θ1, θ2) of a θ-pair name such as ``"a_na"`` (car 1 aggressive, car 2 not)."""
    if name not in THETA_PAIRS:
        raise ValueError(f"unknown theta pair {name!r}; accepted: {', '.join(THETA_PAIRS)}")
    first, second = name.split("_")
    return (THETA_VALUES[first], THETA_VALUES[second])


def theta_pair_name(theta1: float, theta2: float) -> str:
    """Inverse of :func:`theta_pair` for the paper's θ values (1 and 5)."""
    names = {v: k for k, v in THETA_VALUES.items()}
    try:
        return f"{names[float(theta1)]}_{names[float(theta2)]}"
    except KeyError:
        raise ValueError(f"theta pair ({theta1}, {theta2}) has no name; named values are {THETA_VALUES}") from None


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
    """Any spelling of a named θ pair as (name, (θ1, θ2)): the one θ parser of every public entry point.

    Accepted: a pair name ``"a_na"``; two names ``("a", "na")`` or ``"a,na"``; two numbers
    ``(1, 5)`` or ``"1,5"`` (θ values that have names: 1 = a, 5 = na). Anything else is a
    ValueError that says what is accepted.
    """
    accepted = (
        f"a pair name ({', '.join(THETA_PAIRS)}), two names such as ('a', 'na') or 'a,na', "
        f"or two numbers from {sorted(THETA_VALUES.values())} such as (1, 5)"
    )
    if isinstance(value, str):
        text = value.strip()
        if text in THETA_PAIRS:
            return text, theta_pair(text)
        parts = [p.strip() for p in text.replace(" ", ",").split(",") if p.strip()]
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
        try:
            numbers.append(float(part))
        except (TypeError, ValueError):
            raise ValueError(f"theta pair must be {accepted}; got {value!r}") from None
    try:
        name = theta_pair_name(*numbers)
    except ValueError:
        raise ValueError(f"theta pair must be {accepted}; got {value!r}") from None
    return name, theta_pair(name)
