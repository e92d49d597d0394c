"""The hypothesis grid β = (θ, λ) of one car and the priors over both cars.

Order of one car's hypotheses (index b, fixed; ties in every estimate break by it)::

    b = 0: (a, n)    b = 1: (a, ln)    b = 2: (na, n)    b = 3: (na, ln)

so ``b = 2·θ_index + λ_index`` with θ_index 0 = a (θ = 1), 1 = na (θ = 5) and
λ_index 0 = n (λ = 0.1), 1 = ln (λ = 0.5). A joint table p(β1, β2) has shape (4, 4):
rows car 1, columns car 2. The θ pair of cell (b1, b2) is
``THETA_PAIRS[2·(b1 // 2) + b2 // 2]``, i.e. the θ-pair order ``a_a, a_na, na_a, na_na``
of :mod:`intersection_env.params`.

That is the paper's set. :class:`HypothesisSet` makes it configurable: T aggressiveness values and L
rationalities per car, B = T·L hypotheses ``b = θ_index·L + λ_index``, a joint table (B, B) and T² θ pairs
``θ1_index·T + θ2_index``; :data:`PAPER_HYPOTHESES` is the set above, and every function here and in
:mod:`agents.belief` gives the same numbers for it as for the paper's tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from intersection_env.params import LAMBDA_VALUES, THETA_PAIRS, THETA_VALUES, parse_theta_pair, theta_pair_name

__all__ = [
    "BETAS",
    "BETA_NAMES",
    "EMPATHY_MODES",
    "EMPATHY_PAIRS",
    "LAMBDA_GRID",
    "LAMBDA_NAMES",
    "PAPER_HYPOTHESES",
    "PRIOR_NAMES",
    "THETA_NAMES",
    "HypothesisSet",
    "beta_index",
    "check_prior",
    "empathy_pair",
    "hypothesis_set",
    "pair_index",
    "prior",
]

THETA_NAMES: tuple[str, str] = ("a", "na")
"""θ names by θ index (0 = aggressive, 1 = non-aggressive)."""
LAMBDA_NAMES: tuple[str, str] = ("n", "ln")
"""λ names by λ index (0 = noisy, 1 = less noisy)."""
LAMBDA_GRID: NDArray[np.float64] = np.array([LAMBDA_VALUES[n] for n in LAMBDA_NAMES])
"""λ values by λ index, (0.1, 0.5)."""
BETAS: tuple[tuple[str, str], ...] = tuple((th, lam) for th in THETA_NAMES for lam in LAMBDA_NAMES)
"""One car's hypotheses (θ name, λ name) in the fixed order (a,n), (a,ln), (na,n), (na,ln)."""
BETA_NAMES: tuple[str, ...] = tuple(f"{th},{lam}" for th, lam in BETAS)
"""``"θ,λ"`` labels of :data:`BETAS`, e.g. for table headers."""
PRIOR_NAMES: tuple[str, str] = ("na", "a")
"""Named priors: p0^na believes both cars non-aggressive, p0^a both aggressive."""

EMPATHY_MODES: tuple[str, str, str] = ("e", "ne", "complete")
"""How one car estimates: empathetic (e), non-empathetic (ne), or complete information (knows θ*)."""
EMPATHY_PAIRS: dict[str, tuple[str, str]] = {
    "e_e": ("e", "e"),
    "ne_ne": ("ne", "ne"),
    "e_ne": ("e", "ne"),
    "ne_e": ("ne", "e"),
    "complete": ("complete", "complete"),
}
"""Empathy settings of both cars by name: estimation mode of (car 1, car 2)."""

_BELIEVED = 0.8  # Pr(believed θ) of a named prior
_LESS_NOISY = 0.8  # Pr(λ = ln) of a named prior

assert set(THETA_NAMES) == set(THETA_VALUES) and set(LAMBDA_NAMES) == set(LAMBDA_VALUES)
assert tuple(f"{a}_{b}" for a in THETA_NAMES for b in THETA_NAMES) == THETA_PAIRS


def beta_index(theta: str, lam: str = "ln") -> int:
    """Index b of the hypothesis (θ name, λ name) in :data:`BETAS`."""
    if theta not in THETA_NAMES:
        raise ValueError(f"unknown theta {theta!r}; accepted: {', '.join(THETA_NAMES)}")
    if lam not in LAMBDA_NAMES:
        raise ValueError(f"unknown lambda {lam!r}; accepted: {', '.join(LAMBDA_NAMES)}")
    return 2 * THETA_NAMES.index(theta) + LAMBDA_NAMES.index(lam)


