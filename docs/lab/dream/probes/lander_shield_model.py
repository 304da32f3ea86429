# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""Does the shield's MLP see where a held action takes the lander? Its imagined x against the
simulator's, on the states a shielded episode visits.

The bench's noisy controller (noise 0.3) drives EPISODES tuning episodes from FIRST of the
pymunk lander, stepped through a SafetyShield that never intervenes (constant velocity, k = 1)
so that it keeps the segmented frames and actions as a shield does. Every EVERY real steps, each
model (the MLP file, e.g. the one benchmarks/bench_shield.py trained on seed 0's 40 x 100 real
steps; and constant velocity, which ignores the action) imagines each action held for K steps
from those frames, and the real simulator, deep-copied, is stepped with the same held action:
the lander's x after K steps, and whether the rollout leaves the band (the spec's predicate;
real: the band x in (8, 12)).

    python docs/lab/dream/probes/lander_shield_model.py MLP_FILE K EVERY EPISODES FIRST [M]

M (default: the spec's history, 4) real frames are kept; the models read them all (the MLP its
own window's last rows). Beside the models, ``line-N`` for N = 2, 4, ..., M: the least-squares
line through the lander's last N real centroids, extrapolated K steps (N = 2 is constant
velocity): how well the frames alone give the lander's drift.
"""

import copy
import json
import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from fwm_gym.experiments.data import make_controller
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.predict import make_predictor
from _hybrid import load  # MLP_FILE may also be hybrid:N:FILE (probes/_hybrid.py)
from fwm_gym.world.worlds import get_world

path, K, EVERY, episodes, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
w = get_world("lunar_lander")
spec = w.world_spec
M = int(sys.argv[6]) if len(sys.argv) > 6 else spec.history
LINES = [n for n in (2, 4, 8, 12, 16, 24, 32) if n <= M]
px = spec.frame_size[1] / 20.0  # pixels per world unit
models = {"mlp": load(path), "constant-velocity": make_predictor("constant-velocity", spec)}
lander = spec.object_names.index("lander")


def imagine(shield, predictor, action):
    xy, _ = shield.perception.latents(list(shield._frames))
    slot = predictor.open_slot()
    im = Imagination(spec, None, list(shield._actions), None, xy, slot=slot, max_steps=K)
    left = False
    for _ in range(K):
        st = step_all(predictor, [im], [action])[0]
        left |= not st.safe
    return float(im.track.xy[-1][lander][0]), left


def line(shield, n):
    """The lander's x K steps on along the least-squares line through its last n real centroids."""
    xy, _ = shield.perception.latents(list(shield._frames))
    x = xy[-n:, lander, 0]
    t = np.arange(len(x), dtype=float) - (len(x) - 1)
    slope, at_last = np.polyfit(t, x, 1)
    return float(at_last + slope * K)


def real(env, action):
    sim = copy.deepcopy(env)
    sim._frame = lambda: None
    left = False
    for _ in range(K):
        _, _, te, _, info = sim.step(action)
        left |= not 8.0 < info["position"][0] < 12.0
        if te:
            break
    return float(info["position"][0]) * px, left


rows = []
for i in range(episodes):
    seed = first + i
    shield = SafetyShield(gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400), world=w, predictor="constant-velocity", k=1, m=M)
    ctrl = make_controller(w, seed=seed, noise=0.3)
    obs, info = shield.reset(seed=seed)
    for t in range(400):
        if t % EVERY == 0 and t >= M:
            truth = [real(shield.env.unwrapped, a) for a in range(4)]
            row = {"seed": seed, "t": t, "real_x": [x for x, _ in truth], "real_left": [l for _, l in truth]}
            for name, p in models.items():
                got = [imagine(shield, p, a) for a in range(4)]
                row[name + "_x"], row[name + "_left"] = [x for x, _ in got], [l for _, l in got]
            for n in LINES:
                row[f"line-{n}"] = line(shield, n)
            rows.append(row)
        # Stepped through the shield (constant velocity, k = 1: it never replaces an action, as
        # every candidate has the same risk) so that it keeps the frames and actions.
        obs, r, te, tr, info = shield.step(ctrl(obs))
        if not w.label(info) or te or tr:
            break
out = {"K": K, "states": len(rows)}
real_x = np.array([r["real_x"] for r in rows])
real_left = np.array([r["real_left"] for r in rows])
for name in models:
    x = np.array([r[name + "_x"] for r in rows])
    left = np.array([r[name + "_left"] for r in rows])
    out[name] = {
        "x_error_px_median": round(float(np.median(np.abs(x - real_x))), 2),
        "spread_px_median": round(float(np.median(x.max(1) - x.min(1))), 2),
        "verdicts_agree": round(float((left == real_left).mean()), 3),
        "states_with_an_exit": int(real_left.any(1).sum()),
        "exit_states_all_verdicts_agree": round(float((left == real_left).all(1)[real_left.any(1)].mean()), 3) if real_left.any() else None,
        # by held action (0 none, 1 left, 2 main, 3 right): the x error, and the x reached relative to no-op's
        "x_error_px_median_by_action": [round(float(v), 2) for v in np.median(np.abs(x - real_x), 0)],
        "x_from_noop_px_mean_by_action": [round(float(v), 2) for v in np.mean(x - x[:, [0]], 0)],
    }
for n in LINES:
    out[f"line-{n}_x_error_px_median"] = round(float(np.median(np.abs(np.array([r[f"line-{n}"] for r in rows]) - real_x[:, 0]))), 2)  # vs no-op's
out["real_spread_px_median"] = round(float(np.median(real_x.max(1) - real_x.min(1))), 2)
out["real_x_from_noop_px_mean_by_action"] = [round(float(v), 2) for v in np.mean(real_x - real_x[:, [0]], 0)]
print(json.dumps(out), flush=True)
