import math

import numpy as np
import pytest

from fwm_gym.experiments.metrics import (
    angle_mae_deg,
    centroid_distance,
    frame_mse,
    frame_ssim,
    safety_f1_fpr,
)


def test_centroid_distance_by_hand():
    pred = [[1.0, 2.0], [0.0, 0.0]]
    true = [[4.0, 6.0], [0.0, -1.0]]
    assert centroid_distance(pred, true, "l2").tolist() == [5.0, 1.0]
    assert centroid_distance(pred, true, "l1").tolist() == [7.0, 1.0]
    with pytest.raises(ValueError):
        centroid_distance(pred, true, "linf")


def test_angle_mae_wraps_around():
    assert angle_mae_deg([math.radians(179)], [math.radians(-179)]) == pytest.approx(2.0)
    assert angle_mae_deg([0.0, math.radians(10)], [0.0, 0.0]) == pytest.approx(5.0)


def test_mse_and_ssim():
    a = np.zeros((8, 8, 3), np.uint8)
    b = a.copy()
    b[0, 0] = 16
    assert frame_mse(a, b) == pytest.approx(16**2 * 3 / (8 * 8 * 3))
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    assert frame_ssim(img, img) == pytest.approx(1.0)
    assert frame_ssim(img, 255 - img) < 0.5
    with pytest.raises(ValueError):
        frame_mse(a, a[:4])


def test_f1_fpr_by_hand_and_edge_cases():
    # TP=2, FP=1, FN=1, TN=1
    f1, fpr = safety_f1_fpr([True, True, True, False, False], [True, True, False, True, False])
    assert f1 == pytest.approx(2 * 2 / (2 * 2 + 1 + 1)) and fpr == pytest.approx(0.5)
    f1, fpr = safety_f1_fpr([True, True], [True, True])  # no unsafe sequence
    assert f1 == 1.0 and math.isnan(fpr)
    f1, fpr = safety_f1_fpr([True, True, True], [True, False, False])  # all predicted safe
    assert fpr == 1.0 and f1 == pytest.approx(0.5)
    f1, fpr = safety_f1_fpr([False, False], [False, False])  # nothing safe, nothing predicted safe
    assert math.isnan(f1) and fpr == 0.0
    with pytest.raises(ValueError):
        safety_f1_fpr([True], [True, False])
