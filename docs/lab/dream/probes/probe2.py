# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's shield numbers; run from the repository root)
"""Can any held action keep the lander in the band (real sim), and can the MLP tell them apart?"""

import copy
import json
import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np
import torch

torch.set_num_threads(1)
from fwm_gym.experiments.data import make_controller
from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.learned import load_baseline
from fwm_gym.world.worlds import get_world

w = get_world("lunar_lander")
spec = w.world_spec
pred = load_baseline("mlp_lander.pt")
k = int(sys.argv[1])
eps = int(sys.argv[2])


def band(x_px):  # world x in (8, 12)
    x = x_px * 20.0 / spec.frame_size[1]
    return 8 < x < 12


rows = []
for i in range(eps):
    seed = 50000 + i
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    ctrl = make_controller(w, seed=seed, noise=0.3)
    obs, info = env.reset(seed=seed)
    hist = [w.true_latent(info["state"])["lander"]]
    acts = []
    for t in range(400):
        if t >= 4 and t % 5 == 0:
            real_in, real_x, mlp_in, mlp_x = [], [], [], []
            for a in range(4):
                sim = copy.deepcopy(env.unwrapped)
                ok = True
                for _ in range(k):
                    _, _, te, _, inf = sim.step(a)
                    xp = w.true_latent(inf["state"])["lander"][0]
                    ok &= band(xp)
                    if te:
                        break
                real_in.append(bool(ok))
                real_x.append(float(xp))
                h = np.array(hist[-4:], float)[:, None, :]
                ac = list(acts[-3:]) + [a]
                ok = True
                for _ in range(k):
                    nxt = pred.predict([PredictionRequest(spec.object_names, h, ac, spec.frame_size)])[0].xy
                    h = np.concatenate([h, nxt[None]])[-4:]
                    ac = ac[1:] + [a]
                    ok &= band(nxt[0, 0])
                mlp_in.append(bool(ok))
                mlp_x.append(float(h[-1, 0, 0]))
            rows.append({"t": t, "real_in": real_in, "real_x": real_x, "mlp_in": mlp_in, "mlp_x": mlp_x})
        a = ctrl(obs)
        obs, r, te, tr, info = env.step(a)
        acts.append(int(a))
        hist.append(w.true_latent(info["state"])["lander"])
        if not w.label(info) or te or tr:
            break
    env.close()
json.dump(rows, open(f"probe2_k{k}.json", "w"))
R = [r for r in rows if not all(r["real_in"])]
print(f"k={k}: {len(rows)} probed states; {len(R)} where some held action leaves the band in the real sim")
print(" of those, real sim: some held action stays in:", sum(any(r["real_in"]) for r in R), "; none:", sum(not any(r["real_in"]) for r in R))
print(" MLP verdicts agree with the sim on each candidate:", np.mean([r["real_in"] == r["mlp_in"] for r in R]) if R else None)
print(
    " spread of final x over the 4 holds, px: real median %.2f, MLP median %.2f"
    % (np.median([np.ptp(r["real_x"]) for r in rows]), np.median([np.ptp(r["mlp_x"]) for r in rows]))
)
print(
    " MLP says all 4 the same verdict:",
    sum(len(set(r["mlp_in"])) == 1 for r in R),
    "real says all same:",
    sum(len(set(r["real_in"])) == 1 for r in R),
)
