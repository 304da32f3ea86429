# ruff: noqa  (a helper of the probe scripts ppo_lander.py and ppo_lander_tilt.py)
"""What ppo_lander.py and ppo_lander_tilt.py share: the lander's spec before its heading point
(OLD: the latent is the centroid and its velocity, no angle, as when their logs were made), and
PPO with rl-zoo's LunarLander settings on 16 real envs, scored on 5 deterministic real episodes
every tenth of the run."""

import time

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

from fwm_gym.world.spec import WorldSpec, load_spec

_spec = load_spec("lunar_lander").to_dict()
_spec["objects"], _spec["constraints"] = _spec["objects"][:1], []
_spec["reward"]["params"].pop("heading")
OLD = WorldSpec.from_dict(_spec)


def train_and_score(what, steps, make, wrap=lambda v: v):
    """PPO on ``wrap(16 envs of make())``, scored on ``wrap(one env)``; prints each tenth's score."""
    venv = wrap(VecMonitor(DummyVecEnv([make for _ in range(16)])))
    norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
    model = PPO("MlpPolicy", norm, n_steps=1024, batch_size=64, gae_lambda=0.98, gamma=0.999, n_epochs=4, ent_coef=0.01, seed=0, device="cpu")
    env, tic = wrap(DummyVecEnv([make])), time.time()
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
