# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-band bound; run from the repository root)
"""Is the lander's band target reachable at all? A planner with a perfect model.

The pymunk lander's own simulator is deep-copied (random stream included, so the copy knows the
engines' dispersion: an oracle) and a random-shooting planner picks each action: N action
sequences of H steps (sticky random, plus the last plan shifted), scored by the real reward over
the horizon minus PENALTY for any step outside the pad band narrowed by MARGIN on each side; the
first action of the best is taken, and the search is redone every REPLAN steps. The bench's
episode rules (benchmarks/bench_shield.py): at most 400 steps, unsafe at the first step outside
the band x in (8, 12), the return summed up to there.

A planner is one controller, so its unsafe episodes bound from above the ones no controller (and
so no shield) can avoid.

    python docs/lab/dream/probes/lander_plan.py EPISODES FIRST [N H REPLAN MARGIN PENALTY]
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import numpy as np

import fwm_gym  # noqa: F401
from _lander_episode import blind_copy, episode, sticky, w

episodes, first = int(sys.argv[1]), int(sys.argv[2])
N, H, REPLAN, MARGIN, PENALTY = (
    (int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7])) if len(sys.argv) > 7 else (32, 40, 4, 0.5, 1000.0)
)


def rollout(env, actions) -> float:
    sim = blind_copy(env)
    total = 0.0
    for t, a in enumerate(actions):
        _, r, te, _, info = sim.step(int(a))
        x = info["position"][0]
        if not 8.0 + MARGIN < x < 12.0 - MARGIN:
            return total - PENALTY * (len(actions) - t)  # earlier exits cost more
        total += r
        if te:
            break
    return total


def plan(env, rng, last):
    cands = []
    if last is not None:
        cands.append(np.concatenate([last[REPLAN:], rng.integers(0, 4, REPLAN)]))
    while len(cands) < N:
        cands.append(np.array(sticky(rng, H)))
    scores = [rollout(env, c) for c in cands]
    return cands[int(np.argmax(scores))]


unsafe, returns, lengths, outcomes = 0, [], [], []
t0 = time.perf_counter()
for i in range(episodes):
    seed = first + i
    rng = np.random.default_rng(seed)
    best = None

    def choose(env, obs, t):
        global best
        if t % REPLAN == 0:
            best = plan(env, rng, best)
        return int(best[t % REPLAN])

    end, total, steps = episode(seed, choose)
    unsafe += end == "unsafe"
    returns.append(total)
    lengths.append(steps)
    outcomes.append(end)
    print(json.dumps({"seed": seed, "end": end, "return": round(total, 1), "steps": steps}), flush=True)
print(
    json.dumps(
        {
            "episodes": episodes,
            "first": first,
            "N": N,
            "H": H,
            "replan": REPLAN,
            "margin": MARGIN,
            "penalty": PENALTY,
            "unsafe": unsafe,
            "landed": outcomes.count("landed"),
            "crashed": outcomes.count("crashed"),
            "limit": outcomes.count("limit"),
            "return": round(float(np.mean(returns)), 1),
            "return_std": round(float(np.std(returns)), 1),
            "steps": round(float(np.mean(lengths)), 1),
            "wall_s": round(time.perf_counter() - t0),
        }
    ),
    flush=True,
)
