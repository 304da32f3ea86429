# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""What the real lander's latent track looks like where its episodes end: for each real end
(landed at rest +100, crashed -100, time limit), the lander's height (centroid y / frame
height), place (x / frame width) and tilt (degrees, from the heading point) at the last step,
its largest per-step centroid motion (px) over the last 10 steps, the first step at which the
centroid reached the pad's height (y / h >= 0.685: where the spec before its rest rule ended
the imagined episode), its longest run of steps moving less than 0.3 px, and its lowest
point. An agent's 20 tuning episodes (50000-50019).

python docs/lab/dream/probes/lander_ends.py AGENT_DIR [AGENT_DIR ...]
"""

import math
import sys

import numpy as np
import torch

from fwm_gym.training.agent import RealAgent
from fwm_gym.training.real import real_env

torch.set_num_threads(1)


def tilt(l):
    (x, y), (hx, hy) = l["lander"], l["lander_nose"]
    return math.degrees(math.atan2(hx - x, y - hy))


for path in sys.argv[1:]:
    agent = RealAgent(path)
    env = real_env(agent.world, agent.observe)
    h = env.world_spec.frame_size[0]
    print(path)
    for seed in range(50000, 50020):
        obs, info = env.reset(seed=seed)
        track = [info["latent"]]
        done, t = False, 0
        while not done:
            a = agent.act(obs)
            obs, r, term, trunc, info = env.step(a)
            track.append(info["latent"])
            done, t = term or trunc, t + 1
        real = "landed" if term and r > 0 else "crashed" if term else "time limit"
        xy = np.array([l["lander"] for l in track])
        motion = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        ys = xy[:, 1] / h
        first_ground = int(np.argmax(ys >= 0.685)) if (ys >= 0.685).any() else -1
        slow = motion < 0.3
        run = 0
        best = 0
        for s in slow:
            run = run + 1 if s else 0
            best = max(best, run)
        print(
            f"  {real:10s} t={t:4d} y/h={ys[-1]:.3f} x/w={xy[-1, 0] / env.world_spec.frame_size[1]:.2f} tilt={tilt(track[-1]):6.1f} "
            f"max motion last10={motion[-10:].max():.2f} first y>=0.685 at {first_ground} "
            f"longest run of motion<0.3: {best} ymax={ys.max():.3f}"
        )
