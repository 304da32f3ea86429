# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""How still the imagined lander is once it stands: the dream loop's ensemble (3 centroid MLPs,
first fit) fitted on 20,000 real transitions (a trained agent's episodes, which land and then
sit, and random ones), then 30 imagined steps of "engines off" from every real state in which
the lander stands on the ground (y / h >= 0.68, per-step motion < 0.05 px over its last 4
steps), one member drawn per step as in DreamVecEnv: the largest per-step centroid motion over
each 10-step window, px. Also from free-fall apexes in the air (real states with |motion| <
0.05 px at y / h < 0.6), the same. Tuning episodes only.

python docs/lab/dream/probes/lander_rest_motion.py AGENT_DIR
"""

import sys

import numpy as np

from fwm_gym.predict.base import PredictionRequest
from _lander_fit import fitted

agent, spec, m, env, exp, rng, ens = fitted(sys.argv[1])
h = spec.frame_size[0]
starts = exp.starts(m)
ground, air = [], []
for xy, actions in starts:
    z = xy[:, 0]
    motion = np.linalg.norm(np.diff(z, axis=0), axis=1)
    if (motion < 0.05).all():
        (ground if z[-1, 1] / h >= 0.68 else air if z[-1, 1] / h < 0.6 else []).append((xy, actions))
print(f"{len(starts)} starts: {len(ground)} standing, {len(air)} still in the air")
for name, group in (("standing", ground), ("air", air)):
    if not group:
        continue
    pick = [group[i] for i in rng.choice(len(group), size=min(200, len(group)), replace=False)]
    worst = []
    for xy, actions in pick:
        track, acts = xy.copy(), list(actions)
        steps = []
        for t in range(30):
            acts.append(0)
            req = PredictionRequest.for_world(spec, track, acts, set())
            answers = ens.predict([req])[:, 0]
            nxt = answers[rng.integers(len(answers))]
            steps.append(float(np.linalg.norm(nxt[0] - track[-1, 0])))
            track = np.concatenate([track, nxt[None]])[-m:]
            acts = acts[-(m - 1) :]
        worst.append(max(steps[:10]))
        worst.append(max(steps[10:20]))
        worst.append(max(steps[20:30]))
    q = np.quantile(worst, [0.5, 0.9, 0.99])
    print(
        f"{name}: the largest per-step motion over a 10-step window, px: median {q[0]:.3f}, 90% {q[1]:.3f}, 99% {q[2]:.3f}; "
        f"windows under 0.1: {np.mean(np.array(worst) < 0.1):.2f}, under 0.2: {np.mean(np.array(worst) < 0.2):.2f}"
    )
