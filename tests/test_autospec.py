"""``fwm-gym spec`` / ``propose_spec`` on real Gymnasium and ALE envs no shipped spec covers.

The matrix: a spec proposed from 200 frames (seed 0) must find every moving thing in at least
95% of 200 fresh frames (seed 1000; :func:`fwm_gym.autospec.check.coverage`, blobs found by
background subtraction, no colour model), and 30 imagined steps from two resets must run
without an exception. Pendulum-v1 misses it (an expected failure, strict: it fails when it
starts passing): its torque arrow, a gray anti-aliased ring drawn around the pivot by each
action, has no flat colour and is found in no spec (docs/lab/autospec.md). Hostile frames come from a small
scripted env (a real ``gym.Env`` whose frames are drawn to order).
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from fwm_gym.autospec import propose_spec, write_proposal
from fwm_gym.autospec.check import coverage
from fwm_gym.autospec.rollout import make_env, roll
from fwm_gym.cli import main
from fwm_gym.gym.wrapper import FoundationWorldEnv
from fwm_gym.world.spec import WorldSpec

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

slow = pytest.mark.slow
MATRIX = [
    pytest.param("MountainCar-v0", 0.95, id="MountainCar-v0"),
    pytest.param("Acrobot-v1", 0.95, id="Acrobot-v1"),
    pytest.param(
        "Pendulum-v1",
        0.95,
        id="Pendulum-v1",
        marks=[slow, pytest.mark.xfail(strict=True, reason="its torque arrow, a gray anti-aliased ring drawn by the action, is no object")],
    ),
    pytest.param("ALE/Pong-v5", 0.95, id="Pong-v5", marks=slow),
    pytest.param("ALE/Breakout-v5", 0.95, id="Breakout-v5", marks=slow),
    pytest.param("ALE/Freeway-v5", 0.95, id="Freeway-v5", marks=slow),
    pytest.param("ALE/Boxing-v5", 0.95, id="Boxing-v5", marks=slow),
]
_CACHE: dict[str, tuple[dict[str, Any], dict[str, Any]]] = {}


def proposal(env_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
    if env_id not in _CACHE:
        if env_id.startswith("ALE/"):
            pytest.importorskip("ale_py")
        env = make_env(env_id)
        _CACHE[env_id] = propose_spec(env, 200, seed=0, env_id=env_id)
        env.close()
    return _CACHE[env_id]


def imagine(env_id: str, spec: WorldSpec, steps: int = 30, seeds: tuple[int, ...] = (1, 2)) -> int:
    """Imagined steps run (an exception fails the test: a crash)."""
    env = FoundationWorldEnv(make_env(env_id), spec, predictor="constant-velocity")
    env.action_space.seed(0)
    done = 0
    for seed in seeds:
        frame, info = env.reset(seed=seed)
        assert frame.shape == (*spec.frame_size, 3)
        for _ in range(steps):
            frame, _, terminated, truncated, info = env.step(env.action_space.sample())
            assert frame.shape == (*spec.frame_size, 3) and set(info["latent"]) == set(spec.object_names)
            done += 1
            if terminated or truncated:
                break
    env.close()
    return done


@pytest.mark.parametrize("env_id, target", MATRIX)
def test_proposed_spec_finds_every_moving_object_and_imagines(env_id, target):
    spec_data, report = proposal(env_id)
    spec = WorldSpec.from_dict(spec_data)
    env = make_env(env_id)
    fresh = roll(env, 200, seed=1000)
    env.close()
    got = coverage(spec, fresh.frames)
    assert got["all_found"] >= target, (env_id, got, report["objects"])
    assert imagine(env_id, spec) == 60


def test_acrobot_links_are_two_instances_that_keep_their_identity():
    spec = WorldSpec.from_dict(proposal("Acrobot-v1")[0])
    links = [o for o in spec.objects if o.at is not None]
    assert len(links) == 2 and links[0].colors == links[1].colors
    env = make_env("Acrobot-v1")
    fresh = roll(env, 150, seed=1001)
    env.close()
    from fwm_gym.pipeline.perception import Perception
    from fwm_gym.pipeline.segment import ColorSegmenter

    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    segs = eye.segment([eye.frame(f) for f in fresh.frames])
    pivot = np.array([spec.frame_size[1] / 2, spec.frame_size[0] / 2])  # Acrobot hangs from the frame's centre
    upper = [np.linalg.norm(np.argwhere(s.mask(links[0].name))[:, ::-1].mean(0) - pivot) for s in segs if s.mask(links[0].name).any()]
    # The upper link's centroid stays half a link from the pivot; a swap with the lower one would jump.
    assert len(upper) >= 0.95 * len(segs)
    assert np.mean(np.abs(np.asarray(upper) - np.median(upper)) < 3.0) >= 0.95, np.percentile(upper, [5, 50, 95])


@slow
def test_pong_crop_leaves_out_the_score_and_the_ball_leaving_is_counted():
    spec_data, report = proposal("ALE/Pong-v5")
    assert spec_data["crop"][0] >= 24 and any(c["side"] == "top" for c in report["cuts"])  # the score line is cut off
    spec = WorldSpec.from_dict(spec_data)
    env = make_env("ALE/Pong-v5")
    got = coverage(spec, roll(env, 200, seed=1000).frames)
    env.close()
    ball = next(n for n in spec.object_names if n.startswith("white"))
    assert 0.3 < got["visible"][ball] < 1.0  # between points the ball is gone: counted, not a crash


@slow
def test_breakout_bricks_are_static_objects_out_of_the_latent():
    spec = WorldSpec.from_dict(proposal("ALE/Breakout-v5")[0])
    assert spec.static and {s.name for s in spec.static}.isdisjoint(spec.object_names)
    assert len(spec.objects) == 2  # the ball and the paddle, one colour (the red bricks' too)


class Scripted(gym.Env):
    """A real env whose frames are drawn to order: ``draw(t, rng) -> (H, W, 3) uint8``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, draw, render_mode="rgb_array"):
        self.draw, self.render_mode = draw, render_mode
        self.action_space = gym.spaces.Discrete(2)
        self.observation_space = gym.spaces.Box(0, 1, (1,), np.float32)
        self.t, self.rng = 0, np.random.default_rng(0)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.rng = 0, np.random.default_rng(seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), 0.0, False, self.t >= 500, {}

    def render(self):
        return self.draw(self.t, self.rng)


