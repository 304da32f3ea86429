# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""PPO with rl-zoo's LunarLander settings on the *real* pymunk lander, observing either its true
8-D state or the package's latent vector (centroid, velocity; no angle): can any agent learn
the lander from the latent at all? Scored on 5 deterministic real episodes every tenth of the run.

python docs/lab/dream/probes/ppo_lander.py {state,latent,latent4} STEPS

latent4: the latent vectors of the last 4 steps stacked (SB3's VecFrameStack), from which the
tilt can be read off the accelerations while an engine fires.

The state and latent logs were made before the scoring loop moved into a one-env vector env (for
the stacking); the starts, seeds and policy calls are the same.
"""

import sys

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecFrameStack

import fwm_gym  # noqa: F401
from _lander_ppo_loop import OLD, train_and_score  # the OLD spec (no heading point) and the PPO loop
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.world.worlds import get_world

torch.set_num_threads(1)
what, steps = sys.argv[1], int(sys.argv[2])
w = get_world("lunar_lander")


class State(gym.ObservationWrapper):
    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (8,), np.float32)
        self._last = np.zeros(8, np.float32)

    def reset(self, **kw):
        _, info = self.env.reset(**kw)
        self._last = np.asarray(info["state"], np.float32)
        return self._last, info

    def step(self, a):
        _, r, te, tr, info = self.env.step(a)
        self._last = np.asarray(info["state"], np.float32)
        return self._last, r, te, tr, info

    def observation(self, o):
        return self._last


def make():
    env = gym.make(w.real_id, render_mode="rgb_array")
    return State(env) if what == "state" else LatentObservation(env, OLD, true_latent=lambda info: w.true_latent(info["state"]))


train_and_score(what, steps, make, (lambda v: VecFrameStack(v, 4)) if what == "latent4" else (lambda v: v))
