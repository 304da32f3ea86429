"""Statistics of the benchmarks: bootstrap CIs (of means and of F1 / FPR), paired ratios, AUROC, Brier score.

Everything is numpy-vectorised and seeded: a bootstrap draws one ``(resamples, n)`` index
matrix, so a paired comparison resamples the same starts for both predictors.

Example:
    >>> auroc([0.9, 0.8, 0.2], [True, True, False]), auroc([0.5, 0.5], [True, False])
    (1.0, 0.5)
    >>> brier([1.0, 0.0], [True, True])
    0.5
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["RESAMPLES", "bootstrap_indices", "bootstrap_ci", "f1_fpr_ci", "paired_ratio_ci", "auroc", "brier"]

RESAMPLES = 2000


def bootstrap_indices(n: int, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """``(resamples, n)`` indices drawn with replacement from ``range(n)``, seeded."""
    if n < 1 or resamples < 1:
        raise ValueError(f"Expected n >= 1 and resamples >= 1, got {n}, {resamples}")
    return np.random.default_rng(seed).integers(0, n, (resamples, n))


def _interval(draws: np.ndarray, level: float) -> tuple[float, float]:
    if not 0 < level < 1:
        raise ValueError(f"Expected 0 < level < 1, got {level!r}")
    lo, hi = np.nanpercentile(draws, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def bootstrap_ci(values: ArrayLike, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """The mean of ``values`` and its percentile-bootstrap confidence interval.

    Returns:
        ``(mean, low, high)``; all NaN for no values.
    """
    v = np.asarray(values, float).ravel()
    if len(v) == 0:
        return math.nan, math.nan, math.nan
    draws = v[bootstrap_indices(len(v), resamples, seed)].mean(axis=1)
    return (float(v.mean()), *_interval(draws, level))


def f1_fpr_ci(
    predicted_safe: ArrayLike, actually_safe: ArrayLike, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """F1 ("safe" positive) and FPR (unsafe predicted safe / all unsafe) of paired verdicts, each
    with its percentile-bootstrap interval (sequences resampled; a resample where the metric is
    undefined, as FPR without an unsafe sequence, is left out of the interval).

    Returns:
        ``((f1, low, high), (fpr, low, high))``; NaN where undefined
        (:func:`fwm_gym.experiments.metrics.safety_f1_fpr`).

    Example:
        >>> (f1, lo, hi), (fpr, _, _) = f1_fpr_ci([True, True, False, False], [True, False, False, False])
        >>> round(f1, 3), fpr, lo <= f1 <= hi
        (0.667, 0.3333333333333333, True)
    """
    p, a = np.asarray(predicted_safe, bool).ravel(), np.asarray(actually_safe, bool).ravel()
    if p.shape != a.shape:
        raise ValueError(f"Expected as many predictions as labels, got {p.shape} and {a.shape}")
    if len(p) == 0:
        return (math.nan, math.nan, math.nan), (math.nan, math.nan, math.nan)

    def rates(pp: np.ndarray, aa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tp, fp = (pp & aa).sum(-1), (pp & ~aa).sum(-1)
        fn, tn = (~pp & aa).sum(-1), (~pp & ~aa).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(2 * tp + fp + fn > 0, 2 * tp / (2 * tp + fp + fn), np.nan), np.where(fp + tn > 0, fp / (fp + tn), np.nan)

    f1, fpr = rates(p, a)
    idx = bootstrap_indices(len(p), resamples, seed)
    f1_draws, fpr_draws = rates(p[idx], a[idx])

    def interval(value: float, draws: np.ndarray) -> tuple[float, float, float]:
        if math.isnan(value) or not np.isfinite(draws).any():
            return float(value), math.nan, math.nan
        return (float(value), *_interval(draws, level))

    return interval(float(f1), f1_draws), interval(float(fpr), fpr_draws)


def paired_ratio_ci(
    numerator: ArrayLike, denominator: ArrayLike, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """``mean(numerator) / mean(denominator)`` of paired samples (one pair per start) and its
    paired-bootstrap interval: each resample draws the same starts for both.

    Returns:
        ``(ratio, low, high)``; all NaN for no pairs, infinite where the denominator's mean is 0.
    """
    a, b = np.asarray(numerator, float).ravel(), np.asarray(denominator, float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"Expected paired samples of one length, got {a.shape} and {b.shape}")
    if len(a) == 0:
        return math.nan, math.nan, math.nan
    idx = bootstrap_indices(len(a), resamples, seed)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = a.mean() / b.mean()
        draws = a[idx].mean(axis=1) / b[idx].mean(axis=1)
    if np.array_equal(a, b):  # a predictor against itself: exactly 1, even where b's mean is 0
        return 1.0, 1.0, 1.0
    return (float(ratio), *_interval(draws, level))


def _ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks, ties given their average rank."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2)[inverse]


def auroc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve of ``scores`` for the positive ``labels`` (ties count 1/2): the
    probability that a random positive scores above a random negative. NaN when a class is absent."""
    s, y = np.asarray(scores, float).ravel(), np.asarray(labels, bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"Expected as many scores as labels, got {s.shape} and {y.shape}")
    pos, neg = int(y.sum()), int((~y).sum())
    if pos == 0 or neg == 0:
        return math.nan
    # Mann-Whitney U from the positives' rank sum.
    u = _ranks(s)[y].sum() - pos * (pos + 1) / 2
    return float(u / (pos * neg))


def brier(probabilities: ArrayLike, labels: ArrayLike) -> float:
    """Mean squared difference of predicted probabilities and the 0/1 outcomes (NaN for none)."""
    p, y = np.asarray(probabilities, float).ravel(), np.asarray(labels, bool).ravel()
    if p.shape != y.shape:
        raise ValueError(f"Expected as many probabilities as labels, got {p.shape} and {y.shape}")
    return float(((p - y) ** 2).mean()) if len(p) else math.nan
