"""fwm-gym: foundation world models as Gymnasium environments.

``import fwm_gym`` registers the imagined worlds (``gym.make("FWM-CartPole-v0")``).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from fwm_gym.spec import ObjectSpec, PredicateSpec, PromptSpec, WorldSpec, load_spec
from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["FoundationWorldEnv", "WorldSpec", "ObjectSpec", "PredicateSpec", "PromptSpec", "load_spec", "__version__"]

__version__ = "0.1.0"


def _register(id: str, entry_point: str, **kwargs) -> None:
    if id not in registry:
        register(id=id, entry_point=entry_point, **kwargs)


_register("FWM-CartPole-v0", "fwm_gym.registration:make_gymnasium_cartpole", max_episode_steps=200)