def pair_index(theta_index_1: ArrayLike, theta_index_2: ArrayLike) -> NDArray[np.intp]:
    """Index into :data:`THETA_PAIRS` of (θ index of car 1, θ index of car 2), any shape."""
    return 2 * np.asarray(theta_index_1, dtype=np.intp) + np.asarray(theta_index_2, dtype=np.intp)


def _named_prior(believed: str) -> NDArray[np.float64]:
    p_theta = np.array([_BELIEVED if th == believed else 1.0 - _BELIEVED for th in THETA_NAMES])
    p_lam = np.array([1.0 - _LESS_NOISY, _LESS_NOISY])
    per_car = np.outer(p_theta, p_lam).ravel()  # order (θ major, λ minor) = BETAS
    return np.outer(per_car, per_car)


def check_prior(table: ArrayLike, size: int = 4) -> NDArray[np.float64]:
    """Validate a joint prior table and return it as a float64 (size, size) copy.

    Raises
    ------
    ValueError
        Unless the table has shape (size, size) (rows car 1, columns car 2, default the paper's 4 hypotheses in
        the order :data:`BETAS`), is finite and non-negative, and sums to 1 within 1e-6.
    """
    hint = f"pass a {size}x{size} non-negative table (rows car 1, columns car 2) or a prior's name"
    try:
        arr = np.array(table, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"prior must be numeric; {hint}") from None
    if arr.shape != (size, size):
        raise ValueError(f"prior must have shape ({size}, {size}) (got {arr.shape}); {hint}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"prior must be finite (got NaN or inf); {hint}")
    if np.any(arr < 0):
        raise ValueError(f"prior must be non-negative (min {arr.min():.3g}); {hint}")
    total = float(arr.sum())
    if abs(total - 1.0) > 1e-6:
        raise ValueError(f"prior must sum to 1 (got {total:.6g}); {hint}")
    return arr


def prior(spec: str | ArrayLike) -> NDArray[np.float64]:
    """The joint prior p0(β1, β2) as a (4, 4) table.

    Parameters
    ----------
    spec : {"na", "a"} or array (4, 4)
        ``"na"`` (both believed non-aggressive) or ``"a"`` (both believed aggressive): the
        outer product of per-car priors with Pr(believed θ) = 0.8 and Pr(λ = ln) = 0.8.
        A table is validated by :func:`check_prior` and returned as a copy.
    """
    if isinstance(spec, str):
        if spec not in PRIOR_NAMES:
            raise ValueError(f"unknown prior {spec!r}; accepted: 'na', 'a' or a 4x4 non-negative table")
        return _named_prior(spec)
    return check_prior(spec)


def empathy_pair(spec: str | tuple[str, str] | list[str]) -> tuple[str, tuple[str, str]]:
    """An empathy setting as (name, (mode of car 1, mode of car 2)): a name of :data:`EMPATHY_PAIRS`
    or a pair of :data:`EMPATHY_MODES`; anything else is a ValueError saying what is accepted."""
    if isinstance(spec, str) and spec in EMPATHY_PAIRS:
        return spec, EMPATHY_PAIRS[spec]
    if isinstance(spec, (tuple, list)) and len(spec) == 2 and all(m in EMPATHY_MODES for m in spec):
        pair = (str(spec[0]), str(spec[1]))
        for name, modes in EMPATHY_PAIRS.items():
            if modes == pair:
                return name, pair
        return f"{pair[0]}_{pair[1]}", pair
    raise ValueError(
        f"empathy must be one of {list(EMPATHY_PAIRS)} or a pair of modes from {EMPATHY_MODES}; got {spec!r}"
    )


_LAMBDA_NAMES_BY_VALUE = {v: k for k, v in LAMBDA_VALUES.items()}
_THETA_NAMES_BY_VALUE = {v: k for k, v in THETA_VALUES.items()}


def _sorted_values(values: ArrayLike, what: str, check: object) -> tuple[float, ...]:
    try:
        arr = [float(v) for v in np.atleast_1d(np.asarray(values, dtype=object))]
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a sequence of numbers (got {values!r})") from None
    out = tuple(sorted(check(v) for v in arr))
    if not out or len(set(out)) != len(out):
        raise ValueError(f"{what} must be distinct and non-empty (got {values!r})")
    return out


def _theta_value(value: float) -> float:
    return parse_theta_pair((value, value))[1][0]


def _lambda_value(value: float) -> float:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"a rationality λ must be a positive finite number (got {value!r})")
    return float(value)


