"""Rewards from the world spec on the latent, safety costs, and the latent observation."""

from __future__ import annotations

import math
import types

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.pipeline.observation import LatentObservation, latent_vector
from fwm_gym.world.rest import at_rest
from fwm_gym.world.rewards import RewardSpec, Transition, reward_of
from fwm_gym.world.spec import WorldSpec, load_spec
from fwm_gym.world.worlds import get_world


def _lander_actions(rng: np.random.Generator, state: np.ndarray) -> int:
    """Gymnasium's lander heuristic on the true state, a random action 30% of the time."""
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = types.SimpleNamespace(unwrapped=types.SimpleNamespace(continuous=False))
    return int(rng.integers(4)) if rng.random() < 0.3 else int(heuristic(env, state))


def test_lander_spec_reward_sign_follows_the_real_reward_on_the_true_latent():
    # The real pymunk lander returns Gymnasium's shaped reward from its true state (angle and
    # legs included); the spec's reward sees only the lander's centroid (true latent of the same
    # state) and the action's fuel cost; the terminal +100 is the spec's rest rule on the track.
    # Measured: 97% of 523 steps over 4 episodes agree in sign, correlation 0.91.
    pytest.importorskip("Box2D")  # Gymnasium's heuristic lives in its box2d module
    world = get_world("lunar_lander")
    spec = world.world_spec
    env = gym.make(world.real_id)
    rng = np.random.default_rng(0)
    assert spec.rest is not None
    agree, real_rewards, spec_rewards = [], [], []
    for episode in range(4):
        _, info = env.reset(seed=episode)
        latents, actions = [world.true_latent(info["state"])], []
        done = False
        while not done:
            action = _lander_actions(rng, info["state"])
            _, real, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            latents.append(world.true_latent(info["state"]))
            actions.append(action)
            xy = np.array([[z[n] for n in spec.object_names] for z in latents])
            rested = terminated and at_rest(spec.rest, spec.object_names, xy, actions, latents[-1], spec.frame_size)
            mine = reward_of(spec.reward, Transition(latents[-3:], action, terminated, spec.frame_size, rested))
            agree.append(np.sign(mine) == np.sign(real))
            real_rewards.append(real)
            spec_rewards.append(mine)
    assert len(agree) > 300
    assert np.mean(agree) >= 0.9
    assert np.corrcoef(real_rewards, spec_rewards)[0, 1] > 0.8
    assert real_rewards[-1] in (100.0, -100.0) and np.sign(spec_rewards[-1]) == np.sign(real_rewards[-1])


@pytest.mark.parametrize("env_id", ["FWM-LunarLander-v0", "FWM-GymLunarLander-v0"])
def test_lander_surrogate_reward_is_not_constant(env_id):
    if env_id == "FWM-GymLunarLander-v0":
        pytest.importorskip("Box2D")
    env = gym.make(env_id, predictor="constant-velocity")
    rewards = []
    for seed in range(2):
        env.reset(seed=seed)
        for _ in range(40):
            _, reward, terminated, truncated, info = env.step(int(env.action_space.sample()))
            rewards.append(reward)
            assert info["cost"] == (0.0 if info["safe"] else 1.0)
            if terminated or truncated:
                assert reward in (100.0, -100.0)
                break
    assert len(set(np.round(rewards, 6))) > 5
    assert any(r < 0 for r in rewards) and any(r > 0 for r in rewards)


def test_constant_and_indicator_rewards_and_the_specs_that_use_them():
    upright = {"cart": (72.0, 67.0), "pole": (72.0, 50.0)}
    cartpole = load_spec("cartpole_pymunk")
    assert reward_of(cartpole.reward, Transition([upright], 0, True, cartpole.frame_size)) == 1.0  # Gymnasium pays the last step too
    robot = load_spec("robot")
    near = {"robot": (50.0, 50.0), "mover": (52.0, 50.0), "box_a": (10.0, 10.0), "box_b": (90.0, 90.0)}
    far = {**near, "mover": (80.0, 20.0)}
    assert reward_of(robot.reward, Transition([near], 0, False, robot.frame_size)) == 0.0
    assert reward_of(robot.reward, Transition([far], 0, False, robot.frame_size)) == 1.0


