"""PPO with rl-zoo's settings, annealed, on Gymnasium's CartPole-v1 observing its own 4-D
state (docs/lab/dream.md, 2026-12-18): the reference the latent observations are held to.

python ppo_plain.py STEPS
"""

import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

from fwm_gym.training.agent import make_agent
from fwm_gym.training.dream import anneal_agent

torch.set_num_threads(1)
steps = int(sys.argv[1])
norm = VecNormalize(VecMonitor(DummyVecEnv([lambda: gym.make("CartPole-v1") for _ in range(8)])), norm_obs=True, norm_reward=False)
model = make_agent("PPO", norm, 0)
scheds = anneal_agent(model, steps)
env, tic = gym.make("CartPole-v1"), time.time()
for k in range(10):
    for sched in scheds:
        sched.before, sched.call = model.num_timesteps, steps // 10
    model.learn(steps // 10, reset_num_timesteps=False)
    norm.training = False
    rets = []
    for i in range(5):
        o, _ = env.reset(seed=5 * 10**8 + 10 * k + i)
        ret, done = 0.0, False
        while not done:
            o, r, terminated, truncated, _ = env.step(int(model.predict(norm.normalize_obs(o[None]), deterministic=True)[0][0]))
            ret, done = ret + float(r), terminated or truncated
        rets.append(ret)
    norm.training = True
    print(model.num_timesteps, f"real {np.mean(rets):.1f}", f"{time.time() - tic:.0f}s", flush=True)
