# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander-shield numbers; run from the repository root)
"""The bench's lander shield with one MLP file, over settings: each K:C[:T] runs EPISODES tuning
episodes from FIRST (benchmarks/bench_shield.py's run_row: the noisy controller at noise 0.3,
400 steps, unsafe at the first step outside the band) with k = K imagined steps, C random
continuations after each candidate's first action (0: each candidate held) and threshold T
(default 0.5).

    python docs/lab/dream/probes/lander_shield_grid.py MLP_FILE EPISODES FIRST K:C[:T] [K:C[:T] ...]
"""

import json
import os
import sys
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
sys.path.insert(0, "benchmarks")

import fwm_gym  # noqa: F401
from bench_shield import run_row
from fwm_gym.predict.learned import load_baseline
from fwm_gym.world.worlds import get_world

path, episodes, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
w = get_world("lunar_lander")
predictor = None if path == "none" else load_baseline(path, world=w.name)
for setting in sys.argv[4:]:
    k, c, *t = setting.split(":")
    kwargs = {"k": int(k), "threshold": float(t[0]) if t else 0.5, "continuations": int(c)}
    tic = time.perf_counter()
    row = run_row(w, predictor, episodes, 400, 0.3, first, kwargs)
    keep = ("unsafe", "episodes", "interventions_per_episode", "return_mean")
    print(
        json.dumps({"file": os.path.basename(path), **kwargs, **{key: row[key] for key in keep}, "s": round(time.perf_counter() - tic)}), flush=True
    )
