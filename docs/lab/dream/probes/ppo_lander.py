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
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecMonitor, VecNormalize

import fwm_gym  # noqa: F401
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.world.spec import WorldSpec, load_spec
from fwm_gym.world.worlds import get_world

torch.set_num_threads(1)
what, steps = sys.argv[1], int(sys.argv[2])
w = get_world("lunar_lander")
# The lander's spec before its heading point (lander_nose), as when the logs were made: the
# latent is the centroid and its velocity, no angle.
_spec = load_spec("lunar_lander").to_dict()
_spec["objects"], _spec["constraints"] = _spec["objects"][:1], []
_spec["reward"]["params"].pop("heading")
OLD = WorldSpec.from_dict(_spec)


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


def scorer():
    """The deterministic scoring loop's env: one env in a vector, stacked like training's."""
    v = DummyVecEnv([make])
    return VecFrameStack(v, 4) if what == "latent4" else v


venv = VecMonitor(DummyVecEnv([make for _ in range(16)]))
if what == "latent4":
    venv = VecFrameStack(venv, 4)
norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
model = PPO("MlpPolicy", norm, n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01, seed=0, device="cpu")
env, tic = scorer(), time.time()
for k in range(10):
    model.learn(steps // 10, reset_num_timesteps=False)
    norm.training = False
    rets = []
    for i in range(5):
        env.seed(5 * 10**8 + 10 * k + i)
        o = env.reset()
        ret, done = 0.0, False
        while not done:
            o, r, d, _ = env.step(model.predict(norm.normalize_obs(o), deterministic=True)[0])
            ret, done = ret + float(r[0]), bool(d[0])
        rets.append(ret)
    norm.training = True
    print(what, model.num_timesteps, f"real {np.mean(rets):.1f}", f"{time.time() - tic:.0f}s", flush=True)
