"""Coming to rest (``WorldSpec.rest``): an imagined episode that ends, as the real lander's does,
once its body has stayed still with its main engine off, and the lander's tipping-over crash."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.predict.base import Prediction
from fwm_gym.world.json_values import FieldError
from fwm_gym.world.predicates import PredicateSpec, holds
from fwm_gym.world.rest import RestSpec, at_rest
from fwm_gym.world.safety import is_terminal
from fwm_gym.world.spec import WorldSpec, load_spec

SPEC = load_spec("lunar_lander")
H, W = SPEC.frame_size


def _lander(x: float, y: float, tilt: float = 0.0) -> list[list[float]]:
    """The lander's centroid and its heading point (0.1 of the frame height along its axis)."""
    return [[x, y], [x + 0.1 * H * math.sin(tilt), y - 0.1 * H * math.cos(tilt)]]


class Answers:
    """A predictor that answers the given latents in turn (whatever it is asked)."""

    def __init__(self, track: list[list[list[float]]]):
        self.track = iter(track)

    def predict(self, requests):
        return [Prediction(np.array(next(self.track), float), None, {}) for _ in requests]


def _run(track: list[list[list[float]]], actions: list[int], x: float = 72.0, y: float = 0.70 * H):
    """Imagined steps from four reset frames descending 1 px a step to ``(x, y)``."""
    start = np.array([_lander(x, y - 3.0), _lander(x, y - 2.0), _lander(x, y - 1.0), _lander(x, y)])
    im = Imagination(SPEC, None, [2, 2, 0], None, start)
    answers = Answers(track)
    steps = []
    for a in actions:
        (st,) = step_all(answers, [im], [a])
        steps.append(st)
        if st.terminated:
            break
    return steps


def test_a_still_lander_with_its_main_engine_off_rests_after_ten_steps_and_lands():
    still = [_lander(72.0 + 0.002 * (i % 2), 0.70 * H) for i in range(12)]
    steps = _run(still, [0, 1, 0, 3, 0, 0, 1, 0, 0, 0, 0, 0])  # the side engines may fire
    assert [s.terminated for s in steps] == [False] * 9 + [True]
    assert steps[-1].reward == 100.0  # Gymnasium's +100 for coming to rest
    assert all(abs(s.reward) < 1 for s in steps[1:-1])  # the first step's is the descent stopping


def test_firing_the_main_engine_or_moving_keeps_it_from_resting():
    still = [_lander(72.0, 0.70 * H) for _ in range(12)]
    # The main engine on the 5th step: ten more steps with it off are needed.
    steps = _run(still + still, [0, 0, 0, 0, 2] + [0] * 19)
    assert len(steps) == 15 and steps[-1].reward == 100.0
    sliding = [_lander(72.0 + 0.5 * i, 0.70 * H) for i in range(20)]  # 0.5 px a step > motion 0.3
    assert not any(s.terminated for s in _run(sliding, [0] * 20))


def test_tipping_over_near_the_ground_is_a_crash_and_tilting_in_the_air_is_not():
    tipped = [_lander(72.0, 0.70 * H, tilt=1.3)]
    (st,) = _run(tipped, [0])
    assert st.terminated and st.reward == -100.0
    assert not is_terminal(SPEC, dict(zip(SPEC.object_names, map(tuple, _lander(72.0, 0.3 * H, tilt=1.3)))))
    # A still lander high in the air (where free fall cannot be still for ten steps) does not rest.
    hovering = [_lander(72.0, 0.4 * H) for _ in range(12)]
    assert not any(s.terminated for s in _run(hovering, [0] * 12, y=0.4 * H))


def test_touching_down_without_resting_is_not_a_landing():
    # landing_speed 0 in the shipped spec: only coming to rest lands; leaving the frame crashes.
    gone = [_lander(-1.0, 0.5 * H)]
    (st,) = _run(gone, [0], x=1.0, y=0.5 * H)
    assert st.terminated and st.reward == -100.0


def test_at_rest_needs_enough_history_and_the_where_predicate():
    rest = RestSpec("lander", steps=3, motion=0.1, where=PredicateSpec("coord_range", {"object": "lander", "axis": "y", "low": 0.5}))
    xy = np.zeros((4, 1, 2)) + [60.0, 70.0]
    latent = {"lander": (60.0, 70.0)}
    assert at_rest(rest, ("lander",), xy, [3, 2, 1], latent, (100, 100))  # any action: none listed
    assert not at_rest(rest, ("lander",), xy[:3], [3, 2], latent, (100, 100))
    assert not at_rest(rest, ("lander",), xy - [0, 40], [3, 2, 1], {"lander": (60.0, 30.0)}, (100, 100))


@pytest.mark.parametrize(
    ("rest", "message"),
    [
        ({"object": "lander", "steps": 0, "motion": 0.3}, r"^rest\.steps: expected an integer from 1 to 1000, got 0$"),
        ({"object": "lander", "steps": 10, "motion": 0}, r"^rest\.motion: expected px a step > 0, got 0"),
        ({"object": "lander", "steps": 10, "motion": 0.3, "actions": [0.5]}, r"^rest\.actions\[0\]: expected an integer"),
        ({"object": "ship", "steps": 10, "motion": 0.3}, r"^rest\.object: unknown object 'ship'; objects: \['lander', 'lander_nose'\]$"),
        ({"object": "lander", "steps": 10, "motion": 0.3, "pause": 1}, r"^rest\.pause: unknown key"),
        (
            {"object": "lander", "steps": 10, "motion": 0.3, "where": {"kind": "coord_range", "params": {"object": "ship", "axis": "y"}}},
            r"^rest\.where\.params\.object: unknown objects \['ship'\]",
        ),
    ],
)
def test_bad_rest_specs_name_their_json_path(rest, message):
    with pytest.raises((ValueError, FieldError), match=message):
        WorldSpec.from_dict({**SPEC.to_dict(), "rest": rest})


def test_rest_round_trips_and_heading_angle_reads_the_tilt():
    assert WorldSpec.from_json(SPEC.to_json()) == SPEC and SPEC.rest is not None and SPEC.rest.actions == (0, 1, 3)
    tilt = PredicateSpec("heading_angle", {"object": "lander", "heading": "lander_nose", "max_abs_angle": 0.5})
    for angle, upright in ((0.4, True), (-0.4, True), (0.6, False), (-0.6, False), (math.pi, False)):
        assert holds(tilt, dict(zip(SPEC.object_names, map(tuple, _lander(72.0, 50.0, angle)))), SPEC.frame_size) is upright
    with pytest.raises(ValueError, match=r"heading: expected a heading point other than the body"):
        PredicateSpec("heading_angle", {"object": "lander", "heading": "lander", "max_abs_angle": 0.5})
