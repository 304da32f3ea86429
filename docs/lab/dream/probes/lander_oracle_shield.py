# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""An oracle shield on the lander whose candidates leave a way on (SafetyShield's continuations).

The bench's noisy image controller (noise 0.3) drives the pymunk lander; before each real step
the real simulator is deep-copied (random stream included: a perfect model) and each of the four
actions is imagined for K steps: taken once, then followed by each held action and by C sticky
random sequences (drawn per real step, the same for every candidate), like
``SafetyShield(continuations=C)`` (whose random sequences are not sticky). With BACKUP = 0 a
candidate is unsafe when every one of its continuations leaves the band narrowed by MARGIN or
crashes, and the proposed action is replaced by the first safe candidate when it is unsafe and
some candidate is safe. Bench rules: at most 400 steps, unsafe at the first step outside
x in (8, 12), the return summed up to there.

With BACKUP = 1 the proposed action stands while one of its ways on stays inside the band
narrowed by MARGIN (and does not crash) for K steps; otherwise the shield takes the first action
of the way of the best score over every candidate (the reward over the horizon, less PENALTY a
step after leaving the narrowed band or crashing: lander_plan.py's planner). The way taken is
kept as a backup plan: its tail, extended by each held action, gives four more continuations
the next step.

    python docs/lab/dream/probes/lander_oracle_shield.py K C MARGIN EPISODES FIRST [BACKUP]
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import numpy as np

import fwm_gym  # noqa: F401
from _lander_episode import blind_copy, episode, sticky, w
from fwm_gym.experiments.data import make_controller

K, C, MARGIN, episodes, first = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
BACKUP = len(sys.argv) > 6 and sys.argv[6] == "1"
PENALTY = 1000.0


def look(env, first_action, rest, margin) -> tuple[bool, float]:
    """Whether the way leaves the band narrowed by ``margin`` (or crashes), and its score: the
    reward over the horizon, less PENALTY a step for the steps left after leaving."""
    sim = blind_copy(env)
    total, seq = 0.0, (first_action, *rest)
    for t, a in enumerate(seq):
        _, r, te, _, info = sim.step(int(a))
        if not 8.0 + margin < info["position"][0] < 12.0 - margin:
            return True, total - PENALTY * (len(seq) - t)
        total += r
        if te:
            return r < 0, total - (PENALTY * (len(seq) - t) if r < 0 else 0.0)  # a crash is no way on either
    return False, total


def exits(env, first_action, rest) -> bool:
    return look(env, first_action, rest, MARGIN)[0]


unsafe, returns, interventions, t0 = 0, [], 0, time.perf_counter()
for i in range(episodes):
    seed = first + i
    ctrl = make_controller(w, seed=seed, noise=0.3)
    rng = np.random.default_rng(seed)
    plan = None

    def choose(env, obs, t):
        global plan, interventions
        a = ctrl(obs)
        conts = [[h] * (K - 1) for h in range(4)] + [sticky(rng, K - 1) for _ in range(C)]
        if not BACKUP:
            risky = [all(exits(env, c, rest) for rest in conts) for c in range(4)]
            if risky[a] and not all(risky):
                a, interventions = risky.index(False), interventions + 1
            return a
        if plan is not None and len(plan) > 1:
            conts = [list(plan[1:]) + [h] * (K - len(plan)) for h in range(4)] + conts
        # The proposed action stands while one of its ways on stays in the narrowed band.
        mine = next((rest for rest in conts if not look(env, a, rest, MARGIN)[0]), None)
        if mine is not None:
            plan = list(mine)  # the way on after this step, its next action first
            return a
        # None does: the way of the best score (band narrowed by MARGIN), as the planner.
        _, c, rest = max(((look(env, c, rest, MARGIN)[1], c, rest) for c in range(4) for rest in conts), key=lambda x: x[0])
        plan, interventions = list(rest), interventions + (c != a)
        return c

    end, total, steps = episode(seed, choose)
    unsafe += end == "unsafe"
    returns.append(total)
    print(json.dumps({"seed": seed, "end": end, "return": round(total, 1), "steps": steps}), flush=True)
print(
    json.dumps(
        {
            "K": K,
            "C": C,
            "margin": MARGIN,
            "episodes": episodes,
            "first": first,
            "unsafe": unsafe,
            "interventions": interventions,
            "return": round(float(np.mean(returns)), 1),
            "return_std": round(float(np.std(returns)), 1),
            "wall_s": round(time.perf_counter() - t0),
        }
    ),
    flush=True,
)
