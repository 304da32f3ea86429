import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import fwm_gym
from fwm_gym import FoundationWorldEnv
from fwm_gym.pipeline.perception import to_rgb_frame
from fwm_gym.predict import BasePredictor, Prediction


def make(**kwargs):
    return gym.make("FWM-GymCartPole-v0", predictor="constant-velocity", **kwargs)


def test_reset_returns_the_last_real_frame_and_step_imagines():
    env = make()
    frame, info = env.reset(seed=3)
    assert frame.shape == (100, 150, 3) and frame.dtype == np.uint8
    assert info["real_frames"] == 4 and set(info["latent"]) == {"cart", "pole"}
    assert info["safe"] is True
    real = env.unwrapped  # Gymnasium's CartPole-v1: the real env is not stepped while imagining
    state = real.state.copy()
    z0 = info["latent"]
    for _ in range(3):
        frame, reward, terminated, truncated, info = env.step(1)
        assert reward == 1.0 and not truncated
    assert np.array_equal(real.state, state)
    assert info["step"] == 3 and info["fallbacks"] == {}
    assert info["latent"]["cart"][1] == z0["cart"][1]  # the cart's height is held, not predicted
    assert np.array_equal(env.render(), frame)


def test_imagined_frame_shows_the_predicted_motion():
    env = make()
    frame0, info0 = env.reset(seed=0)
    fwm = env.get_wrapper_attr("segmenter")
    from fwm_gym.pipeline.latent import centroids

    for _ in range(6):
        frame, *_, info = env.step(0)
    seen = centroids(fwm.segment_frame(frame))
    predicted = info["latent"]
    assert abs(seen["cart"][0] - predicted["cart"][0]) <= 1.0
    assert abs(seen["pole"][0] - predicted["pole"][0]) <= 1.0


def test_reset_with_frames_handed_in(scene):
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    frames = [scene(cart_x=x) for x in (60.0, 61.0, 62.0)]
    frame, info0 = env.reset(options={"frames": frames, "actions": [1, 1]})
    assert np.array_equal(frame, frames[-1])
    assert info0["real_frames"] == 3 and "real_state" not in info0
    _, _, _, _, info = env.step(1)
    # constant velocity: the cart keeps moving by about one pixel per frame
    assert info["latent"]["cart"][0] - info0["latent"]["cart"][0] == pytest.approx(1.0, abs=0.5)


def test_reset_options_are_checked(scene):
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    frames = [scene(), scene()]
    with pytest.raises(ValueError, match="1 actions between 2 frames"):
        env.reset(options={"frames": frames, "actions": []})
    with pytest.raises(ValueError, match="Expected actions in"):
        env.reset(options={"frames": frames, "actions": [5]})
    with pytest.raises(ValueError, match="Unknown reset options"):
        env.reset(options={"frames": frames, "actions": [1], "extra": 1})
    with pytest.raises(ValueError, match="frame"):
        env.reset(options={"frames": [np.zeros((5, 5, 7), np.uint8)], "actions": []})
    with pytest.raises(ValueError, match="non-empty sequence"):
        env.reset(options={"frames": [], "actions": []})


def test_blank_reset_frame_is_a_clear_error():
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    blank = np.full((100, 150, 3), 255, np.uint8)
    with pytest.raises(ValueError, match="found no \\['cart', 'pole'\\]"):
        env.reset(options={"frames": [blank], "actions": []})


def test_env_without_images_is_refused():
    with pytest.raises(ValueError, match="needs pixel frames.*render_mode"):
        FoundationWorldEnv(gym.make("CartPole-v1"), predictor="constant-velocity")


