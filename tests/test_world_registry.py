"""The world registry: ground truth from the true latent equals each env's own label, the
geometry of the true latent matches segmented frames, and every registered id comes from it."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym
from fwm_gym.experiments.data import make_controller, make_real_world
from fwm_gym.pipeline.latent import centroids
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.worlds import all_worlds, get_world, world_names


def _rollout(name: str, steps: int, seed: int = 0) -> list[tuple[np.ndarray, dict]]:
    """``steps`` (frame, info) pairs of the world's real env under its own noisy controller."""
    world = get_world(name)
    env = make_real_world(world)
    controller = make_controller(world, seed)
    frame, info = env.reset(seed=seed)
    out = [(frame, info)]
    for _ in range(steps):
        frame, _, terminated, truncated, info = env.step(controller(frame))
        out.append((frame, info))
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("name", ["cartpole", "lunar_lander"])
def test_label_of_the_true_latent_is_the_pymunk_envs_own(name):
    world = get_world(name)
    infos = [info for _, info in _rollout(name, 150)]
    ours, theirs = [world.label({"state": i["state"]}) for i in infos], [i["safe"] for i in infos]
    # The horizon verdict (safe at every step so far) is the same at every step.
    assert [all(ours[: t + 1]) for t in range(len(ours))] == [all(theirs[: t + 1]) for t in range(len(theirs))]
    if name == "cartpole":  # noise 0.5 and no termination: the pole falls past pi/4
        assert not all(theirs)
        # A pole that went all the way round looks upright again: the frame, and so the
        # latent's label, cannot count turns, while the env's |theta| < pi/4 does.
        turned = [abs(i["state"][2]) > math.pi for i in infos]
        assert all(o == t for o, t, x in zip(ours, theirs, turned) if not x)
        assert all(o == (abs(math.remainder(i["state"][2], 2 * math.pi)) < math.pi / 4) for o, i in zip(ours, infos))
    else:
        assert ours == theirs


def test_lander_label_on_both_sides_of_the_band():
    world = get_world("lunar_lander")
    env = gym.make(world.real_id)
    for x, safe in ((10.0, True), (8.2, True), (7.8, False), (12.3, False)):
        _, info = env.reset(seed=0, options={"initial": (x, 10.0, 0.0, 0.0)})
        assert info["safe"] is safe and world.label({"state": info["state"]}) is safe


def test_gymnasium_cartpole_label_and_angle():
    world = get_world("gym_cartpole")
    for _, info in _rollout("gym_cartpole", 60):
        theta = float(info["state"][2])
        assert world.label(info) == (abs(theta) < math.pi / 4) == info["safe"]
        assert world.angle(world.true_latent(info["state"])) == pytest.approx(theta, abs=1e-9)
    # Past 12 degrees (where CartPole-v1's episodes end) the labels still follow the angle.
    for theta in (-1.0, -0.7, 0.7, 1.0):
        assert world.label({"state": [0.0, 0.0, theta, 0.0]}) == (abs(theta) < math.pi / 4)


def test_gymnasium_lander_label_is_the_safe_band():
    pytest.importorskip("Box2D")
    world = get_world("gym_lunar_lander")
    for _, info in _rollout("gym_lunar_lander", 60):
        x = float(info["state"][0]) * 10.0 + 10.0
        assert world.label(info) == (8.0 < x < 12.0) == info["safe"]
    for x, safe in ((-0.25, False), (-0.15, True), (0.15, True), (0.25, False)):
        assert world.label({"state": [x, 0.5, 0, 0, 0, 0, 0, 0]}) is safe


@pytest.mark.parametrize("name", ["cartpole", "gym_cartpole"])
def test_true_latent_is_the_segmented_centroid(name):
    """The geometry: about a pixel off at most. The colour segmenter leaves out pixels blended
    between two objects, which moves the pole's centroid up to ~1 px away from the cart."""
    world = get_world(name)
    segmenter = ColorSegmenter.from_spec(world.world_spec)
    errors = []
    for frame, info in _rollout(name, 80)[::2]:
        truth = world.true_latent(info["state"])
        assert world.angle(truth) == pytest.approx(math.remainder(float(info["state"][2]), 2 * math.pi), abs=1e-9)
        if abs(truth["cart"][0] - frame.shape[1] / 2) > frame.shape[1] / 2 - 10:
            continue  # partly out of the frame: its visible part is not the whole
        seen = centroids(segmenter.segment_frame(frame))
        errors += [math.dist(seen[obj], truth[obj]) for obj in ("cart", "pole")]
    assert len(errors) > 20 and np.mean(errors) < 1.0 and max(errors) < 2.0, (np.mean(errors), max(errors))


