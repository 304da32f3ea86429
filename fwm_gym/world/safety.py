"""Safety and termination of a world on a latent, and the paper's horizon verdict.

A world spec's safety predicate phi and termination predicate are
:class:`~fwm_gym.world.predicates.PredicateSpec`; this module reads them the way the paper does.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> spec = load_spec("cartpole")
    >>> upright = {"cart": (75.0, 75.0), "pole": (75.5, 57.0)}
    >>> is_safe(spec, upright), is_terminal(spec, upright)
    (True, False)
"""

from __future__ import annotations

from collections.abc import Iterable

from fwm_gym.world.predicates import Latent, holds
from fwm_gym.world.spec import WorldSpec

__all__ = ["horizon_verdict", "is_safe", "is_terminal"]


def is_safe(world_spec: WorldSpec, latent: Latent) -> bool:
    """Whether the world's safety predicate phi holds on ``latent``."""
    return holds(world_spec.safety, latent, world_spec.frame_size)


def is_terminal(world_spec: WorldSpec, latent: Latent) -> bool:
    """Whether an episode ends at ``latent``: its termination predicate is false (never without one)."""
    termination = world_spec.termination
    return termination is not None and not holds(termination, latent, world_spec.frame_size)


def horizon_verdict(verdicts: Iterable[bool]) -> bool:
    """The paper's horizon safety: phi holds at every step t+m, ..., t+m+k."""
    return all(verdicts)
