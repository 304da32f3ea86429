"""Every registered id of the package: the pymunk worlds and their imagined surrogates."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import fwm_gym  # noqa: F401
from fwm_gym.world.worlds import all_worlds

REAL_IDS = sorted(w.real_id for w in all_worlds() if w.own_env)
SURROGATE_IDS = sorted(w.surrogate_id for w in all_worlds())


def _needs(env_id):
    if env_id == "FWM-GymLunarLander-v0":
        pytest.importorskip("Box2D")


def _no_warnings(fn, *args, accepted=()):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args)
    return [str(w.message) for w in caught if not any(a in str(w.message) for a in accepted)]


@pytest.mark.parametrize("env_id", REAL_IDS)
def test_real_world_passes_the_checkers(env_id):
    from stable_baselines3.common.env_checker import check_env

    assert _no_warnings(gym_check_env, gym.make(env_id).unwrapped) == []
    assert _no_warnings(check_env, gym.make(env_id)) == []


@pytest.mark.parametrize("env_id", REAL_IDS)
def test_real_world_is_seeded_and_tells_the_truth(env_id):
    def rollout():
        env = gym.make(env_id)
        frame, info = env.reset(seed=7)
        env.action_space.seed(7)
        frames, states = [frame], [info["state"]]
        for _ in range(15):
            frame, _, terminated, _, info = env.step(env.action_space.sample())
            frames.append(frame)
            states.append(info["state"])
            assert isinstance(info["safe"], bool)
            if terminated:
                break
        return np.stack(frames), np.stack(states)

    (f1, s1), (f2, s2) = rollout(), rollout()
    assert np.array_equal(f1, f2) and np.array_equal(s1, s2)
    env = gym.make(env_id)
    env.reset(seed=0)
    assert np.array_equal(env.render(), env.unwrapped._frame())
    assert env_id in env.spec.to_json()
    with pytest.raises(ValueError, match="invalid"):
        env.step(99)
    with pytest.raises(ValueError, match="Unknown reset options"):
        env.reset(options={"no_such_option": 1})


@pytest.mark.parametrize("env_id", SURROGATE_IDS)
def test_surrogate_passes_the_checkers(env_id):
    from stable_baselines3.common.env_checker import check_env

    _needs(env_id)
    env = gym.make(env_id, predictor="constant-velocity")
    accepted = ("recommend using the raw environment",)  # an imagined world is a wrapper by design
    assert _no_warnings(gym_check_env, env, accepted=accepted) == []
    assert _no_warnings(check_env, gym.make(env_id, predictor="constant-velocity")) == []
    frame, info = env.reset(seed=1)
    assert frame.shape == env.observation_space.shape
    assert set(info["latent"]) == set(env.get_wrapper_attr("world_spec").object_names)
    frame, _, _, _, info = env.step(env.action_space.sample())
    assert np.array_equal(env.render(), frame)
    assert env_id in env.spec.to_json()


def test_cartpole_physics_matches_gymnasium():
    """Same start and actions: same termination step (within 2), state close (explicit Euler vs pymunk)."""
    real = gym.make("CartPole-v1").unwrapped
    ours = gym.make("fwm/CartPolePixels-v0").unwrapped
    for seed in range(3):
        start, _ = real.reset(seed=seed)
        ours.reset(options={"state": start})
        rng = np.random.default_rng(seed)
        ends = {}
        for t in range(200):
            a = int(rng.integers(2))
            s_real, _, done_real, _, _ = real.step(a)
            _, _, done_ours, _, info = ours.step(a)
            if t == 9:
                # velocities within 10%, angle within 20% (Gymnasium integrates with explicit Euler)
                assert info["state"][[1, 3]] == pytest.approx(s_real[[1, 3]], rel=0.1, abs=0.02)
                assert info["state"][2] == pytest.approx(s_real[2], rel=0.2, abs=0.01)
            for name, done in (("real", done_real), ("ours", done_ours)):
                if done and name not in ends:
                    ends[name] = t
            if len(ends) == 2:
                break
        assert abs(ends["real"] - ends["ours"]) <= 2, ends


def test_lander_fall_time_matches_gymnasium():
    """Engines off from Gymnasium's start: first leg contact within 3 steps (about 1-1.6 s)."""
    pytest.importorskip("Box2D")
    for seed in range(3):
        real = gym.make("LunarLander-v3").unwrapped
        real.reset(seed=seed)
        p, v = real.lander.position, real.lander.linearVelocity
        ours = gym.make("fwm/LunarLanderPixels-v0").unwrapped
        ours.reset(seed=seed, options={"initial": (p.x, p.y, v.x, v.y)})
        contact = {}
        for t in range(300):
            s_real, *_ = real.step(0)
            _, _, _, _, info = ours.step(0)
            if "real" not in contact and (s_real[6] or s_real[7]):
                contact["real"] = t
            if "ours" not in contact and (info["state"][6] or info["state"][7]):
                contact["ours"] = t
            if len(contact) == 2:
                break
        assert abs(contact["real"] - contact["ours"]) <= 3, contact


def test_lander_main_engine_matches_gymnasium():
    pytest.importorskip("Box2D")
    real = gym.make("LunarLander-v3").unwrapped
    real.reset(seed=0)
    ours = gym.make("fwm/LunarLanderPixels-v0").unwrapped
    ours.reset(seed=0)
    v_real, v_ours = real.lander.linearVelocity.y, ours.lander.velocity.y
    for _ in range(10):
        real.step(2)
        ours.step(2)
    assert ours.lander.velocity.y - v_ours == pytest.approx(real.lander.linearVelocity.y - v_real, rel=0.05)


def test_lander_state_and_safety_band():
    env = gym.make("fwm/LunarLanderPixels-v0")
    _, info = env.reset(seed=0, options={"initial": (10.0, 10.0, 0.0, 0.0)})
    assert info["safe"] and info["state"][0] == pytest.approx(0.0, abs=0.01)
    _, info = env.reset(seed=0, options={"initial": (13.0, 10.0, 0.0, 0.0)})
    assert not info["safe"]


def test_robot_placement_is_resampled_away_from_obstacles():
    env = gym.make("fwm/RobotObstacles-v0")
    for seed in range(30):
        _, info = env.reset(seed=seed)
        assert info["min_gap"] > 2 * env.unwrapped.safe_distance
        assert info["placement_attempts"] >= 1
    with pytest.raises(ValueError, match="outside every obstacle"):
        env.reset(options={"robot": (3.0, 6.5)})  # the centre of box_a


def test_robot_unsafe_and_collision():
    env = gym.make("fwm/RobotObstacles-v0")
    _, info = env.reset(seed=0, options={"robot": (3.0, 4.5)})  # below box_a
    assert info["safe"]
    for _ in range(40):
        _, reward, terminated, _, info = env.step(1)  # up, into box_a
        if not info["safe"]:
            assert reward == 0.0
        if terminated:
            break
    assert terminated and not info["safe"]