@dataclass(frozen=True)
class HypothesisSet:
    """The types a car may be: T aggressiveness values θ and L rationalities λ, B = T·L hypotheses per car.

    Parameters
    ----------
    thetas : sequence of float
        θ values in [1, 5] (sorted ascending; 1 is named ``"a"``, 5 ``"na"``, others by their number).
    lambdas : sequence of float
        Rationalities λ > 0 (sorted ascending; 0.1 is ``"n"``, 0.5 ``"ln"``).

    One car's hypothesis b = θ_index·L + λ_index (θ major); a joint table is (B, B), rows car 1; the θ pair of
    cell (b1, b2) is ``theta_pairs[(b1 // L)·T + b2 // L]``. The default is the paper's set.
    """

    thetas: tuple[float, ...] = (1.0, 5.0)
    lambdas: tuple[float, ...] = (0.1, 0.5)
    theta_names: tuple[str, ...] = field(init=False, repr=False, compare=False)
    lambda_names: tuple[str, ...] = field(init=False, repr=False, compare=False)
    theta_pairs: tuple[str, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        thetas = _sorted_values(self.thetas, "thetas", _theta_value)
        lambdas = _sorted_values(self.lambdas, "lambdas", _lambda_value)
        object.__setattr__(self, "thetas", thetas)
        object.__setattr__(self, "lambdas", lambdas)
        object.__setattr__(self, "theta_names", tuple(_THETA_NAMES_BY_VALUE.get(v, f"{v:g}") for v in thetas))
        object.__setattr__(self, "lambda_names", tuple(_LAMBDA_NAMES_BY_VALUE.get(v, f"{v:g}") for v in lambdas))
        object.__setattr__(self, "theta_pairs", tuple(theta_pair_name(a, b) for a in thetas for b in thetas))

    @property
    def n_theta(self) -> int:
        """T, the number of θ values."""
        return len(self.thetas)

    @property
    def n_lambda(self) -> int:
        """L, the number of rationalities."""
        return len(self.lambdas)

    @property
    def n_beta(self) -> int:
        """B = T·L, one car's number of hypotheses."""
        return self.n_theta * self.n_lambda

    @property
    def lambda_grid(self) -> NDArray[np.float64]:
        """λ values by λ index, (L,)."""
        return np.array(self.lambdas)

    @property
    def theta_grid(self) -> NDArray[np.float64]:
        """θ values by θ index, (T,)."""
        return np.array(self.thetas)

    @property
    def beta_names(self) -> tuple[str, ...]:
        """``"θ,λ"`` labels of the B hypotheses in order."""
        return tuple(f"{t},{lam}" for t in self.theta_names for lam in self.lambda_names)

    def theta_index(self, theta: str | float) -> int:
        """Index of one car's θ given by name (``"a"``, ``"3"``) or value (1, 3.0); ValueError if not in the set."""
        return _index(theta, "theta", self.theta_names, self.thetas, lambda v: _theta_value(THETA_VALUES.get(v, v)))

    def lambda_index(self, lam: str | float) -> int:
        """Index of a rationality given by name (``"n"``, ``"ln"``) or value; ValueError if not in the set."""
        return _index(lam, "lambda", self.lambda_names, self.lambdas, lambda v: float(LAMBDA_VALUES.get(v, v)))

    def beta_index(self, theta: str | float, lam: str | float = "ln") -> int:
        """Index b of one car's hypothesis (θ, λ)."""
        return self.theta_index(theta) * self.n_lambda + self.lambda_index(lam)

    def pair_index(self, theta_index_1: ArrayLike, theta_index_2: ArrayLike) -> NDArray[np.intp]:
        """Index into :attr:`theta_pairs` of (θ index of car 1, θ index of car 2), any shape."""
        t1 = np.asarray(theta_index_1, dtype=np.intp)
        return self.n_theta * t1 + np.asarray(theta_index_2, dtype=np.intp)

    def prior_names(self) -> tuple[str, ...]:
        """The named priors of this set: ``"uniform"``, every θ pair name (peaked there), ``"na"``/``"a"`` if 5/1 are
        in the set."""
        named = tuple(n for n in PRIOR_NAMES if THETA_VALUES[n] in self.thetas)
        return (*named, "uniform", *self.theta_pairs)

    def prior(self, spec: str | ArrayLike) -> NDArray[np.float64]:
        """The joint prior p0(β1, β2), (B, B).

        ``spec``: ``"uniform"``; a θ pair name of the set such as ``"2_4"`` (peaked: per car Pr(believed θ) = 0.8,
        the rest spread evenly over the other θ, and Pr(largest λ) = 0.8, the rest spread evenly); ``"na"`` /
        ``"a"`` (peaked at na_na / a_a: the paper's priors on its set); or a (B, B) table, validated and copied.
        """
        b = self.n_beta
        if isinstance(spec, str):
            if spec == "uniform":
                return np.full((b, b), 1.0 / (b * b))
            target = {"na": "na_na", "a": "a_a"}.get(spec, spec)
            if target in self.theta_pairs:
                k = self.theta_pairs.index(target)
                cars = (k // self.n_theta, k % self.n_theta)
                per_lam = _peaked(self.n_lambda, self.n_lambda - 1)
                per = [np.outer(_peaked(self.n_theta, c), per_lam).ravel() for c in cars]
                return np.outer(per[0], per[1])
            shown = ", ".join(self.prior_names()[:6]) + (", …" if len(self.prior_names()) > 6 else "")
            raise ValueError(f"unknown prior {spec!r}; accepted: {shown} or a {b}x{b} non-negative table")
        return check_prior(spec, b)


def _index(value: Any, what: str, names: tuple[str, ...], values: tuple[float, ...], parse: Any) -> int:
    """Position of ``value`` (a name of ``names`` or a number ``parse`` reads) in ``values``, or a ValueError."""
    if isinstance(value, str) and value in names:
        return names.index(value)
    try:
        number = parse(value)
    except (TypeError, ValueError):
        number = None
    if number not in values:
        shown = ", ".join(f"{v:g}" for v in values)
        raise ValueError(f"unknown {what} {value!r}; accepted: {', '.join(names)} (values {shown})")
    return values.index(number)


def _peaked(n: int, at: int) -> NDArray[np.float64]:
    """(n,) with 0.8 at ``at`` and 0.2 spread evenly over the rest (1 when n = 1)."""
    if n == 1:
        return np.ones(1)
    out = np.full(n, (1.0 - _BELIEVED) / (n - 1))
    out[at] = _BELIEVED
    return out


PAPER_HYPOTHESES = HypothesisSet()
"""The paper's set {a, na} × {n, ln}: the default of every policy, the rollout engine and the studies."""
assert PAPER_HYPOTHESES.theta_pairs == THETA_PAIRS and PAPER_HYPOTHESES.beta_names == BETA_NAMES


def hypothesis_set(spec: HypothesisSet | str | None) -> HypothesisSet:
    """A hypothesis set from itself, ``None`` (the paper's), ``"paper"``, ``"lattice"`` (θ ∈ {1, …, 5} × {n, ln}) or
    ``"θ,θ,…[/λ,λ,…]"`` text such as ``"1,3,5"`` or ``"1,2,3,4,5/0.1,0.5"`` (λ default the paper's two)."""
    if spec is None or isinstance(spec, HypothesisSet):
        return PAPER_HYPOTHESES if spec is None else spec
    if not isinstance(spec, str):
        raise ValueError(f"hypotheses must be a HypothesisSet or text such as '1,3,5' (got {spec!r})")
    if spec == "paper":
        return PAPER_HYPOTHESES
    if spec == "lattice":
        return HypothesisSet(thetas=(1, 2, 3, 4, 5))
    thetas, _, lambdas = spec.partition("/")
    try:
        theta_values = [THETA_VALUES.get(v.strip(), v.strip()) for v in thetas.split(",") if v.strip()]
        lambda_values = [LAMBDA_VALUES.get(v.strip(), v.strip()) for v in lambdas.split(",") if v.strip()]
        return HypothesisSet(tuple(theta_values), tuple(lambda_values) if lambdas else (0.1, 0.5))
    except ValueError as err:
        raise ValueError(
            f"hypotheses {spec!r}: {err}; accepted: 'paper', 'lattice' or 'θ,θ,…[/λ,λ,…]' such as '1,3,5/0.1,0.5'"
        ) from None
