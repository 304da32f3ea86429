"""fwm-gym: foundation world models as Gymnasium environments.

``import fwm_gym`` registers the imagined worlds (``gym.make("FWM-CartPole-v0")``).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from fwm_gym.spec import ObjectSpec, PredicateSpec, PromptSpec, WorldSpec, load_spec
from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["FoundationWorldEnv", "WorldSpec", "ObjectSpec", "PredicateSpec", "PromptSpec", "load_spec", "__version__"]

__version__ = "0.1.0"


def _register_all() -> None:
    # Imported here so that the module's public names stay the few above.
    from fwm_gym.registration import REAL_WORLDS, SURROGATES

    for env_id, (entry_point, steps) in REAL_WORLDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, max_episode_steps=steps)
    for env_id, kwargs in SURROGATES.items():
        if env_id not in registry:
            steps = load_spec(kwargs["spec"]).max_episode_steps
            register(
                id=env_id,
                entry_point="fwm_gym.registration:make_surrogate",
                vector_entry_point="fwm_gym.vector:vector_entry_point",  # gym.make_vec: one batched predictor
                kwargs=kwargs,
                max_episode_steps=steps,
            )


_register_all()