def _box_scene(t: int, rng: np.random.Generator, hud: bool = False, leave: bool = False) -> np.ndarray:
    frame = np.full((80, 120, 3), 255, np.uint8)
    x = (3 * t) % 150 - 15 if leave else int(50 + 40 * np.sin(t / 6))
    frame[40:48, max(x, 0) : max(x + 8, 0)] = (30, 60, 200)
    if hud:  # score digits in the box's colour, flickering at random
        for i in range(4):
            if rng.random() < 0.5:
                frame[2:9, 10 + 8 * i : 15 + 8 * i] = (30, 60, 200)
    return frame


@pytest.mark.parametrize("color", [(0, 0, 0), (128, 128, 128)], ids=["empty", "one-colour"])
def test_empty_or_one_colour_frames_are_a_clear_error(color):
    env = Scripted(lambda t, rng: np.full((60, 80, 3), color, np.uint8))
    with pytest.raises(ValueError, match="only their background colour"):
        propose_spec(env, 20)


def test_a_flickering_hud_in_the_objects_colour_is_cropped_away(tmp_path):
    env = Scripted(lambda t, rng: _box_scene(t, rng, hud=True))
    spec_data, report = propose_spec(env, 120, seed=0)
    assert [o["name"] for o in spec_data["objects"]] == ["blue"] and spec_data["objects"][0]["coords"] == ["x"]
    assert spec_data["crop"][0] >= 9 and report["cuts"]
    spec = WorldSpec.from_dict(spec_data)
    fresh = roll(env, 120, seed=5).frames
    assert coverage(spec, fresh)["all_found"] == 1.0
    paths = write_proposal(spec_data, report, tmp_path)
    assert WorldSpec.from_json(paths["spec"].read_text()) == spec and paths["preview"].stat().st_size > 0
    imagined = FoundationWorldEnv(Scripted(lambda t, rng: _box_scene(t, rng, hud=True)), spec, predictor="constant-velocity")
    imagined.reset(seed=0)
    for _ in range(10):
        imagined.step(0)


def test_an_object_leaving_the_frame_is_counted_and_a_reset_without_it_says_so():
    env = Scripted(lambda t, rng: _box_scene(t, rng, leave=True))
    spec = WorldSpec.from_dict(propose_spec(env, 150, seed=0)[0])
    got = coverage(spec, roll(env, 150, seed=3).frames)
    assert 0.7 < got["visible"]["blue"] < 1.0 and got["all_found"] == 1.0
    imagined = FoundationWorldEnv(Scripted(lambda t, rng: _box_scene(t, rng, leave=True)), spec, predictor="constant-velocity")
    gone = _box_scene(45, np.random.default_rng(0), leave=True)  # x = 120: out of the frame
    with pytest.raises(ValueError, match="found no \\['blue'\\]"):
        imagined.reset(options={"frames": [gone]})
    rng = np.random.default_rng(0)
    imagined.reset(options={"frames": [_box_scene(t, rng, leave=True) for t in range(10, 14)], "actions": [0, 0, 0]})
    unsafe = 0
    for _ in range(150):
        _, _, _, _, info = imagined.step(0)
        unsafe += not info["safe"]  # keep_in_view: the box drives out of the frame
    assert unsafe > 0


def test_frames_that_do_not_fit_the_crop_and_a_missing_spec_file_are_one_line(tmp_path, capsys):
    env = Scripted(lambda t, rng: _box_scene(t, rng, hud=True))
    spec = WorldSpec.from_dict(propose_spec(env, 120, seed=0)[0])
    imagined = FoundationWorldEnv(Scripted(lambda t, rng: np.zeros((10, 10, 3), np.uint8)), spec, predictor="constant-velocity")
    with pytest.raises(ValueError, match="does not fit a rendered frame of 10x10"):
        imagined.reset(seed=0)
    with pytest.raises(SystemExit) as exit_info:
        main(["imagine", "MountainCar-v0", "--spec", str(tmp_path / "missing.json")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "World spec file not found" in err


def test_cli_spec_then_imagine(tmp_path, capsys):
    assert main(["spec", "MountainCar-v0", "--out", str(tmp_path / "mc"), "--steps", "80", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "mc" / "spec.json").is_file() and (tmp_path / "mc" / "preview.png").is_file()
    command = out.strip().splitlines()[-1]
    assert command.startswith("next: fwm-gym imagine MountainCar-v0 --spec ")
    assert main(command.split()[2:] + ["--steps", "3"]) == 0
    assert "step 3:" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main(["spec", "NoSuchEnv-v0"])
    assert exit_info.value.code == 2
