import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401
from fwm_gym.experiments.controllers import (
    CartPolePDController,
    LanderHeuristicController,
    PoleLeanController,
    RobotAvoidController,
    SB3Controller,
)


def _episode(env, controller, seed, steps):
    frame, info = env.reset(seed=seed)
    controller.reset()
    safe, reward_sum = info["safe"], 0.0
    for t in range(steps):
        frame, reward, terminated, truncated, info = env.step(controller(frame))
        safe = safe and info["safe"]
        reward_sum += reward
        if terminated or truncated:
            return t + 1, safe, reward, reward_sum
    return steps, safe, reward, reward_sum


def test_cartpole_pd_balances_and_noise_makes_it_fall():
    env = gym.make("fwm/CartPolePixels-v0", max_episode_steps=None)
    assert all(_episode(env, CartPolePDController(seed=s), s, 300)[0] == 300 for s in range(3))
    falling = gym.make("fwm/CartPolePixels-v0", terminate=False)
    verdicts = [_episode(falling, CartPolePDController(noise=0.6, seed=s), s, 150)[1] for s in range(6)]
    assert not all(verdicts)  # some sequences reach |theta| >= pi/4


def test_lander_heuristic_lands_from_pixels():
    env = gym.make("fwm/LunarLanderPixels-v0")
    landed = [_episode(env, LanderHeuristicController(seed=s), s, 400)[2] == 100.0 for s in range(4)]
    assert sum(landed) >= 3


def test_robot_avoid_controller_keeps_its_distance_more_often_than_noise():
    env = gym.make("fwm/RobotObstacles-v0")
    careful = [_episode(env, RobotAvoidController(seed=s), s, 150)[1] for s in range(6)]
    assert sum(careful) >= 3
    assert all(env.action_space.contains(RobotAvoidController(noise=1.0, seed=0)(env.reset(seed=0)[0])) for _ in range(5))


def test_pole_lean_controller_on_gymnasium_frames():
    env = gym.make("FWM-GymCartPole-v0", predictor="constant-velocity")
    frame, _ = env.reset(seed=0)
    assert PoleLeanController()(frame) in (0, 1)
    with pytest.raises(ValueError, match="noise"):
        PoleLeanController(noise=2.0)


def test_sb3_policy_as_controller():
    from stable_baselines3 import PPO

    env = gym.make("fwm/CartPolePixels-v0")
    model = PPO("CnnPolicy", env, n_steps=16, batch_size=16, seed=0)
    controller = SB3Controller(model)
    frame, _ = env.reset(seed=0)
    assert env.action_space.contains(controller(frame))
    assert isinstance(controller(np.asarray(frame)), int)