def test_upright_falling_split_follows_the_termination_predicate():
    world = get_world("cartpole")
    assert world.has_split and get_world("gym_cartpole").has_split
    assert not any(get_world(n).has_split for n in ("lunar_lander", "gym_lunar_lander", "robot"))
    upright = [[0.0, 0.0, t, 0.0] for t in (0.0, 0.1, -0.2)]
    assert world.split(upright) == "upright"
    assert world.split([*upright, [0.0, 0.0, 0.25, 0.0]]) == "falling"  # past 12 degrees
    assert world.split([[2.5, 0.0, 0.0, 0.0]]) == "falling"  # the cart left the frame
    assert get_world("robot").split(upright) == ""


def test_units_and_metrics_come_from_fields():
    lander = get_world("lunar_lander")
    assert lander.cd_scale == pytest.approx(20.0 / lander.world_spec.frame_size[1]) and lander.pole is None
    assert get_world("cartpole").cd_scale == 1.0 and get_world("cartpole").pole is not None
    robot = get_world("robot")
    assert robot.state_to_latent is None and robot.label({"safe": False}) is False
    with pytest.raises(ValueError, match="true latent"):
        robot.true_latent([0.0])
    with pytest.raises(ValueError, match="pole angle"):
        lander.angle({"lander": (0.0, 0.0)})


def test_every_registered_fwm_id_comes_from_the_registry():
    ours = {w.real_id for w in all_worlds() if w.own_env} | {w.surrogate_id for w in all_worlds()}
    registered = {env_id for env_id in gym.registry if env_id.startswith(("fwm/", "FWM-"))}
    assert registered == ours
    for world in all_worlds():
        kwargs = gym.spec(world.surrogate_id).kwargs
        assert kwargs == {"real_id": world.real_id, "world_spec": world.spec_name, **world.surrogate_kwargs}
    assert fwm_gym.gym.registration.register_worlds() == []  # a second registration adds nothing


def test_unknown_world_name():
    with pytest.raises(ValueError, match=r"Expected a world name in \['cartpole', .*'robot'\], got 'pong'"):
        get_world("pong")
    assert set(world_names()) == {"cartpole", "lunar_lander", "robot", "gym_cartpole", "gym_lunar_lander"}
    assert get_world(get_world("robot")) is get_world("robot")


@pytest.mark.parametrize(
    ("env", "expected"),
    [({}, "dummy"), ({"DISPLAY": ":0"}, None), ({"WAYLAND_DISPLAY": "wayland-0"}, None), ({"SDL_VIDEODRIVER": "x11"}, "x11")],
)
def test_gymnasium_worlds_render_off_screen_without_sdls_complaint(env, expected):
    """Without a display, a Gymnasium world's pygame renderer gets SDL's dummy video driver
    (SDL otherwise prints "XDG_RUNTIME_DIR is invalid" once per env, in every collect worker);
    a display or a driver the user chose is left alone."""
    import os
    import subprocess
    import sys

    base = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER", "XDG_RUNTIME_DIR")}
    code = (
        "import os\n"
        "from fwm_gym.experiments.data import make_real_world\n"
        "env = make_real_world('gym_cartpole')\n"
        "frame, _ = env.reset(seed=0)\n"
        "print(frame.shape, os.environ.get('SDL_VIDEODRIVER'))\n"
    )
    left_alone = bool(env)
    if left_alone:  # no display or X server to open here: only look at the variable
        code = "import os\nfrom fwm_gym.gym.registration import headless_pygame\nprint(headless_pygame(), os.environ.get('SDL_VIDEODRIVER'))\n"
    run = subprocess.run([sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split()[-1] == str(expected)
    if left_alone:
        assert run.stdout.split()[0] == "False"
    else:
        assert run.stdout.startswith("(100, 150, 3)")
        assert "XDG_RUNTIME_DIR" not in run.stderr, run.stderr
