"""Heading points (world/headings.py, pipeline/heading.py): the lander's latent carries its turn,
measured from real frames, kept by the rigid link, and drawn by the rebuild."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.pipeline.imagination import Imagination
from fwm_gym.pipeline.observation import LatentObservation, latent_space
from fwm_gym.pipeline.perception import Perception, fill_missing
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.predict.base import Prediction
from fwm_gym.world.headings import heading_point
from fwm_gym.world.links import link_transforms, resolve_pivots
from fwm_gym.world.spec import WorldSpec, load_spec
from fwm_gym.world.worlds import get_world

SPEC = load_spec("lunar_lander")
LANDER = get_world("lunar_lander")


def _angle(latent: dict) -> float:
    """The turn of the lander read off its latent (counter-clockwise on screen)."""
    (x, y), (hx, hy) = latent["lander"], latent["lander_nose"]
    return math.atan2(-(hx - x), -(hy - y))


def _with(objects: list[dict]) -> dict:
    return {**SPEC.to_dict(), "objects": objects, "constraints": [], "reward": {"kind": "constant", "params": {}}}


LANDER_OBJ = {"name": "lander", "colors": [[128, 102, 230]]}


@pytest.mark.parametrize(
    "nose, where",
    [
        ({"name": "nose", "colors": [[1, 2, 3]], "heading": {"of": "lander"}}, r"objects\[1\]\.colors: expected no colours"),
        ({"name": "nose", "colors": [], "heading": {"of": "ship"}}, r"objects\[1\]\.heading\.of: expected another object"),
        ({"name": "nose", "colors": [], "heading": {"of": "nose"}}, r"objects\[1\]\.heading\.of: expected another object"),
        ({"name": "nose", "colors": [], "heading": {"of": "lander", "offset": [0, 0]}}, r"offset: expected a point off the body's centroid"),
        ({"name": "nose", "colors": [], "heading": {"of": "lander", "symmetric": 1}}, r"objects\[1\]\.heading\.symmetric: expected a boolean"),
        ({"name": "nose", "colors": []}, r"colors: expected at least one colour"),
        ({"name": "nose", "colors": [], "heading": {"of": "lander"}, "pivot": {"parent": "lander"}}, r"objects\[1\]\.pivot: expected no pivot"),
    ],
)
def test_bad_heading_points_name_their_json_path(nose, where):
    with pytest.raises(ValueError, match=where):
        WorldSpec.from_dict(_with([LANDER_OBJ, nose]))


def test_one_heading_point_per_free_body():
    two = [LANDER_OBJ, *({"name": n, "colors": [], "heading": {"of": "lander"}} for n in ("a", "b"))]
    with pytest.raises(ValueError, match="one heading point per body"):
        WorldSpec.from_dict(_with(two))
    hinged = [
        LANDER_OBJ,
        {"name": "leg", "colors": [[9, 9, 9]], "pivot": {"parent": "lander"}},
        {"name": "n", "colors": [], "heading": {"of": "leg"}},
    ]
    with pytest.raises(ValueError, match="expected a free body"):
        WorldSpec.from_dict(_with(hinged))


def test_the_lander_spec_has_its_nose():
    assert SPEC.object_names == ("lander", "lander_nose") and SPEC.heading_points == ("lander_nose",)
    assert WorldSpec.from_json(SPEC.to_json()) == SPEC
    assert latent_space(SPEC).shape == (10,)  # 2 objects x (position, velocity) + the turn and its rate
    assert SPEC.object("lander_nose").hinge.parent == "lander"


def test_true_latent_turns_the_nose_with_the_state():
    state = np.zeros(8, np.float32)
    state[4] = 0.3
    latent = LANDER.true_latent(state)
    (x, y), (hx, hy) = latent["lander"], latent["lander_nose"]
    assert math.hypot(hx - x, hy - y) == pytest.approx(0.1 * SPEC.frame_size[0])
    assert _angle(latent) == pytest.approx(0.3) and hx < x  # counter-clockwise: the nose goes left


def test_measured_turn_follows_the_simulator_on_real_frames():
    """The meter against pymunk's angle, on real frames of random flights (tuning seeds)."""
    env = gym.make(LANDER.real_id, render_mode="rgb_array")
    eye = Perception(SPEC, ColorSegmenter.from_spec(SPEC))
    rng = np.random.default_rng(0)
    errors, unmeasured = [], 0
    for episode in range(3):
        _, info = env.reset(seed=50000 + episode)
        for _ in range(80):
            _, _, terminated, truncated, info = env.step(int(rng.integers(4)))
            if terminated or truncated:
                break
            points = eye.points(eye.segment([eye.frame(env.render())])[0])
            if points[1] is None:
                unmeasured += 1  # on the frame's border or partly out of view
                continue
            got = _angle(dict(zip(SPEC.object_names, points)))
            errors.append(np.angle(np.exp(1j * (got - float(info["state"][4])))))
    errors = np.abs(errors)
    assert len(errors) > 100 and np.sqrt(np.mean(errors**2)) < 0.08 and errors.max() < 0.3, (len(errors), unmeasured, errors.max())


