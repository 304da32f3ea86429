import math

import pytest

from fwm_gym.safety import evaluate, horizon_verdict, pole_angle
from fwm_gym.spec import PredicateSpec, load_spec


def test_pole_angle_from_centroids():
    z = {"cart": (50.0, 80.0), "pole": (60.0, 70.0)}
    assert pole_angle(z, "cart", "pole", (100, 100)) == pytest.approx(math.pi / 4)
    assert pole_angle({"cart": (50.0, 80.0), "pole": (40.0, 70.0)}, "cart", "pole", (100, 100)) == pytest.approx(-math.pi / 4)
    # the pivot above the cart centroid changes the angle
    assert pole_angle(z, "cart", "pole", (100, 100), pivot_dy=0.05) == pytest.approx(math.atan2(10, 5))


def test_cartpole_safety_and_termination():
    spec = load_spec("cartpole")
    upright = {"cart": (75.0, 75.0), "pole": (75.5, 57.0)}
    tilted = {"cart": (75.0, 75.0), "pole": (90.0, 62.0)}  # about 50 degrees
    assert evaluate(spec.safety, upright, spec.frame_size)
    assert not evaluate(spec.safety, tilted, spec.frame_size)
    assert evaluate(spec.termination, upright, spec.frame_size)
    off_frame = {"cart": (151.0, 75.0), "pole": (151.0, 57.0)}
    assert not evaluate(spec.termination, off_frame, spec.frame_size)


def test_coord_range_and_distance():
    band = PredicateSpec("coord_range", {"object": "l", "low": 8, "high": 12, "scale": 20})
    assert evaluate(band, {"l": (50.0, 0.0)}, (100, 100))
    assert not evaluate(band, {"l": (65.0, 0.0)}, (100, 100))
    near = PredicateSpec("min_distance", {"object": "r", "others": ["o"], "threshold": 0.1})
    assert evaluate(near, {"r": (0.0, 0.0), "o": (20.0, 0.0)}, (100, 100))
    assert not evaluate(near, {"r": (0.0, 0.0), "o": (5.0, 0.0)}, (100, 100))


def test_horizon_verdict():
    assert horizon_verdict([True, True])
    assert not horizon_verdict([True, False, True])
