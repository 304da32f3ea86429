# ruff: noqa  (a helper of the probe scripts lander_rest_motion.py and lander_rest_imagined.py)
"""What lander_rest_motion.py and lander_rest_imagined.py share: 20,000 real transitions of the
pymunk lander (5,000 random, then 15,000 of a saved agent, deterministic), and the dream loop's
ensemble (DreamConfig's members and gradient steps) fitted on them once, as in its first round."""

import numpy as np
import torch

from fwm_gym.training.agent import RealAgent
from fwm_gym.training.dream import DreamConfig, _collect
from fwm_gym.training.ensemble import Ensemble
from fwm_gym.training.real import Experience, real_env
from fwm_gym.world.worlds import get_world


def fitted(agent_dir):
    """``(agent, spec, m, env, exp, rng, ensemble)`` after the collection and the fit."""
    torch.set_num_threads(1)
    agent = RealAgent(agent_dir)
    w = get_world("lunar_lander")
    spec, m = w.world_spec, w.world_spec.history
    env = real_env(w.name, agent.observe)
    exp, rng = Experience(w.name), np.random.default_rng(0)
    _collect(env, exp, lambda o: int(rng.integers(4)), 5000, 1.0, rng, 70000)
    _collect(env, exp, agent.act, 15000, 0.0, rng, 71000)
    cfg = DreamConfig()
    ens = Ensemble(spec, m, 4, cfg.members, cfg.gradient_steps, cfg.refit_steps)
    ens.fit(exp.windows(m), 0)
    return agent, spec, m, env, exp, rng, ens
