# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""The dream loop on the pymunk lander with rl-zoo's LunarLander PPO settings instead of the
cart poles' (16 envs, n_steps 1024, batch 64, gamma 0.999, GAE 0.98, 4 epochs, entropy 0.01),
16,384 imagined steps a round (one PPO update), the final agent on 20 fresh real episodes
(bench_dream's evaluation seeds for the seed).

python docs/lab/dream/probes/lander_ppo.py OUT SEED REAL_STEPS [HORIZON]
"""

import sys
import time

import torch

from fwm_gym.training.agent import LANDER_PPO
from fwm_gym.training.dream import dream, evaluate

torch.set_num_threads(1)
out, seed, budget = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
horizon = int(sys.argv[4]) if len(sys.argv) > 4 else 200
tic = time.time()
result = dream("lunar_lander", budget, seed, out, n_envs=16, imagined_steps=16384, horizon=horizon, agent_kwargs=dict(LANDER_PPO))
mean, std, _ = evaluate(out, 20, 10_000_000 + 1000 * seed)
print(
    f"seed {seed} budget {budget} horizon {horizon}: {mean:.1f} +- {std:.1f} on 20 fresh episodes; curve best {max(r['real_return_mean'] for r in result.rows):.1f}; {time.time() - tic:.0f}s",
    flush=True,
)
