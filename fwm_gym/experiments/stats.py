"""Statistics of the benchmarks: bootstrap CIs (of means and of F1 / FPR), paired ratios, AUROC, Brier score.

The CIs of a mean and of a paired ratio are SciPy's percentile bootstrap
(``scipy.stats.bootstrap``), AUROC and the Brier score scikit-learn's. Every bootstrap is
seeded and draws one ``(resamples, n)`` index matrix from ``numpy.random.default_rng(seed)``
(SciPy's draws are those of :func:`bootstrap_indices`), so two predictors' intervals over the
same starts resample the same starts. The F1 / FPR interval stays written here: a resample
where FPR is undefined (no unsafe sequence drawn) is left out of its interval, where SciPy's
percentile interval would be NaN.

Example:
    >>> auroc([0.9, 0.8, 0.2], [True, True, False]), auroc([0.5, 0.5], [True, False])
    (1.0, 0.5)
    >>> brier([1.0, 0.0], [True, True])
    0.5
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["RESAMPLES", "bootstrap_indices", "bootstrap_ci", "f1_fpr_ci", "paired_ratio_ci", "auroc", "brier"]

RESAMPLES = 2000


def bootstrap_indices(n: int, resamples: int = RESAMPLES, seed: int = 0) -> np.ndarray:
    """``(resamples, n)`` indices drawn with replacement from ``range(n)``, seeded."""
    if n < 1 or resamples < 1:
        raise ValueError(f"Expected n >= 1 and resamples >= 1, got {n}, {resamples}")
    return np.random.default_rng(seed).integers(0, n, (resamples, n))


def _check_level(level: float) -> None:
    if not 0 < level < 1:
        raise ValueError(f"Expected 0 < level < 1, got {level!r}")


def _interval(draws: np.ndarray, level: float) -> tuple[float, float]:
    _check_level(level)
    lo, hi = np.nanpercentile(draws, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def _scipy_bootstrap(data: tuple[np.ndarray, ...], statistic: Any, resamples: int, seed: int, level: float, paired: bool) -> tuple[float, float]:
    """SciPy's percentile-bootstrap interval of a vectorised ``statistic(*samples, axis)``."""
    try:
        from scipy.stats import bootstrap
    except ImportError as exc:
        raise ImportError('bootstrap intervals need SciPy: pip install "fwm-gym[eval]"') from exc
    _check_level(level)
    if resamples < 1:
        raise ValueError(f"Expected resamples >= 1, got {resamples}")
    with np.errstate(divide="ignore", invalid="ignore"):
        ci = bootstrap(
            data,
            statistic,
            n_resamples=resamples,
            confidence_level=level,
            method="percentile",
            vectorized=True,
            paired=paired,
            rng=np.random.default_rng(seed),
        ).confidence_interval
    return float(ci.low), float(ci.high)


def bootstrap_ci(values: ArrayLike, resamples: int = RESAMPLES, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """The mean of ``values`` and its percentile-bootstrap confidence interval (SciPy's).

    Returns:
        ``(mean, low, high)``; all NaN for no values, the value three times for one.
    """
    v = np.asarray(values, float).ravel()
    if len(v) == 0:
        return math.nan, math.nan, math.nan
    if len(v) == 1 or np.all(v == v[0]):  # every resample is the sample: SciPy refuses a degenerate distribution
        _check_level(level)
        return float(v[0]), float(v[0]), float(v[0])
    return (float(v.mean()), *_scipy_bootstrap((v,), np.mean, resamples, seed, level, paired=False))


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
    if np.array_equal(a, b):  # a predictor against itself: exactly 1, even where b's mean is 0
        _check_level(level)
        return 1.0, 1.0, 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = float(a.mean() / b.mean())
    if len(a) == 1:
        _check_level(level)
        return ratio, ratio, ratio

    def mean_ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        return x.mean(axis=axis) / y.mean(axis=axis)

    return (ratio, *_scipy_bootstrap((a, b), mean_ratio, resamples, seed, level, paired=True))


def auroc(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the ROC curve of ``scores`` for the positive ``labels`` (ties count 1/2): the
    probability that a random positive scores above a random negative (scikit-learn's
    ``roc_auc_score``). NaN when a class is absent."""
    s, y = np.asarray(scores, float).ravel(), np.asarray(labels, bool).ravel()
    if s.shape != y.shape:
        raise ValueError(f"Expected as many scores as labels, got {s.shape} and {y.shape}")
    if y.all() or not y.any():
        return math.nan
    return float(sklearn_metrics().roc_auc_score(y, s))


def brier(probabilities: ArrayLike, labels: ArrayLike) -> float:
    """Mean squared difference of predicted probabilities and the 0/1 outcomes (scikit-learn's
    ``brier_score_loss``; NaN for none)."""
    p, y = np.asarray(probabilities, float).ravel(), np.asarray(labels, bool).ravel()
    if p.shape != y.shape:
        raise ValueError(f"Expected as many probabilities as labels, got {p.shape} and {y.shape}")
    if not len(p):
        return math.nan
    if not np.isfinite(p).all() or (p < 0).any() or (p > 1).any():
        raise ValueError(f"Expected probabilities in [0, 1], got values from {p.min()!r} to {p.max()!r}")
    return float(sklearn_metrics().brier_score_loss(y, p, pos_label=True))


def sklearn_metrics() -> Any:
    """``sklearn.metrics``, or an ``ImportError`` naming the extra."""
    try:
        from sklearn import metrics
    except ImportError as exc:
        raise ImportError('AUROC, the Brier score and F1 use scikit-learn: pip install "fwm-gym[eval]"') from exc
    return metrics
