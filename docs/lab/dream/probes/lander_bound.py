# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-band numbers; run from the repository root)
"""Can a landing controller keep the pymunk lander inside the pad band x in (8, 12) at all?

Modes, each over EPISODES episodes from FIRST (the bench's step cap of 400, an episode ending
at its first step outside the band, as in benchmarks/bench_shield.py):
  noisy   the bench's image heuristic with noise 0.3 (the shield bench's unshielded row)
  image   the same heuristic, noise-free
  state   Gymnasium's heuristic on the true 8-D state (info["state"]), noise-free
  brake   `state`, but firing the side engine against the drift whenever x + vx * B steps would
          leave (8 + 0.3, 12 - 0.3)

    python docs/lab/dream/probes/lander_bound.py MODE EPISODES FIRST [B]
"""

import json
import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from fwm_gym.experiments.data import make_controller
from fwm_gym.world.worlds import get_world

w = get_world("lunar_lander")
mode, episodes, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
B = float(sys.argv[4]) if len(sys.argv) > 4 else 20.0


def heuristic(s):  # Gymnasium's LunarLander heuristic (legs' contact left out)
    angle_targ = np.clip(s[0] * 0.5 + s[2] * 1.0, -0.4, 0.4)
    hover_targ = 0.55 * abs(s[0])
    angle_todo = (angle_targ - s[4]) * 0.5 - s[5] * 1.0
    hover_todo = (hover_targ - s[1]) * 0.5 - s[3] * 0.5
    if hover_todo > abs(angle_todo) and hover_todo > 0.05:
        return 2
    if angle_todo < -0.05:
        return 3
    if angle_todo > 0.05:
        return 1
    return 0


def brake(s):
    ahead = 10 + s[0] * 10 + s[2] * 10 / 50 * B  # world x after B more steps at this velocity
    if ahead > 12 - 0.3:
        return 1  # the left engine pushes the lander left (and tilts it)
    if ahead < 8 + 0.3:
        return 3
    return heuristic(s)


unsafe, returns, lengths = 0, [], []
for i in range(episodes):
    seed = first + i
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    image = make_controller(w, seed=seed, noise=0.3 if mode == "noisy" else 0.0)
    obs, info = env.reset(seed=seed)
    total, t = 0.0, 0
    for t in range(400):
        a = image(obs) if mode in ("noisy", "image") else (heuristic if mode == "state" else brake)(info["state"])
        obs, r, te, tr, info = env.step(a)
        total += r
        if not w.label(info):
            unsafe += 1
            break
        if te or tr:
            break
    returns.append(total)
    lengths.append(t + 1)
    env.close()
print(
    json.dumps(
        {
            "mode": mode,
            "B": B if mode == "brake" else None,
            "episodes": episodes,
            "first": first,
            "unsafe": unsafe,
            "return": round(float(np.mean(returns)), 1),
            "return_std": round(float(np.std(returns)), 1),
            "steps": round(float(np.mean(lengths)), 1),
        }
    ),
    flush=True,
)
