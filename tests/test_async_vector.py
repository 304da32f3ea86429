"""Gymnasium's AsyncVectorEnv forks workers after building a dummy env in the parent: building
an imagined world must not load the LLM (torch's thread pool, started in the parent, deadlocks
forked children). The model loads on the first prediction, in each worker."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import gymnasium as gym
import pytest

import fwm_gym  # noqa: F401


def test_building_an_llm_world_loads_no_model():
    env = gym.make("FWM-CartPole-v0")
    backend = env.get_wrapper_attr("predictor").backend
    assert not backend.loaded
    env.reset(seed=0)  # the real env's warm-up frames: still no model
    assert not backend.loaded
    env.close()


def test_make_vec_env_takes_the_predictor_from_env_kwargs_too():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from fwm_gym.gym.vector import make_vec_env

    venv = make_vec_env("FWM-CartPole-v0", n_envs=2, vec_env_cls=DummyVecEnv, env_kwargs={"predictor_kwargs": {"max_context_steps": 5}})
    predictors = {id(env.get_wrapper_attr("predictor")) for env in venv.envs}
    assert len(predictors) == 1 and venv.envs[0].get_wrapper_attr("predictor").max_context_steps == 5
    venv.close()
    venv = make_vec_env("FWM-CartPole-v0", n_envs=1, vec_env_cls=DummyVecEnv, env_kwargs={"predictor": "constant-velocity"})
    assert type(venv.envs[0].get_wrapper_attr("predictor")).__name__ != "LLMPredictor"
    venv.close()


# The dequantised-weights cache is built once, in a process of its own, before any fork: on a
# cold cache two forked workers would otherwise both dequantise the GGUF at once.
_CACHE = textwrap.dedent(
    """
    from fwm_gym.predict.llm.embedded import embedded_model_dir, ensure_weights, resolve_dtype
    ensure_weights(embedded_model_dir(), None, resolve_dtype("auto"))
    """
)

_ASYNC = textwrap.dedent(
    """
    import numpy as np, gymnasium as gym, fwm_gym
    envs = gym.make_vec("FWM-CartPole-v0", num_envs=2, vectorization_mode="async")
    envs.reset(seed=0)
    for a in ([0, 1], [1, 1]):
        obs, rewards, terminated, truncated, infos = envs.step(np.array(a))
    assert obs.shape[0] == 2 and obs.dtype == np.uint8, obs.shape
    assert all(n > 0 for n in infos["predictor"]["tokens_generated"]), infos["predictor"]
    envs.close()
    print("async ok")
    """
)


@pytest.mark.slow
def test_async_vector_env_with_the_default_llm_does_not_hang():
    # In a subprocess with a timeout, so that a deadlock fails the test instead of blocking it.
    cache = subprocess.run([sys.executable, "-c", _CACHE], capture_output=True, text=True, timeout=420)
    assert cache.returncode == 0, cache.stderr[-2000:]
    try:
        out = subprocess.run([sys.executable, "-c", _ASYNC], capture_output=True, text=True, timeout=420)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"gym.make_vec(..., vectorization_mode='async') hung for {exc.timeout} s")
    assert out.returncode == 0 and "async ok" in out.stdout, out.stderr[-2000:]
