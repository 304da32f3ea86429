# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's shield numbers; run from the repository root)
import json
import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, "benchmarks")  # run from the repository root
import gymnasium as gym
import numpy as np
import torch

torch.set_num_threads(1)
from bench_shield import train_mlp

from fwm_gym.experiments.data import make_controller
from fwm_gym.predict.learned import load_baseline, save_baseline
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.world.worlds import get_world

w = get_world("lunar_lander")
path = "mlp_lander.pt"
if os.path.exists(path):
    pred = load_baseline(path)
else:
    pred, took = train_mlp(w, 40, 100, 0.7, 0)
    save_baseline(pred, path)
    print("trained", took, flush=True)
ks = [int(k) for k in sys.argv[1].split(",")]
eps = int(sys.argv[2])
for k in ks:
    stats = dict(steps=0, over=0, over_all_equal=0, unsafe=0, interventions=0, first_warn=[], ret=[])
    for i in range(eps):
        seed = 50000 + i
        env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
        if k > 0:
            env = SafetyShield(env, world=w, predictor=pred, seed=seed, k=k)
        ctrl = make_controller(w, seed=seed, noise=0.3)
        obs, info = env.reset(seed=seed)
        warn = None
        tot = 0
        for t in range(400):
            obs, r, term, trunc, info = env.step(ctrl(obs))
            tot += r
            stats["steps"] += 1
            sh = info.get("shield")
            if sh and sh["status"] == "ok" and sh["risk_proposed"] > 0.5:
                stats["over"] += 1
                if warn is None:
                    warn = t
                if len(set(sh["risk"])) == 1:
                    stats["over_all_equal"] += 1
            if not w.label(info):
                stats["unsafe"] += 1
                stats["first_warn"].append(None if warn is None else t - warn)
                break
            if term or trunc:
                break
        if sh:
            stats["interventions"] += sh["interventions"]
        stats["ret"].append(tot)
        env.close()
    stats["ret"] = float(np.mean(stats["ret"]))
    print(k, json.dumps(stats), flush=True)
