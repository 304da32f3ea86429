"""One tuning run of the dream loop (docs/lab/dream.md, 2026-12-18): train, then score the
saved agent, and with keep="best" the last round's agent too, on 20 fresh real episodes.

python tune.py OUT WORLD SEED REAL_STEPS 'JSON of dream() settings'
e.g. python tune.py runs/Q1c10 cartpole 10 5000 '{"members": 1, "imagined_steps": 8192, "eval_episodes": 3,
     "keep": "best", "agent_kwargs": {"gamma": 0.995, "learning_rate": 0.0003}}'
"""

import json
import logging
import os
import sys
import time

import torch

import fwm_gym  # noqa: F401  (registers the worlds)
from fwm_gym.training.dream import dream, evaluate

torch.set_num_threads(1)
logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
out, world, seed, real = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
kw = json.loads(sys.argv[5])
tic = time.time()
res = dream(world, real, seed, out, **kw)
mean, std, _ = evaluate(out, 20, 10_000_000 + 1000 * seed)
print("CURVE", [(r["real_transitions"], round(r["real_return_mean"], 1)) for r in res.rows])
if os.path.exists(f"{out}/rounds/{res.rows[-1]['round']}/agent.zip"):  # keep="best" (a recipe may set "last": no round folders)
    last_mean, last_std, _ = evaluate(f"{out}/rounds/{res.rows[-1]['round']}", 20, 10_000_000 + 1000 * seed)
    print(f"LAST {out} {world} seed {seed}: {last_mean:.1f} ± {last_std:.1f}; collected {[r['collected_return'] for r in res.rows]}")
print(f"FINAL {out} {world} seed {seed}: {mean:.1f} ± {std:.1f} over 20 fresh; {time.time() - tic:.0f} s")
