"""Paired statistics of the harness and its one verdict rule.

The unit of every comparison is the initial state x0: two settings are compared on the same x0, so the
paired difference a(x0) − b(x0) is the datum. :func:`paired_comparison` counts wins / losses / ties and
gives the Wilcoxon signed-rank and sign tests; :func:`paired_stats` adds a percentile bootstrap interval of
the mean difference (resampling x0 with an explicit ``numpy.random.Generator``); :class:`TestFamily` collects
the comparisons of one run and corrects their p-values together (:func:`holm`).

The verdict rule (:func:`holds`), the same for every hypothesis of ``evaluate`` and ``study``: a claim that
(e, e) does *better* holds only when the mean paired difference is positive, its bootstrap 95 % interval
lies above 0 and the Holm-adjusted Wilcoxon p is below α. A claim that it does *not worse* holds unless the
mirror image is true (mean negative, interval below 0, adjusted p below α). "Wins at some x0" is never a
verdict: it is the ``wins`` count every comparison carries.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import stats

__all__ = [
    "CLAIMS",
    "TestFamily",
    "bootstrap_mean_ci",
    "firm_gain",
    "firm_loss",
    "holds",
    "holm",
    "paired_comparison",
    "paired_stats",
]

CLAIMS: dict[str, str] = {
    "better": "mean (e,e) − (ne,ne) > 0 with its 95 % CI above 0 and the Holm-adjusted Wilcoxon p < α",
    "not_worse": "no firm loss: not (mean < 0 with its 95 % CI below 0 and the Holm-adjusted Wilcoxon p < α)",
}
"""The two claims a hypothesis can make about a paired difference, and when each holds."""


def paired_comparison(a: Sequence[float], b: Sequence[float], tie_tolerance: float = 1e-6) -> dict[str, Any]:
    """Paired comparison of a against b (N,) (the same x0 at each position).

    Returns wins (a > b), losses, ties (|a − b| ≤ tolerance), the mean and median difference a − b, a
    two-sided Wilcoxon signed-rank p-value over the non-tied pairs (``zero_method="wilcox"``) and a two-sided
    sign-test p-value (binomial, wins vs losses). Both p-values are 1 when every pair is a tie.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"paired_comparison needs two 1-D arrays of equal, non-zero length (got {a.shape}, {b.shape})")
    diff = a - b
    tie = np.abs(diff) <= tie_tolerance
    wins, losses = int(np.sum(~tie & (diff > 0))), int(np.sum(~tie & (diff < 0)))
    untied = diff[~tie]
    if untied.size:
        wilcoxon_p = float(stats.wilcoxon(untied, zero_method="wilcox", alternative="two-sided").pvalue)
        sign_p = float(stats.binomtest(wins, wins + losses, 0.5).pvalue)
    else:
        wilcoxon_p = sign_p = 1.0
    return {
        "n": int(a.size),
        "wins": wins,
        "losses": losses,
        "ties": int(tie.sum()),
        "mean_difference": float(diff.mean()),
        "median_difference": float(np.median(diff)),
        "wilcoxon_p": wilcoxon_p,
        "sign_test_p": sign_p,
    }


