"""Paired statistics of the study (docs/study.md): effect sizes with bootstrap intervals and corrected tests.

The unit of every comparison is the initial state x0: two settings are compared on the same x0, so
the paired difference a(x0) − b(x0) is the datum. :func:`paired_stats` adds a percentile bootstrap
interval of the mean difference (resampling x0 with an explicit ``numpy.random.Generator``) to
:func:`training.evaluation.evaluate.paired_comparison` (wins / losses / ties, Wilcoxon signed-rank and sign
test, the one home of those). :func:`holm` is the Holm step-down correction over a family of tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from training.evaluation.evaluate import paired_comparison

__all__ = ["bootstrap_mean_ci", "holm", "paired_stats"]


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
    """:func:`training.evaluation.evaluate.paired_comparison` of a against b (N,) plus ``ci_low`` / ``ci_high``,
    the bootstrap 95 % interval of the mean difference a − b over the N paired x0."""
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