def test_reward_spec_errors_name_the_json_path_and_the_old_field_still_reads():
    data = load_spec("lunar_lander").to_dict()
    with pytest.raises(ValueError, match=r"^reward\.params\.pad_x: expected a number, got 'a'$"):
        WorldSpec.from_dict({**data, "reward": {"kind": "lander_shaping", "params": {"object": "lander", "pad_x": "a"}}})
    with pytest.raises(ValueError, match=r"^reward\.kind: Unknown reward kind 'gold'; known: \["):
        WorldSpec.from_dict({**data, "reward": {"kind": "gold"}})
    with pytest.raises(ValueError, match=r"^reward\.params\.object: unknown object 'ship'"):
        WorldSpec.from_dict({**data, "reward": {"kind": "lander_shaping", "params": {"object": "ship"}}})
    with pytest.raises(ValueError, match=r"^reward\.params\.speed: unknown parameter of reward 'lander_shaping'"):
        WorldSpec.from_dict({**data, "reward": {"kind": "lander_shaping", "params": {"object": "lander", "speed": 1}}})
    old = {k: v for k, v in data.items() if k != "reward"}
    assert WorldSpec.from_dict({**old, "reward_per_step": 2.0}).reward == RewardSpec("constant", {"value": 2.0})
    spec = load_spec("lunar_lander")
    assert WorldSpec.from_json(spec.to_json()) == spec


def test_lander_terminal_reward_is_landing_or_crash():
    spec = load_spec("lunar_lander")
    h, w = spec.frame_size

    def upright(x, y, tilt=0.0):  # the lander and its heading point, 0.1 of the frame height above it
        return {"lander": (x, y), "lander_nose": (x - 0.1 * h * math.sin(tilt), y - 0.1 * h * math.cos(tilt))}

    slow = [upright(72.0, 0.69 * h - 0.02), upright(72.0, 0.69 * h - 0.01), upright(72.0, 0.69 * h)]
    fast = [upright(72.0, 0.69 * h - 4), upright(72.0, 0.69 * h - 2), upright(72.0, 0.69 * h)]
    # Coming to rest (the spec's rest rule) lands; any other end is a crash, however slow the
    # touchdown: the shipped spec's landing_speed is 0, so only resting lands, as in Gymnasium.
    assert reward_of(spec.reward, Transition(slow, 0, True, spec.frame_size, rested=True)) == 100.0
    assert reward_of(spec.reward, Transition(slow, 0, True, spec.frame_size)) == -100.0
    assert reward_of(spec.reward, Transition(fast, 0, True, spec.frame_size)) == -100.0
    touchdown = spec.replace(reward=RewardSpec("lander_shaping", {**spec.reward.params, "landing_speed": 0.5}))
    assert reward_of(touchdown.reward, Transition(slow, 0, True, spec.frame_size)) == 100.0
    assert reward_of(touchdown.reward, Transition(fast, 0, True, spec.frame_size)) == -100.0
    # Moving towards the pad, slowing down, earns a positive shaped reward; the main engine costs 0.3.
    falling = [upright(72.0, 20.0), upright(72.0, 21.0), upright(72.0, 21.9)]
    coast = reward_of(spec.reward, Transition(falling, 0, False, spec.frame_size))
    assert coast > 0 and reward_of(spec.reward, Transition(falling, 2, False, spec.frame_size)) == pytest.approx(coast - 0.3)
    # Tilting by 0.1 rad in the step costs Gymnasium's 100 per radian, either way.
    for tilt in (0.1, -0.1):
        tilting = [*falling[:2], upright(72.0, 21.9, tilt)]
        assert reward_of(spec.reward, Transition(tilting, 0, False, spec.frame_size)) == pytest.approx(coast - 10.0)


@pytest.mark.parametrize("env_id", ["fwm/CartPolePixels-v0", "fwm/LunarLanderPixels-v0", "fwm/RobotObstacles-v0"])
def test_real_worlds_report_cost(env_id):
    kwargs = {"terminate": False} if "CartPole" in env_id else {}
    env = gym.make(env_id, **kwargs)
    _, info = env.reset(seed=0)
    costs = [info["cost"]]
    env.action_space.seed(0)
    for _ in range(150):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert info["cost"] == (0.0 if info["safe"] else 1.0)
        costs.append(info["cost"])
        if terminated or truncated:
            break
    assert costs[0] == 0.0


def test_cartpole_surrogate_cost_is_one_when_the_pole_is_down():
    # Hand the surrogate reset frames of a pole lying past 45 degrees.
    real = gym.make("fwm/CartPolePixels-v0", terminate=False)
    frames = []
    for theta in (1.0, 1.01):
        frames.append(real.reset(options={"state": [0.0, 0.0, theta, 0.0]})[0])
    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", max_episode_steps=5)
    _, info = env.reset(options={"frames": frames, "actions": [0]})
    assert not info["safe"] and info["cost"] == 1.0
    _, _, _, _, info = env.step(0)
    assert info["cost"] == 1.0


