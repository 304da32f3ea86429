# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""The bench's lander shield with one MLP file, over settings: each K:C[:T] runs EPISODES tuning
episodes from FIRST (benchmarks/bench_shield.py's run_row: the noisy controller at noise 0.3,
400 steps, unsafe at the first step outside the band) with k = K imagined steps, C random
continuations after each candidate's first action (0: each candidate held), threshold T
(default 0.5), M real frames (default: the spec's history, 4; at least the model's window) and
SafetyShield's prefer P (default first; reward: of the safest candidates, the highest imagined return).
A last field B (default 0) narrows the band the shield judges by B units on each side (the
bench still counts an episode unsafe at its first step outside the real band).

    python docs/lab/dream/probes/lander_shield_grid.py MLP_FILE EPISODES FIRST K:C[:T[:M[:P[:B]]]] [...]
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, "benchmarks")

import dataclasses

import bench_shield
import fwm_gym  # noqa: F401
from bench_shield import run_row
from fwm_gym.gym.shield import SafetyShield
from fwm_gym.world.predicates import PredicateSpec
from fwm_gym.world.worlds import World
from _hybrid import load  # MLP_FILE may also be hybrid:N:FILE (probes/_hybrid.py)
from fwm_gym.world.worlds import get_world

path, episodes, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
w = get_world("lunar_lander")
predictor = None if path == "none" else load(path)
label = (":".join(path.split(":")[:2]) + ":" if path.startswith("hybrid:") else "") + os.path.basename(path)


def narrowed(world, margin):
    """``world`` whose spec's band is narrowed by ``margin`` units on each side."""
    spec = world.world_spec
    params = {**spec.safety.params, "low": spec.safety.params["low"] + margin, "high": spec.safety.params["high"] - margin}
    narrow = dataclasses.replace(spec, safety=PredicateSpec("coord_range", params))

    class Narrow(World):
        @property
        def world_spec(self):
            return narrow

    return Narrow(**{f.name: getattr(world, f.name) for f in dataclasses.fields(world)})


for setting in sys.argv[4:]:
    k, c, *t = setting.split(":")
    judge = narrowed(w, float(t[3])) if len(t) > 3 else w

    class Shield(SafetyShield):  # the shield judges by ``judge``'s band, the bench by the real one
        def __init__(self, env, world, **kwargs):
            super().__init__(env, world=judge, **kwargs)

    bench_shield.SafetyShield = Shield
    kwargs = {"k": int(k), "threshold": float(t[0]) if t else 0.5, "continuations": int(c)}
    if len(t) > 1:
        kwargs["m"] = int(t[1])
    if len(t) > 2:
        kwargs["prefer"] = t[2]
    if len(t) > 3:
        kwargs["margin"] = float(t[3])
    tic = time.perf_counter()
    row = run_row(w, predictor, episodes, 400, 0.3, first, {key: v for key, v in kwargs.items() if key != "margin"})
    keep = ("unsafe", "episodes", "interventions_per_episode", "return_mean")
    print(json.dumps({"file": label, **kwargs, **{key: row[key] for key in keep}, "s": round(time.perf_counter() - tic)}), flush=True)
