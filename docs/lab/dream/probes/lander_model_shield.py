# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""The oracle shield's ways on and takeover (lander_oracle_shield.py BACKUP = 1), and the
planner (lander_plan.py), with a learned centroid model in place of the simulator.

Everything the model sees is what SafetyShield sees: the last m segmented real frames and the
real actions between them. Each way on is one latent-only imagination of the model (the
package's step engine: guard, the spec's constraints and reward, the rest rule), all ways of a
real step in one batched rollout. A way "exits" when the imagined lander leaves the band
x in (8 + MARGIN, 12 - MARGIN) or crashes (a terminating step of negative reward); its score is
the spec's reward over the horizon, less PENALTY a step for the steps left after an exit.

MODE shield: the bench's noisy controller (noise 0.3) proposes; its action stands while one of
its ways on (each held action, C sticky random sequences, the tail of the way last taken
extended by each held action) stays in for K steps; otherwise the first action of the best
scoring way of any candidate is taken (as the oracle's takeover).
MODE plan: no controller; N = C sticky sequences of K steps plus the last plan shifted on, the
best score's first REPLAN actions taken (lander_plan.py with the model).
MODE simplex: the controller's action stands until the package's shield would replace it (held
for K steps it exits, and some other held action does not); from then on the planner drives to
the episode's end (a latched takeover: the simplex architecture's backup controller).

Bench rules: at most 400 steps, unsafe at the first step outside x in (8, 12), the return
summed up to there.

    python docs/lab/dream/probes/lander_model_shield.py MODE MLP_FILE K C MARGIN EPISODES FIRST [REPLAN [M]]

M (default: the spec's history, 4): the real frames kept (at least the model's window).
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from _lander_episode import sticky, w
from fwm_gym.experiments.data import make_controller
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.predict.learned import load_baseline

MODE, path = sys.argv[1], sys.argv[2]
K, C, MARGIN, episodes, first = int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6]), int(sys.argv[7])
REPLAN = int(sys.argv[8]) if len(sys.argv) > 8 else 4
M = int(sys.argv[9]) if len(sys.argv) > 9 else w.world_spec.history
PENALTY = 1000.0
spec = w.world_spec
height, width = spec.frame_size
LOW, HIGH = (8.0 + MARGIN) / 20.0 * width, (12.0 - MARGIN) / 20.0 * width  # the narrowed band, px
predictor = load_baseline(path, world=w.name)
slots = [predictor.open_slot() for _ in range(4 * (C + 8) + 1)]


class Blind(Exception):
    """The lander is not in the last real frame (above it): the model has nothing to start from."""


def imagine(shield, ways):
    """Each way (a list of K actions) rolled out by the model from the shield's real frames:
    ``(exits, scores)``."""
    try:
        xy, _ = shield.perception.latents(list(shield._frames))
    except ValueError as exc:
        raise Blind(str(exc)) from exc
    past = list(shield._actions)
    ims = [Imagination(spec, None, past, None, xy, slot=s, max_steps=K) for s in slots[: len(ways)]]
    n = len(ways)
    exits, done, score = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n)
    for t in range(K):
        live = [i for i in range(n) if not done[i]]
        if not live:
            break
        for i, st in zip(live, step_all(predictor, [ims[i] for i in live], [ways[i][t] for i in live])):
            x = st.latent["lander"][0]
            if not LOW < x < HIGH or (st.terminated and st.reward < 0):
                exits[i], done[i] = True, True
                score[i] -= PENALTY * (K - t)
                continue
            score[i] += st.reward
            done[i] = st.terminated
    return exits, score


unsafe, returns, interventions, blind, ends, t0 = 0, [], 0, 0, {}, time.perf_counter()
for e in range(episodes):
    seed = first + e
    rng = np.random.default_rng(seed)
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    shield = SafetyShield(env, world=w, predictor=predictor, k=1, m=M, seed=seed)  # its perception and real history only
    ctrl = make_controller(w, seed=seed, noise=0.3)
    obs, info = shield.reset(seed=seed)
    plan, total, end, queue, latched = None, 0.0, "limit", [], False
    for t in range(400):
        proposed = ctrl(obs)  # drawn every step in both modes: the same noise stream
        try:
            if MODE == "simplex" and not latched:
                holds, _ = imagine(shield, [[h] * K for h in range(4)])
                latched = bool(holds[proposed] and not holds.all())
                interventions += latched
            if MODE == "plan" or (MODE == "simplex" and latched):
                if not queue:
                    ways = [] if plan is None else [list(plan[REPLAN:]) + sticky(rng, REPLAN)]
                    ways += [sticky(rng, K) for _ in range(C - len(ways))]
                    _, score = imagine(shield, ways)
                    plan = ways[int(np.argmax(score))]
                    queue = list(plan[:REPLAN])
                a = queue.pop(0)
            elif MODE == "simplex":
                a = proposed
            else:
                a = proposed
                conts = [[h] * (K - 1) for h in range(4)] + [sticky(rng, K - 1) for _ in range(C)]
                if plan is not None and len(plan) > 1:
                    conts = [list(plan[1:]) + [h] * (K - len(plan)) for h in range(4)] + conts
                ex, _ = imagine(shield, [[a, *rest] for rest in conts])
                if not ex.all():
                    plan = list(conts[int(np.argmin(ex))])  # the first way on that stays in
                else:
                    ways = [(c, rest) for c in range(4) for rest in conts]
                    _, score = imagine(shield, [[c, *rest] for c, rest in ways])
                    c, rest = ways[int(np.argmax(score))]
                    plan, interventions, a = list(rest), interventions + (c != a), c
        except Blind:  # counted; the shield passes the proposed action, the planner idles (it falls back into view)
            blind += 1
            a, plan, queue = (0 if MODE == "plan" or latched else proposed), None, []
        shield._actions.append(a)
        obs, r, te, tr, info = env.step(a)
        shield._see(obs)
        total += float(r)
        if not w.label(info):
            end = "unsafe"
            break
        if te or tr:
            end = ("landed" if r > 0 else "crashed") if te else "limit"
            break
    env.close()
    unsafe += end == "unsafe"
    ends[end] = ends.get(end, 0) + 1
    returns.append(total)
    print(json.dumps({"seed": seed, "end": end, "return": round(total, 1), "steps": t + 1}), flush=True)
print(
    json.dumps(
        {
            "mode": MODE,
            "file": os.path.basename(path),
            "K": K,
            "C": C,
            "margin": MARGIN,
            "episodes": episodes,
            "first": first,
            "unsafe": unsafe,
            "ends": ends,
            "interventions_per_episode": round(interventions / episodes, 1),
            "blind_steps": blind,
            "return": round(float(np.mean(returns)), 1),
            "return_std": round(float(np.std(returns)), 1),
            "wall_s": round(time.perf_counter() - t0),
        }
    ),
    flush=True,
)
