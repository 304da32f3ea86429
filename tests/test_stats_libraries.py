"""The SciPy / scikit-learn statistics agree with the hand-written ones they replaced, on random data.

The reference functions below are the implementations of ``fwm_gym.experiments.stats`` and
``metrics`` before they used the libraries (issue 28, item 5), kept here verbatim in substance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fwm_gym.experiments.metrics import safety_f1_fpr
from fwm_gym.experiments.stats import auroc, bootstrap_ci, bootstrap_indices, brier, paired_ratio_ci

pytest.importorskip("scipy")
pytest.importorskip("sklearn")


def _old_interval(draws: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.nanpercentile(draws, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def old_bootstrap_ci(values, resamples=2000, seed=0, level=0.95):
    v = np.asarray(values, float).ravel()
    draws = v[bootstrap_indices(len(v), resamples, seed)].mean(axis=1)
    return (float(v.mean()), *_old_interval(draws, level))


def old_paired_ratio_ci(numerator, denominator, resamples=2000, seed=0, level=0.95):
    a, b = np.asarray(numerator, float).ravel(), np.asarray(denominator, float).ravel()
    idx = bootstrap_indices(len(a), resamples, seed)
    ratio = a.mean() / b.mean()
    draws = a[idx].mean(axis=1) / b[idx].mean(axis=1)
    return (float(ratio), *_old_interval(draws, level))


def old_auroc(scores, labels):
    s, y = np.asarray(scores, float).ravel(), np.asarray(labels, bool).ravel()
    pos, neg = int(y.sum()), int((~y).sum())
    if pos == 0 or neg == 0:
        return math.nan
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    ranks = ((ends - counts + 1 + ends) / 2)[inverse]
    return float((ranks[y].sum() - pos * (pos + 1) / 2) / (pos * neg))


def old_brier(probabilities, labels):
    p, y = np.asarray(probabilities, float).ravel(), np.asarray(labels, bool).ravel()
    return float(((p - y) ** 2).mean()) if len(p) else math.nan


def old_f1_fpr(predicted_safe, actually_safe):
    p, a = np.asarray(predicted_safe, bool), np.asarray(actually_safe, bool)
    tp, fp, fn, tn = int((p & a).sum()), int((p & ~a).sum()), int((~p & a).sum()), int((~p & ~a).sum())
    f1 = 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else float("nan")
    fpr = fp / (fp + tn) if (fp + tn) else float("nan")
    return f1, fpr


def _same(x: tuple[float, ...] | float, y: tuple[float, ...] | float) -> bool:
    return bool(np.allclose(np.atleast_1d(x), np.atleast_1d(y), rtol=1e-12, atol=1e-12, equal_nan=True))


@pytest.mark.parametrize("seed", range(12))
def test_bootstrap_intervals_are_the_old_ones(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 120))
    x = rng.gamma(2.0, 3.0, n)
    y = x * rng.uniform(0.5, 2.0, n) + rng.uniform(0, 1, n)
    level = float(rng.choice([0.8, 0.9, 0.95]))
    assert _same(bootstrap_ci(x, 500, seed, level), old_bootstrap_ci(x, 500, seed, level))
    assert _same(paired_ratio_ci(y, x, 500, seed, level), old_paired_ratio_ci(y, x, 500, seed, level))


@pytest.mark.parametrize("seed", range(12))
def test_auroc_brier_f1_fpr_are_the_old_ones(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(1, 80))
    labels = rng.random(n) < rng.uniform(0.1, 0.9)
    scores = np.round(rng.random(n), int(rng.integers(1, 3)))  # rounded: ties
    predicted = rng.random(n) < 0.5
    assert _same(auroc(scores, labels), old_auroc(scores, labels))
    assert _same(brier(scores, labels), old_brier(scores, labels))
    assert _same(safety_f1_fpr(predicted, labels), old_f1_fpr(predicted, labels))


def test_edge_cases_keep_their_meaning():
    assert all(math.isnan(v) for v in bootstrap_ci([]))
    assert bootstrap_ci([2.5]) == (2.5, 2.5, 2.5) and bootstrap_ci([1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)
    assert paired_ratio_ci([1.0, 2.0], [1.0, 2.0]) == (1.0, 1.0, 1.0)
    assert math.isnan(auroc([0.2, 0.3], [True, True])) and math.isnan(brier([], []))
    assert all(math.isnan(v) for v in safety_f1_fpr([], []))
    with pytest.raises(ValueError, match="level"):
        bootstrap_ci([1.0, 2.0], level=1.5)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        brier([1.5], [True])