def bootstrap_mean_ci(
    diff: ArrayLike, rng: np.random.Generator, n_boot: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``diff`` (N,): resample N values with replacement
    ``n_boot`` times from ``rng``; returns the (1 − level)/2 and (1 + level)/2 quantiles of the means."""
    diff = np.asarray(diff, dtype=np.float64)
    if diff.ndim != 1 or diff.size == 0:
        raise ValueError(f"bootstrap_mean_ci needs a non-empty 1-D array (got shape {diff.shape})")
    if not (isinstance(n_boot, int) and n_boot >= 1) or not 0.0 < level < 1.0:
        raise ValueError(f"n_boot must be a positive int and level in (0, 1) (got {n_boot!r}, {level!r})")
    idx = rng.integers(0, diff.size, size=(n_boot, diff.size))
    means = diff[idx].mean(axis=1)
    lo, hi = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(lo), float(hi)


def paired_stats(
    a: ArrayLike,
    b: ArrayLike,
    rng: np.random.Generator,
    n_boot: int = 2000,
    tie_tolerance: float = 1e-6,
) -> dict[str, Any]:
    """:func:`paired_comparison` of a against b (N,) plus ``ci_low`` / ``ci_high``, the bootstrap 95 %
    interval of the mean difference a − b over the N paired x0."""
    comp = paired_comparison(a, b, tie_tolerance)
    lo, hi = bootstrap_mean_ci(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64), rng, n_boot)
    return {**comp, "ci_low": lo, "ci_high": hi}


def holm(pvalues: Sequence[float]) -> NDArray[np.float64]:
    """Holm step-down adjusted p-values (same order as ``pvalues``).

    With the m p-values sorted ascending p_(1) ≤ … ≤ p_(m): p̃_(k) = max_{j ≤ k} min(1, (m − j + 1)·p_(j)).
    Rejecting p̃ < α controls the family-wise error rate at α under any dependence between the tests.
    """
    p = np.asarray(pvalues, dtype=np.float64)
    if p.ndim != 1 or np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError(f"holm needs a 1-D sequence of p-values in [0, 1] (got {pvalues!r})")
    m = p.size
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted


class TestFamily:
    """The tests of one run: every comparison gets its own bootstrap generator, Holm corrects them together.

    Comparison k (in the order of :meth:`compare` calls) draws its bootstrap from
    ``numpy.random.default_rng([rng_seed, k])``, so a run's intervals are fixed by its seed and its order.
    """

    __test__ = False  # not a pytest test class despite the name

    def __init__(self, rng_seed: int, n_boot: int, tie_tolerance: float) -> None:
        self.rng_seed, self.n_boot, self.tie_tolerance = rng_seed, n_boot, tie_tolerance
        self.entries: list[dict[str, Any]] = []

    def compare(self, a: ArrayLike, b: ArrayLike, **labels: Any) -> dict[str, Any]:
        """:func:`paired_stats` of a against b (N,) with ``labels`` in front; the entry joins the family."""
        rng = np.random.default_rng([self.rng_seed, len(self.entries)])
        entry = {**labels, **paired_stats(a, b, rng, self.n_boot, self.tie_tolerance)}
        self.entries.append(entry)
        return entry

    @property
    def tests(self) -> int:
        """Number of p-values the correction runs over (a Wilcoxon and a sign test per comparison)."""
        return 2 * len(self.entries)

    def correct(self) -> None:
        """Holm over every Wilcoxon and sign-test p-value of the family: sets ``wilcoxon_p_holm`` and
        ``sign_test_p_holm`` of every entry."""
        if not self.entries:
            return
        p = [e["wilcoxon_p"] for e in self.entries] + [e["sign_test_p"] for e in self.entries]
        adj = holm(p)
        n = len(self.entries)
        for k, e in enumerate(self.entries):
            e["wilcoxon_p_holm"] = float(adj[k])
            e["sign_test_p_holm"] = float(adj[n + k])


def firm_gain(c: dict[str, Any], alpha: float) -> bool:
    """Comparison ``c`` (of :class:`TestFamily`, corrected) shows a > b: mean > 0, CI above 0, Holm p < α."""
    return c["mean_difference"] > 0 and c["ci_low"] > 0 and c["wilcoxon_p_holm"] < alpha


def firm_loss(c: dict[str, Any], alpha: float) -> bool:
    """The mirror image of :func:`firm_gain`: mean < 0, CI below 0, Holm p < α."""
    return c["mean_difference"] < 0 and c["ci_high"] < 0 and c["wilcoxon_p_holm"] < alpha


def holds(c: dict[str, Any], claim: str, alpha: float) -> bool:
    """Whether ``claim`` (a key of :data:`CLAIMS`) holds for the corrected comparison ``c``."""
    if claim == "better":
        return firm_gain(c, alpha)
    if claim == "not_worse":
        return not firm_loss(c, alpha)
    raise ValueError(f"claim must be one of {', '.join(CLAIMS)} (got {claim!r})")
