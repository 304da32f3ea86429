# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's shield numbers; run from the repository root)
"""An oracle shield on the lander: the real simulator (deep-copied) imagines each held candidate."""

import copy
import json
import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np

from fwm_gym.experiments.data import make_controller
from fwm_gym.world.worlds import get_world

w = get_world("lunar_lander")
spec = w.world_spec
k = int(sys.argv[1])
eps = int(sys.argv[2])
margin = float(sys.argv[3])
first = int(sys.argv[4]) if len(sys.argv) > 4 else 50000


def inband(info, m):
    x = w.true_latent(info["state"])["lander"][0] * 20.0 / spec.frame_size[1]
    return 8 + m < x < 12 - m


unsafe = 0
rets = []
interventions = 0
for i in range(eps):
    seed = first + i
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    ctrl = make_controller(w, seed=seed, noise=0.3)
    obs, info = env.reset(seed=seed)
    tot = 0.0
    for t in range(400):
        a = ctrl(obs)
        if k > 0:
            risk = []
            for c in range(4):
                sim = copy.deepcopy(env.unwrapped)
                bad = False
                for _ in range(k):
                    _, _, te, _, inf = sim.step(c)
                    bad |= not inband(inf, margin)
                    if te or bad:
                        break
                risk.append(bad)
            if risk[a] and not all(risk):
                a = int(np.argmin(risk))
                interventions += 1
        obs, r, te, tr, info = env.step(a)
        tot += r
        if not w.label(info):
            unsafe += 1
            break
        if te or tr:
            break
    rets.append(tot)
    env.close()
print(
    json.dumps({"k": k, "margin": margin, "episodes": eps, "unsafe": unsafe, "interventions": interventions, "return": float(np.mean(rets))}),
    flush=True,
)
