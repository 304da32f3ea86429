# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""The dream loop on the pymunk lander with rl-zoo's LunarLander PPO settings (as
``lander_ppo.py``), its learning rate and clip range annealed linearly to 0 over the whole run
(``anneal=True``), horizon 500. Two agents are scored on the same 20 fresh real episodes
(bench_dream's evaluation seeds for the seed): the kept one (``--keep best``) and the last round's.

python docs/lab/dream/probes/lander_anneal.py OUT SEED REAL_STEPS
"""

import sys
import time
from pathlib import Path

import torch

from fwm_gym.training.agent import LANDER_PPO
from fwm_gym.training.dream import dream, evaluate

torch.set_num_threads(1)
out, seed, budget = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
tic = time.time()
result = dream("lunar_lander", budget, seed, out, n_envs=16, imagined_steps=16384, horizon=500, anneal=True, agent_kwargs=dict(LANDER_PPO))
last = Path(out) / "rounds" / str(result.rows[-1]["round"])
for name, path in (("kept", Path(out)), ("last", last)):
    mean, std, _ = evaluate(path, 20, 10_000_000 + 1000 * seed)
    print(f"seed {seed} budget {budget} anneal, {name} agent: {mean:.1f} +- {std:.1f} on 20 fresh episodes", flush=True)
print(f"curve best {max(r['real_return_mean'] for r in result.rows):.1f}; {time.time() - tic:.0f}s", flush=True)
