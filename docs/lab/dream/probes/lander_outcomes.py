# ruff: noqa  (a probe script kept as the record of docs/lab/dream.md's lander numbers; run from the repository root)
"""How the real lander's episodes of a dream agent end, against what the imagined world's spec
says of the same (true) latent track: the real outcome (landed at rest +100, crashed -100,
time limit), and the first step at which the spec's termination predicate fires on the real
track, with the spec's terminal verdict there (+landing_bonus or -crash_penalty). 20 real
tuning episodes (50000-50019). The spec's end includes its ``rest`` rule (coming to rest over
its last steps, :mod:`fwm_gym.world.rest`) where the spec has one: lander_outcomes.log was
made with the spec before it (the episode ended at touchdown), lander_outcomes_rest.log after.

python docs/lab/dream/probes/lander_outcomes.py AGENT_DIR [AGENT_DIR ...]
"""

import sys
from collections import Counter

import numpy as np
import torch

from fwm_gym.training.agent import RealAgent
from fwm_gym.training.real import real_env
from fwm_gym.world.rewards import Transition, reward_of
from fwm_gym.world.rest import at_rest
from fwm_gym.world.safety import is_terminal

torch.set_num_threads(1)
for path in sys.argv[1:]:
    agent = RealAgent(path)
    env = real_env(agent.world, agent.observe)
    spec = env.world_spec
    names = spec.object_names
    rows = Counter()
    gap = []
    for seed in range(50000, 50020):
        obs, info = env.reset(seed=seed)
        track = [dict(info["latent"])]
        actions = []
        imagined = None
        done = False
        t = 0
        while not done:
            a = agent.act(obs)
            obs, r, term, trunc, info = env.step(a)
            t += 1
            track.append(dict(info["latent"]))
            actions.append(a)
            xy = np.array([[l[n] for n in names] for l in track[-12:]])
            rested = (
                spec.rest is not None
                and not is_terminal(spec, track[-1])
                and at_rest(spec.rest, names, xy, actions[-11:], track[-1], spec.frame_size)
            )
            if imagined is None and (is_terminal(spec, track[-1]) or rested):
                imagined = (t, reward_of(spec.reward, Transition(track[-3:], a, True, spec.frame_size, rested)))
            done = term or trunc
        real = "landed" if term and r > 0 else "crashed" if term else "time limit"
        said = "never" if imagined is None else ("lands" if imagined[1] > 0 else "crashes")
        rows[(real, said)] += 1
        if imagined is not None:
            gap.append(t - imagined[0])
    print(path)
    for (real, said), n in sorted(rows.items()):
        print(f"  real {real:10s} | the spec on its track: {said:8s} | {n}")
    if gap:
        print(f"  real end minus the spec's terminal step: median {np.median(gap):.0f}, max {max(gap)}")
