# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""How imagined lander episodes end under the spec's rest rule: the dream loop's ensemble
fitted (first fit) on 20,000 real transitions (5,000 random, 15,000 of AGENT_DIR's agent),
then DreamVecEnv episodes (16 at a time, one member drawn per step, as in training) started
from real states in which the lander stands on the ground, driven by (a) the agent
(deterministic), (b) engines off throughout, for up to 100 steps: how many rest (+100), crash
(-100) or run on, and the largest per-step motion of the lander's centroid over the last 10
steps of the ones that run on. Tuning episodes only.

python docs/lab/dream/probes/lander_rest_imagined.py AGENT_DIR
"""

import sys
from collections import Counter

import numpy as np

from fwm_gym.training.surrogate import DreamVecEnv
from _lander_fit import fitted

agent, spec, m, env, exp, rng, ens = fitted(sys.argv[1])
h = spec.frame_size[0]
standing = [
    s for s in exp.starts(m) if len(s[0]) == m and s[0][-1, 0, 1] / h >= 0.68 and (np.linalg.norm(np.diff(s[0][:, 0], axis=0), axis=1) < 0.05).all()
]
print(f"{len(standing)} standing real starts")
for name, policy in (("the agent", lambda o: np.array([agent.act(x) for x in o])), ("engines off", lambda o: np.zeros(len(o), int))):
    venv = DreamVecEnv(spec, ens, standing, env.action_space, 16, 100, seed=1)
    obs = venv.reset()
    ends, acts = Counter(), Counter()
    for t in range(100):
        a = policy(obs)
        acts.update(a.tolist())
        obs, r, d, infos = venv.step(a)
        for i in np.flatnonzero(d):
            ends["rest (+100)" if r[i] >= 99 else "crash (-100)" if r[i] <= -99 else "horizon"] += 1
    tails = [float(np.linalg.norm(np.diff(im.track.xy[-11:, 0], axis=0), axis=1).max()) for im in venv.ims if len(im.track.xy) > 11]
    print(
        f"{name}: ends {dict(ends)}; actions {dict(sorted(acts.items()))}; running episodes' largest step over their last 10: median {np.median(tails):.3f} px"
    )
