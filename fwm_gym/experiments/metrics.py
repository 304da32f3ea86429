"""The paper's metrics: centroid distance, pole-angle error, frame MSE and SSIM, safety F1 / FPR.

Safety prediction treats **"safe" as the positive class**. The false positive rate is the
dangerous error: unsafe sequences predicted safe, over all unsafe sequences.

Example:
    >>> safety_f1_fpr([True, True, False], [True, False, False])
    (0.6666666666666666, 0.5)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["angle_mae_deg", "centroid_distance", "frame_mse", "frame_ssim", "safety_f1_fpr"]


def centroid_distance(predicted: ArrayLike, actual: ArrayLike, norm: str = "l2") -> np.ndarray:
    """Per-object CD ``||z_pred - z_true||`` for ``(..., n, 2)`` arrays (``norm`` ``"l1"``/``"l2"``)."""
    diff = np.asarray(predicted, float) - np.asarray(actual, float)
    if diff.shape[-1] != 2:
        raise ValueError(f"Expected (..., 2) centroids, got shape {diff.shape}")
    if norm == "l1":
        return np.abs(diff).sum(-1)
    if norm == "l2":
        return np.sqrt((diff**2).sum(-1))
    raise ValueError(f"Expected norm 'l1' or 'l2', got {norm!r}")


def angle_mae_deg(predicted_rad: ArrayLike, actual_rad: ArrayLike) -> float:
    """Mean absolute angle error in degrees, wrapped to [-180, 180)."""
    d = np.asarray(predicted_rad, float) - np.asarray(actual_rad, float)
    d = (d + math.pi) % (2 * math.pi) - math.pi
    return float(np.degrees(np.abs(d)).mean())


def frame_mse(predicted: np.ndarray, actual: np.ndarray) -> float:
    """Mean squared pixel error over pixels and channels (values 0..255)."""
    a, b = np.asarray(predicted, float), np.asarray(actual, float)
    if a.shape != b.shape:
        raise ValueError(f"Expected frames of one shape, got {a.shape} and {b.shape}")
    return float(((a - b) ** 2).mean())


def frame_ssim(predicted: np.ndarray, actual: np.ndarray) -> float:
    """SSIM of two ``(H, W, 3)`` uint8 frames (scikit-image's implementation)."""
    try:
        from skimage.metrics import structural_similarity
    except ImportError as exc:
        raise ImportError('SSIM needs scikit-image: pip install "fwm-gym[eval]"') from exc
    return float(structural_similarity(np.asarray(predicted), np.asarray(actual), channel_axis=2, data_range=255))


def safety_f1_fpr(predicted_safe: Sequence[bool], actually_safe: Sequence[bool]) -> tuple[float, float]:
    """F1 (positive class: safe) and FPR = unsafe predicted safe / all unsafe.

    Edge cases, by definition here: F1 is NaN when there is no safe sequence and none is
    predicted safe (nothing to score); FPR is NaN when no sequence is unsafe. F1 and the
    confusion matrix are scikit-learn's.
    """
    p = np.asarray(predicted_safe, bool).ravel()
    a = np.asarray(actually_safe, bool).ravel()
    if p.shape != a.shape:
        raise ValueError(f"Expected as many predictions as labels, got {p.shape} and {a.shape}")
    from fwm_gym.experiments.stats import sklearn_metrics

    metrics = sklearn_metrics()
    f1 = float(metrics.f1_score(a, p, pos_label=True, zero_division=np.nan)) if len(p) else float("nan")
    (tn, fp), _ = metrics.confusion_matrix(a, p, labels=[False, True]) if len(p) else ((0, 0), (0, 0))
    fpr = int(fp) / (int(fp) + int(tn)) if (fp + tn) else float("nan")
    return f1, fpr
