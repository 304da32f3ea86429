"""PPO with rl-zoo's settings, annealed over the run, on the real world or in an MLP world
fitted on 5,000 random real steps (imagined episodes from its reset states), scored on 5
deterministic real episodes after every tenth of the run (docs/lab/dream.md, 2026-12-18).

python ppo_check.py real|dream WORLD STEPS GAMMA [--old-latent]

--old-latent drops the hinged objects' angle and rate from the observation (the latent before
2026-12-18: its first entries are unchanged).
"""

import sys
import time

import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

import fwm_gym  # noqa: F401
import fwm_gym.pipeline.observation as obs_module
import fwm_gym.training.surrogate as surrogate_module
from fwm_gym.training.agent import make_agent
from fwm_gym.training.dream import anneal_agent
from fwm_gym.training.ensemble import Ensemble
from fwm_gym.training.real import Experience, real_env, run_episode
from fwm_gym.world.worlds import get_world

torch.set_num_threads(1)
mode, world, steps, gamma = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
if "--old-latent" in sys.argv:
    full_vector, full_space = obs_module.latent_vector, obs_module.latent_space

    def old_size(spec):
        return full_space(spec).shape[0] - 2 * sum(o.pivot is not None for o in spec.objects)

    def old_vector(spec, xy):
        return full_vector(spec, xy)[: old_size(spec)]

    def old_space(spec):
        import gymnasium as gym

        return gym.spaces.Box(-np.inf, np.inf, (old_size(spec),), np.float32)

    for module in (obs_module, surrogate_module):
        module.latent_vector, module.latent_space = old_vector, old_space
w = get_world(world)
spec, m = w.world_spec, w.world_spec.history
env = real_env(w.name)
if mode == "real":
    venv = VecMonitor(DummyVecEnv([lambda: real_env(w.name) for _ in range(8)]))
else:
    rng, exp, s = np.random.default_rng(0), Experience(w.name), 0
    while exp.transitions < 5000:
        exp.episodes.append(run_episode(env, lambda o: int(rng.integers(2)), 10**8 + s, 1.0, rng))
        s += 1
    ens = Ensemble(spec, m, 2, 1, 600, 200)
    ens.fit(exp.windows(m), 0)
    starts = exp.starts(m, first=True)
    venv = VecMonitor(surrogate_module.DreamVecEnv(spec, ens, exp.starts(m), env.action_space, 8, 500, seed=0, first_starts=starts, first_share=1.0))
norm = VecNormalize(venv, norm_obs=True, norm_reward=False)
model = make_agent("PPO", norm, 0, gamma=gamma)
scheds = anneal_agent(model, steps)
tic = time.time()
for k in range(10):
    for sched in scheds:
        sched.before, sched.call = model.num_timesteps, steps // 10
    model.learn(steps // 10, reset_num_timesteps=False)
    norm.training = False
    rets = [
        run_episode(env, lambda o: int(model.predict(norm.normalize_obs(o[None]), deterministic=True)[0][0]), 5 * 10**8 + 10 * k + i).ret
        for i in range(5)
    ]
    norm.training = True
    trained = float(np.mean([e["r"] for e in model.ep_info_buffer]))
    print(mode, model.num_timesteps, f"training return {trained:.1f}", f"real {np.mean(rets):.1f}", f"{time.time() - tic:.0f}s", flush=True)
