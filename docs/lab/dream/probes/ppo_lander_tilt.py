# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""PPO with rl-zoo's LunarLander settings on the *real* pymunk lander, observing the package's
latent vector (centroid, velocity) plus the lander's tilt and its per-step change x 50 (the
cart poles' convention for hinged bodies): does the tilt close the gap to the true state
(ppo_lander.py)? Scored on 5 deterministic real episodes every tenth of the run.

python docs/lab/dream/probes/ppo_lander_tilt.py true STEPS

true: the tilt is the simulator's angle (how well perception's heading point measures it from
the frames: heading_accuracy.py). A "pixels" variant of this probe, measuring it per env and step
with a prototype of fwm_gym.pipeline.heading, was stopped before its first score (too slow in
16 envs on 2 cores) and is not reported.
"""

import sys

import gymnasium as gym
import numpy as np
import torch

import fwm_gym  # noqa: F401
from _lander_ppo_loop import OLD, train_and_score  # the OLD spec (no heading point) and the PPO loop
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.world.worlds import get_world

torch.set_num_threads(1)
what, steps = sys.argv[1], int(sys.argv[2])
assert what == "true", what
w = get_world("lunar_lander")


class Tilt(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        n = env.observation_space.shape[0] + 2
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n,), np.float32)

    def _tilt(self, info, first):
        a = float(info["state"][4])
        rate = 0.0 if first else float(np.angle(np.exp(1j * (a - self.last)))) * 50.0
        self.last = a
        return np.array([a, rate], np.float32)

    def reset(self, **kw):
        o, info = self.env.reset(**kw)
        return np.concatenate([o, self._tilt(info, True)]), info

    def step(self, a):
        o, r, te, tr, info = self.env.step(a)
        return np.concatenate([o, self._tilt(info, False)]), r, te, tr, info


def make():
    env = gym.make(w.real_id, render_mode="rgb_array")
    return Tilt(LatentObservation(env, OLD, true_latent=lambda info: w.true_latent(info["state"])))


train_and_score(what, steps, make)
