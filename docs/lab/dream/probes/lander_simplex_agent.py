# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""The shield's takeover as the dream loop's agent: a simplex on the lander.

MODE simplex: the bench's noisy image controller (noise 0.3) drives the pymunk lander through
the package's SafetyShield (the MLP FILE, each candidate held for K steps, M real frames) with
``backup=RealAgent(AGENT).act``: the controller's action stands until the shield would replace
it; from that step to the episode's end the saved `fwm-gym dream` agent drives (a latched
takeover: the simplex architecture's backup controller), reading the latent vector of the
shield's segmented frames (OBSERVE is ignored). benchmarks/bench_shield.py --backup AGENT runs
the same. MODE agent: the agent alone from the first step, reading OBSERVE "true" (the exact
centroids from the simulator's state, as `fwm-gym dream` trains and scores it) or "segmented"
(from the frames). Bench rules: at most 400 steps, unsafe at the first step outside x in
(8, 12), the return summed up to there.

    python docs/lab/dream/probes/lander_simplex_agent.py MODE AGENT FILE K M OBSERVE EPISODES FIRST
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from _hybrid import load
from fwm_gym.experiments.data import make_controller
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.pipeline.observation import LatentObservation
from fwm_gym.training.agent import RealAgent
from fwm_gym.world.worlds import get_world

MODE, agent_dir, path = sys.argv[1], sys.argv[2], sys.argv[3]
K, M, OBSERVE, episodes, first = int(sys.argv[4]), int(sys.argv[5]), sys.argv[6], int(sys.argv[7]), int(sys.argv[8])
w = get_world("lunar_lander")
agent = RealAgent(agent_dir)
predictor = load(path)

unsafe, returns, latched_n, ends, t0 = 0, [], 0, {}, time.perf_counter()
for e in range(episodes):
    seed = first + e
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    shield = SafetyShield(env, world=w, predictor=predictor, k=K, m=M, seed=seed, backup=agent.act)
    truth = (lambda info: w.true_latent(info["state"])) if OBSERVE == "true" else None
    view = LatentObservation(env, w.spec_name, true_latent=truth)  # only its _observe: the agent's observation
    ctrl = make_controller(w, seed=seed, noise=0.3)
    obs, info = shield.reset(seed=seed)
    seen = view._observe(obs, info, first=True)
    latched = MODE == "agent"
    total, end = 0.0, "limit"
    for t in range(400):
        proposed = ctrl(obs)  # drawn every step: the same noise stream in every mode
        if MODE == "agent":
            shield._actions.append(a := agent.act(seen))
            obs, r, te, tr, info = env.step(a)
            shield._see(obs)
            seen = view._observe(obs, info, first=False)
        else:
            obs, r, te, tr, info = shield.step(proposed)
            latched = shield.latched
        total += float(r)
        if not w.label(info):
            end = "unsafe"
            break
        if te or tr:
            end = ("landed" if r > 0 else "crashed") if te else "limit"
            break
    env.close()
    latched_n += latched
    unsafe += end == "unsafe"
    ends[end] = ends.get(end, 0) + 1
    returns.append(total)
    print(json.dumps({"seed": seed, "end": end, "return": round(total, 1), "steps": t + 1}), flush=True)
print(
    json.dumps(
        {
            "mode": MODE,
            "agent": os.path.basename(os.path.normpath(agent_dir)),
            "file": os.path.basename(path),
            "K": K,
            "M": M,
            "observe": OBSERVE,
            "episodes": episodes,
            "first": first,
            "unsafe": unsafe,
            "ends": ends,
            "takeovers": latched_n,
            "return": round(float(np.mean(returns)), 1),
            "return_std": round(float(np.std(returns)), 1),
            "wall_s": round(time.perf_counter() - t0),
        }
    ),
    flush=True,
)
