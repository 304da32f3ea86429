# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""Two rules for the kept agent of an annealed lander run (``lander_anneal.py``), scored on 20
real tuning episodes (50000-50019, not the fresh evaluation seeds): the loop's ``--keep best``
round, and the round whose collected return averaged with its two neighbours' is highest.

python docs/lab/dream/probes/lander_select.py RUN_DIR ROUND [ROUND ...]   # prints: round mean std
"""

import sys

import torch

from fwm_gym.training.dream import evaluate

torch.set_num_threads(1)
run = sys.argv[1]
for r in sys.argv[2:]:
    m, sd, _ = evaluate(f"{run}/rounds/{r}", 20, 50000)
    print(r, round(m, 1), round(sd, 1), flush=True)
