import math

import pytest

from fwm_gym.world.predicates import PredicateSpec, holds, pole_angle
from fwm_gym.world.safety import horizon_verdict, is_safe, is_terminal
from fwm_gym.world.spec import load_spec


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
    assert is_safe(spec, upright)
    assert not is_safe(spec, tilted)
    assert not is_terminal(spec, upright)
    off_frame = {"cart": (151.0, 75.0), "pole": (151.0, 57.0)}
    assert is_terminal(spec, off_frame)


def test_no_termination_is_never_terminal():
    spec = load_spec("cartpole").replace(termination=None)
    assert not is_terminal(spec, {"cart": (1000.0, 75.0), "pole": (1000.0, 0.0)})


def test_coord_range_and_distance():
    band = PredicateSpec("coord_range", {"object": "l", "low": 8, "high": 12, "scale": 20})
    assert holds(band, {"l": (50.0, 0.0)}, (100, 100))
    assert not holds(band, {"l": (65.0, 0.0)}, (100, 100))
    near = PredicateSpec("min_distance", {"object": "r", "others": ["o"], "threshold": 0.1})
    assert holds(near, {"r": (0.0, 0.0), "o": (20.0, 0.0)}, (100, 100))
    assert not holds(near, {"r": (0.0, 0.0), "o": (5.0, 0.0)}, (100, 100))


def test_any_of_and_not():
    left = PredicateSpec("coord_range", {"object": "o", "high": 0.5})
    right = PredicateSpec("coord_range", {"object": "o", "low": 0.5})
    either = PredicateSpec("any_of", {"predicates": [left, {"kind": "not", "params": {"predicate": right}}]})
    assert holds(either, {"o": (10.0, 0.0)}, (100, 100))
    assert not holds(PredicateSpec("any_of", {"predicates": [right]}), {"o": (10.0, 0.0)}, (100, 100))


def test_horizon_verdict():
    assert horizon_verdict([True, True])
    assert not horizon_verdict([True, False, True])