def test_latent_observation_is_the_predicted_centroids_their_velocities_and_the_poles_angle():
    env = gym.make("FWM-CartPole-v0", predictor="constant-velocity", observation="latent")
    spec = load_spec("cartpole_pymunk")
    obs, info = env.reset(seed=3)
    assert env.observation_space.shape == (8,) and env.observation_space.contains(obs)
    h, w = spec.frame_size
    cart, pole = info["latent"]["cart"], info["latent"]["pole"]
    assert obs[:3] == pytest.approx([2 * cart[0] / w - 1, 2 * pole[0] / w - 1, 2 * pole[1] / h - 1], abs=1e-5)
    obs2, _, _, _, info2 = env.step(1)
    # Constant velocity moves the cart by its velocity; the pole is then kept at its length
    # from the pivot (the spec's rigid link; the cart's centroid here, pivot_dy = 0), and the
    # velocities are the positions' change.
    assert obs2[0] == pytest.approx(obs[0] + obs[3] / 50.0, abs=1e-5)
    cart2, pole2 = info2["latent"]["cart"], info2["latent"]["pole"]
    assert obs2[:3] == pytest.approx([2 * cart2[0] / w - 1, 2 * pole2[0] / w - 1, 2 * pole2[1] / h - 1], abs=1e-5)
    assert obs2[3:6] == pytest.approx((obs2[:3] - obs[:3]) * 50.0, abs=1e-3)
    assert math.dist(pole2, cart2) == pytest.approx(math.dist(pole, cart), abs=1e-6)
    # The pole's angle about its pivot (0 upright, positive leaning right) and its change.
    angle = [math.atan2(p[0] - c[0], c[1] - p[1]) for p, c in ((pole, cart), (pole2, cart2))]
    assert obs[6] == pytest.approx(angle[0], abs=1e-5) and obs2[6:] == pytest.approx([angle[1], (angle[1] - angle[0]) * 50.0], abs=1e-4)
    assert env.render().shape == (96, 144, 3)  # rendering still shows the imagined frame
    with pytest.raises(ValueError, match=r"Expected observation one of 'frame', 'latent', got 'pixels'"):
        gym.make("FWM-CartPole-v0", predictor="constant-velocity", observation="pixels")


def test_latent_observation_in_the_vector_envs():
    from fwm_gym.gym.vector import make_vec_env

    venv = make_vec_env("FWM-CartPole-v0", 3, seed=0, predictor="constant-velocity", env_kwargs={"observation": "latent"})
    assert venv.reset().shape == (3, 8)
    obs, rewards, dones, infos = venv.step([0, 1, 0])
    assert obs.shape == (3, 8) and obs.dtype == np.float32
    gvec = gym.make_vec("FWM-CartPole-v0", num_envs=2, predictor="constant-velocity", observation="latent")
    obs, _ = gvec.reset(seed=0)
    assert obs.shape == (2, 8) and gvec.single_observation_space.shape == (8,)


def test_real_env_latent_observation_matches_the_surrogates_definition():
    world = get_world("cartpole")
    segmented = LatentObservation(gym.make(world.real_id), world.spec_name)
    exact = LatentObservation(gym.make(world.real_id), world.spec_name, true_latent=lambda info: world.true_latent(info["state"]))
    a, _ = segmented.reset(seed=1)
    b, info = exact.reset(seed=1)
    assert a[3:6].tolist() == [0.0, 0.0, 0.0] and a[7] == 0.0  # one frame: no velocity yet
    for action in (1, 1, 0):
        a, *_ = segmented.step(action)
        b, _, _, _, info = exact.step(action)
    xy = np.array([[info["latent"]["cart"], info["latent"]["pole"]]])
    assert b[:3] == pytest.approx(latent_vector(world.world_spec, xy)[:3], abs=1e-6)
    # Segmentation measures the exact centroids to a fraction of a pixel (the pole's y sits ~0.45 px
    # above the true latent's: 0.01 in frame-normalised units).
    assert a[:3] == pytest.approx(b[:3], abs=0.02)
    assert b[6:7] == pytest.approx(latent_vector(world.world_spec, xy)[6:7], abs=1e-6)
    assert a[6] == pytest.approx(b[6], abs=0.03)  # the pole's angle, radians