class _NoFrameEnv(gym.Env):
    """Claims rgb_array rendering but renders nothing."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)
    render_mode = "rgb_array"

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def render(self):
        return None


def test_env_that_renders_nothing_is_a_clear_error():
    env = FoundationWorldEnv(_NoFrameEnv(), predictor="constant-velocity", history=1)
    with pytest.raises(ValueError, match="Expected the wrapped env to give an image frame, got NoneType"):
        env.reset(seed=0)


def test_invalid_action_and_step_before_reset():
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    with pytest.raises(gym.error.ResetNeeded):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="Expected an action in Discrete\\(2\\)"):
        env.step(7)


def test_frame_conversion():
    gray = np.full((4, 5), 7, np.uint8)
    assert to_rgb_frame(gray).shape == (4, 5, 3)
    assert to_rgb_frame(np.ones((4, 5, 1), np.uint8)).shape == (4, 5, 3)
    assert to_rgb_frame(np.zeros((4, 5, 4), np.uint8)).shape == (4, 5, 3)
    assert to_rgb_frame(np.full((2, 2, 3), 0.5, np.float32))[0, 0, 0] == 128
    assert to_rgb_frame(np.full((2, 2, 3), 200.0))[0, 0, 0] == 200
    for bad, msg in [
        (None, "got None"),
        (np.full((2, 2, 3), np.nan), "finite"),
        (np.full((2, 2, 3), 300.0), "\\[0, 1\\] or \\[0, 255\\]"),
        (np.zeros((2, 2, 3), np.int32) - 1, "\\[0, 255\\]"),
        (np.zeros((2, 2, 2), np.uint8), "shape"),
        (np.zeros((2, 2, 3), bool), "numeric frame"),
    ]:
        with pytest.raises(ValueError, match=msg):
            to_rgb_frame(bad)


class _GrayFloatEnv(gym.Env):
    """An env whose observations are float grayscale images in [0, 1]."""

    observation_space = gym.spaces.Box(0.0, 1.0, (40, 60), np.float32)
    action_space = gym.spaces.Discrete(2)
    render_mode = "rgb_array"

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 20
        return self._obs(), {}

    def _obs(self):
        img = np.ones((40, 60), np.float32)
        img[20:26, self.x : self.x + 6] = 0.0
        return img

    def step(self, action):
        self.x += 1 if action else -1
        return self._obs(), 0.0, False, False, {}

    def render(self):
        return self._obs()


def test_float_grayscale_frames_are_converted():
    spec = fwm_gym.load_spec("cartpole").to_dict()
    spec.update(
        name="box",
        frame_size=[40, 60],
        objects=[{"name": "box", "colors": [[0, 0, 0]]}],
        safety={"kind": "coord_range", "params": {"object": "box", "low": 0.1, "high": 0.9}},
        termination=None,
        constraints=[],
    )
    env = FoundationWorldEnv(_GrayFloatEnv(), spec, predictor="constant-velocity", history=3, warmup=lambda f: 1)
    frame, info = env.reset(seed=0)
    assert frame.dtype == np.uint8 and frame.shape == (40, 60, 3)
    assert info["latent"]["box"][0] == pytest.approx(24.5)
    _, _, _, _, info = env.step(1)
    assert info["latent"]["box"] == pytest.approx((25.5, 22.5))


class _BrokenPredictor(BasePredictor):
    """Answers NaN: the wrapper must fall back and count it, never draw a wrong frame."""

    def predict(self, requests):
        return [Prediction(np.full((len(r.names), 2), np.nan)) for r in requests]


def test_unusable_prediction_falls_back_and_is_counted():
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor=_BrokenPredictor())
    env.reset(seed=0)
    for _ in range(2):
        _, _, _, _, info = env.step(0)
    assert info["prediction"]["fallback"] == "constant_velocity"
    assert info["fallbacks"] == {"constant_velocity": 2}
    assert all(np.isfinite(v).all() for v in info["latent"].values())


def test_object_leaving_the_frame_is_clipped_counted_and_terminates(scene):
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    frames = [scene(cart_x=x) for x in (130.0, 138.0, 146.0)]  # the cart races to the right edge
    env.reset(options={"frames": frames, "actions": [1, 1]})
    for _ in range(3):
        frame, _, terminated, _, info = env.step(1)
    assert info["pixels_clipped"]["cart"] > 0 and terminated
    assert frame.shape == (100, 150, 3)


def test_same_seed_same_rollout():
    def rollout(seed):
        env = make()
        frame, _ = env.reset(seed=seed)
        frames = [frame]
        for a in (0, 1, 1, 0):
            frames.append(env.step(a)[0])
        return np.stack(frames)

    assert np.array_equal(rollout(5), rollout(5))


def test_gymnasium_check_env_without_warnings():
    env = make()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(env, skip_render_check=False)
    # Accepted: check_env recommends checking `env.unwrapped`, but an imagined world *is* a
    # wrapper by design (its `unwrapped` is the real CartPole-v1, whose observations are states).
    unexpected = [str(w.message) for w in caught if "recommend using the raw environment" not in str(w.message)]
    assert unexpected == []
    assert len(caught) <= 1


def test_sb3_check_env_without_warnings():
    from stable_baselines3.common.env_checker import check_env

    env = make()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    assert [str(w.message) for w in caught] == []


def test_spec_to_json_and_registration():
    env = make()
    assert "FWM-CartPole-v0" in gym.registry
    text = env.spec.to_json()
    assert "constant-velocity" in text
    import importlib

    importlib.reload(fwm_gym)  # a second import does not register twice
    assert gym.make("fwm_gym:FWM-CartPole-v0", predictor="constant-velocity").spec.id == "FWM-CartPole-v0"


def test_ppo_cnn_smoke_in_the_surrogate():
    from stable_baselines3 import PPO

    env = make()
    model = PPO("CnnPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, verbose=0)
    model.learn(128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(int(action))


class _LateBallEnv(gym.Env):
    """A ball that enters the frame from the top after a few steps."""

    observation_space = gym.spaces.Box(0, 255, (40, 60, 3), np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.y = -12
        return self._obs(), {}

    def _obs(self):
        f = np.full((40, 60, 3), 255, np.uint8)
        if self.y >= 0:
            f[self.y : self.y + 4, 20:24] = (200, 30, 30)
        return f

    def step(self, action):
        self.y += 3
        return self._obs(), 0.0, False, False, {}


def _ball_spec():
    spec = fwm_gym.load_spec("cartpole").to_dict()
    spec.update(
        name="ball",
        frame_size=[40, 60],
        objects=[{"name": "ball", "colors": [[200, 30, 30]]}],
        safety={"kind": "coord_range", "params": {"object": "ball", "axis": "y", "low": 0.0, "high": 0.9}},
        termination=None,
        constraints=[],
        history=3,
    )
    return spec


def test_reset_waits_until_every_object_is_in_view():
    env = FoundationWorldEnv(_LateBallEnv(), _ball_spec(), predictor="constant-velocity")
    _, info = env.reset(seed=0)
    assert info["reset_waited"] >= 2 and info["latent"]["ball"][1] >= 0
    env = FoundationWorldEnv(_LateBallEnv(), _ball_spec(), predictor="constant-velocity", max_wait_steps=1)
    with pytest.raises(ValueError, match="found no \\['ball'\\]"):
        env.reset(seed=0)


def test_object_missing_from_an_earlier_reset_frame_is_backfilled_and_counted():
    env = FoundationWorldEnv(_LateBallEnv(), _ball_spec(), predictor="constant-velocity")
    blank = np.full((40, 60, 3), 255, np.uint8)
    seen = blank.copy()
    seen[10:14, 20:24] = (200, 30, 30)
    _, info = env.reset(options={"frames": [blank, seen, seen], "actions": [0, 0]})
    assert info["reset_backfilled"] == 1


def test_short_soak_memory_stays_flat():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"
    module_spec = importlib.util.spec_from_file_location("soak", path)
    soak = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(soak)
    result = soak.soak("FWM-CartPole-v0", 3000, predictor="constant-velocity")
    assert result["episodes"] > 1 and result["fallbacks"] == {}
    assert result["rss_end_mib"] - result["rss_first_episode_mib"] < 50


def test_render_fps_comes_from_the_real_env_and_render_mode_none_is_honoured():
    assert gym.make("FWM-Robot-v0", predictor="constant-velocity").metadata["render_fps"] == 20
    assert gym.make("FWM-CartPole-v0", predictor="constant-velocity").metadata["render_fps"] == 50
    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", render_mode=None)
    assert env.render_mode is None
    frame, _ = env.reset(seed=0)
    assert env.render() is None and frame.shape == (96, 144, 3)  # observations are still frames
    with pytest.raises(ValueError, match="render_mode None or 'rgb_array'"):
        FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity", render_mode="ansi")


def test_a_latent_observation_rebuilds_a_frame_only_when_rendered_and_it_is_the_frame_observations():
    # The pymunk cart pole's pole turns about its hinge: the lazy rebuild draws the affine warp too.
    frame_env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    latent_env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", observation="latent")
    frame_env.reset(seed=3)
    latent_env.reset(seed=3)
    assert np.array_equal(latent_env.render(), frame_env.render())  # the last real frame
    from fwm_gym.gym.vector import find_world

    world = find_world(latent_env)
    for a in (1, 1, 0, 1):
        frame, *_ = frame_env.step(a)
        _, _, _, _, info = latent_env.step(a)
        assert world._step is not None and world._step.frame is None and info["pixels_clipped"] == {}  # nothing drawn yet
        assert np.array_equal(latent_env.render(), frame)
        assert world._step.frame is not None  # drawn once, kept
    assert world.imagination is not None and world.imagination._rebuilder is not None


def test_reset_leaves_the_users_action_space_seed_alone():
    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    env.action_space.seed(123)
    reference = gym.spaces.Discrete(2, seed=123)
    expected = [int(reference.sample()) for _ in range(20)]
    env.reset(seed=0)  # random warm-up actions from the wrapper's own generator
    assert [int(env.action_space.sample()) for _ in range(20)] == expected
    # ... and the warm-up itself stays seeded by reset.
    a = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    assert np.array_equal(a.reset(seed=5)[0], env.reset(seed=5)[0])


def test_unwrapped_is_the_real_simulator_and_the_imagined_state_is_the_wrappers():
    from fwm_envs.cartpole import CartPolePixelsEnv
    from fwm_gym.gym.vector import find_world

    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity")
    env.reset(seed=0)
    real_state = env.unwrapped.state.copy()
    _, _, _, _, info = env.step(1)
    assert isinstance(env.unwrapped, CartPolePixelsEnv)
    assert np.array_equal(env.unwrapped.state, real_state)  # the real env is not stepped
    assert find_world(env).imagination.latest() == info["latent"]


def test_record_video_on_a_surrogate(tmp_path):
    pytest.importorskip("moviepy")
    env = gym.wrappers.RecordVideo(
        gym.make("FWM-CartPole-v0", predictor="constant-velocity"), str(tmp_path / "videos"), episode_trigger=lambda e: True
    )
    env.reset(seed=0)
    for _ in range(30):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    env.close()
    videos = list((tmp_path / "videos").glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_reset_frames_are_checked_against_m_and_actions_said_plainly(scene):
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")  # m = 4
    frames = [scene(cart_x=60.0 + i) for i in range(10)]
    with pytest.raises(ValueError, match=r"at most m=4 frames in options\['frames'\].*got 10; pass the last 4, or make the env with history=10"):
        env.reset(options={"frames": frames, "actions": [1] * 9})
    _, info = env.reset(options={"frames": frames[-4:], "actions": [1] * 3})  # m frames
    assert info["real_frames"] == 4
    _, info = env.reset(options={"frames": frames[-2:], "actions": [1]})  # fewer: a shorter history, said in info
    assert info["real_frames"] == 2
    with pytest.raises(ValueError, match=r"options\['actions'\] to be the 1 actions between the 2 frames, got None"):
        env.reset(options={"frames": frames[:2], "actions": None})
    with pytest.raises(ValueError, match=r"Expected options\['actions'\]: the 1 actions between the 2 frames, got none"):
        env.reset(options={"frames": frames[:2]})
    with pytest.raises(ValueError, match=r"options\['actions'\] to be a sequence of 1 actions, got int"):
        env.reset(options={"frames": frames[:2], "actions": 1})
    with pytest.raises(ValueError, match=r"Expected options\['frames'\] with options\['actions'\]"):
        env.reset(options={"actions": [1]})
    with pytest.raises(ValueError, match=r"options\['frames'\]\[1\]: Expected an \(H, W\)"):
        env.reset(options={"frames": [frames[0], np.zeros((5, 5, 7), np.uint8)], "actions": [1]})
    assert env.reset(options={"frames": frames[:1]})[1]["real_frames"] == 1  # one frame needs no actions


def test_a_grayscale_reset_frame_says_why_the_objects_are_missing(scene):
    env = FoundationWorldEnv(gym.make("CartPole-v1", render_mode="rgb_array"), predictor="constant-velocity")
    gray = scene(cart_x=60.0).mean(axis=2).astype(np.uint8)  # what a gray render gives
    with pytest.raises(ValueError, match=r"found no \[.*\].*the frame is grayscale \(R = G = B everywhere"):
        env.reset(options={"frames": [gray]})
    blank = np.full((100, 150, 3), 255, np.uint8)
    with pytest.raises(ValueError, match=r"the frame is one colour everywhere \(255, 255, 255\)"):
        env.reset(options={"frames": [blank]})
