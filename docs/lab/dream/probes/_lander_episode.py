# ruff: noqa  (a helper of the probe scripts lander_plan.py and lander_oracle_shield.py)
"""What lander_plan.py and lander_oracle_shield.py share: sticky random action sequences, a copy
of the real simulator to look ahead in, and one episode under the shield bench's rules (at most
400 steps, unsafe at the first step outside the band x in (8, 12), the return summed up to
there)."""

import copy
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
import gymnasium as gym

from fwm_gym.world.worlds import get_world

w = get_world("lunar_lander")


def sticky(rng, n):
    """``n`` actions: a random first one, then each step a new random one with probability 0.25."""
    seq, a = [], int(rng.integers(0, 4))
    for _ in range(n):
        if rng.random() < 0.25:
            a = int(rng.integers(0, 4))
        seq.append(a)
    return seq


def blind_copy(env):
    """The simulator deep-copied (its random stream too: a perfect model), drawing no pixels."""
    sim = copy.deepcopy(env)
    sim._frame = lambda: None
    return sim


def episode(seed, choose):
    """One episode of the real lander from ``seed``; ``choose(env, obs, t)`` gives each action
    (``env`` the unwrapped simulator). Returns ``(end, return, steps)``, ``end`` one of
    ``"unsafe"``, ``"landed"``, ``"crashed"``, ``"limit"``."""
    env = gym.make(w.real_id, **w.real_kwargs, max_episode_steps=400)
    obs, info = env.reset(seed=seed)
    total, end = 0.0, "limit"
    for t in range(400):
        obs, r, te, tr, info = env.step(choose(env.unwrapped, obs, t))
        total += r
        if not w.label(info):
            end = "unsafe"
            break
        if te or tr:
            end = ("landed" if r > 0 else "crashed") if te else "limit"
            break
    env.close()
    return end, total, t + 1
