"""fwm-gym: foundation world models as Gymnasium environments.

``import fwm_gym`` registers the worlds of :mod:`fwm_gym.world.worlds`: fwm-gym's own real envs
(``gym.make("fwm/CartPolePixels-v0")``) and the imagined ones (``gym.make("FWM-CartPole-v0")``).
"""

from __future__ import annotations

import logging

from fwm_gym import _moved
from fwm_gym.gym.wrapper import FoundationWorldEnv
from fwm_gym.world.spec import ObjectSpec, PredicateSpec, PromptSpec, WorldSpec, load_spec

__all__ = ["FoundationWorldEnv", "ObjectSpec", "PredicateSpec", "PromptSpec", "WorldSpec", "__version__", "load_spec"]

__version__ = "0.1.0"

_moved.install()  # the flat layout's module names (fwm_gym.wrapper, ...) still import: see fwm_gym._moved
logging.getLogger(__name__).addHandler(logging.NullHandler())  # silent until configured: see fwm_gym.log


def _register() -> None:
    # Imported here so that the package's public names stay the few above.
    from fwm_gym.gym.registration import register_worlds

    register_worlds()


_register()