def test_an_unmeasured_heading_point_keeps_its_bodys_turn():
    nan = (np.nan, np.nan)
    xy = np.array([[[10.0, 10.0], nan], [[12.0, 10.0], [11.0, 0.0]], [[14.0, 10.0], nan]])
    filled, n = fill_missing(xy, SPEC.object_names, [(1, 0, (0.0, -9.6))])
    # Before it is first measured it takes its first measured turn; after, its last: both relative to the lander.
    assert filled[:, 1].tolist() == [[9.0, 0.0], [11.0, 0.0], [13.0, 0.0]] and n == 2
    never = np.array([[[10.0, 10.0], nan], [[12.0, 10.0], nan]])
    filled, n = fill_missing(never, SPEC.object_names, [(1, 0, (0.0, -9.6))])
    assert np.allclose(filled[:, 1], [[10.0, 0.4], [12.0, 0.4]]) and n == 2  # unturned


def test_latent_observation_reads_the_turn_off_real_frames():
    env = LatentObservation(gym.make(LANDER.real_id, render_mode="rgb_array"), "lunar_lander")
    obs, info = env.reset(seed=50001)
    assert obs.shape == (10,) and obs[8] == 0.0  # at reset the lander is on the top border: unturned
    for _ in range(200):
        obs, *_, info = env.step(1)  # the left engine turns it
        if abs(float(info["state"][4])) > 0.3:
            break
    assert abs(float(info["state"][4])) > 0.3
    assert obs[8] == pytest.approx(-float(info["state"][4]), abs=0.1)  # the observation's angle leans right positive


def test_latent_observation_keeps_the_last_turn_while_the_nose_is_unmeasured(monkeypatch):
    env = LatentObservation(gym.make(LANDER.real_id, render_mode="rgb_array"), "lunar_lander")
    env.reset(seed=50001)
    for _ in range(200):
        _, *_, info = env.step(1)
        if abs(float(info["state"][4])) > 0.3:
            break
    body, nose = (np.array(info["latent"][n]) for n in ("lander", "lander_nose"))
    seen = env.perception.points
    monkeypatch.setattr(env.perception, "points", lambda seg: [None if n == "lander_nose" else p for n, p in zip(SPEC.object_names, seen(seg))])
    _, *_, info = env.step(0)  # the nose not measured: it keeps its place relative to the lander
    assert np.allclose(np.array(info["latent"]["lander_nose"]) - info["latent"]["lander"], nose - body)
    _, info = env.reset(seed=50001)  # never measured since the reset: unturned
    ((_, _, offset),) = env.perception.headings.links
    assert np.allclose(np.array(info["latent"]["lander_nose"]) - info["latent"]["lander"], offset)


def test_the_rebuild_turns_the_body_by_its_heading_point():
    env = gym.make(LANDER.real_id, render_mode="rgb_array")
    eye = Perception(SPEC, ColorSegmenter.from_spec(SPEC))
    env.reset(seed=50002)
    frames = []
    while len(frames) < 4:  # four frames with the lander whole in view, falling
        env.step(0)
        frame = eye.frame(env.render())
        if eye.points(eye.segment([frame])[0])[1] is not None:
            frames.append(frame)
    segs = eye.segment(frames)
    xy, _ = eye.latents(segs)
    im = Imagination(SPEC, frames, [0, 0, 0], segs, xy)
    body = xy[-1, 0] + (0.5, 1.0)
    turned = np.array([body, heading_point(body, 0.4, xy[-1, 1] - xy[-1, 0])])  # the nose turned 0.4 rad
    step = im.advance(0, Prediction(turned))
    seen = eye.points(eye.segment([step.rebuilt()])[0])
    assert np.allclose(seen[0], body, atol=0.3)
    assert _angle(dict(zip(SPEC.object_names, seen))) - _angle(dict(zip(SPEC.object_names, xy[-1]))) == pytest.approx(0.4, abs=0.08)
    # The map is a turn of the body about its own centroid, landing on the predicted one.
    pivots = resolve_pivots([(o.name, o.hinge) for o in SPEC.objects], SPEC.frame_size, SPEC.heading_points)
    t = link_transforms(pivots, xy[-1], turned)[0]
    assert t is not None and np.allclose(t[:, :2] @ xy[-1, 0] + t[:, 2], body)
    assert math.atan2(t[1, 0], t[0, 0]) == pytest.approx(-0.4)  # image axes: counter-clockwise on screen
