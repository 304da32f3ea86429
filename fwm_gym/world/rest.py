"""Coming to rest: an imagined episode that ends when a body has stopped, as the real one does.

A termination predicate (:attr:`~fwm_gym.world.spec.WorldSpec.termination`) reads one latent:
the lander that leaves the frame or tips over. Gymnasium's lander also ends, with its +100,
when the lander has been *at rest* for a while, which no single latent shows: it needs the
last few latents and actions. A world spec says so as data, ``rest``
(:class:`RestSpec`): the episode ends when, on each of the last ``steps`` steps, ``object``'s
centroid moved less than ``motion`` px, the action was one of ``actions`` (none given: any) and
``where`` holds on the newest latent. The reward sees it as :attr:`Transition.rested
<fwm_gym.world.rewards.Transition.rested>`.

Example:
    >>> rest = RestSpec("lander", steps=2, motion=0.1, actions=(0,))
    >>> xy = np.array([[[10.0, 50.0]], [[10.0, 50.02]], [[10.0, 50.03]]])
    >>> at_rest(rest, ("lander",), xy, [0, 0], {"lander": (10.0, 50.03)}, (96, 144))
    True
    >>> at_rest(rest, ("lander",), xy, [0, 2], {"lander": (10.0, 50.03)}, (96, 144))
    False
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fwm_gym.world.json_values import FieldError, brief
from fwm_gym.world.predicates import Latent, PredicateSpec, check_objects, holds

__all__ = ["RestSpec", "at_rest", "check_rest", "MAX_REST_STEPS"]

MAX_REST_STEPS = 1000


@dataclass(frozen=True)
class RestSpec:
    """When an episode ends because ``object`` has come to rest.

    Attributes:
        object: the body that comes to rest.
        steps: consecutive steps it must stay still (Gymnasium's lander: 10).
        motion: px a step its centroid may move and still count as still (> 0).
        actions: the (discrete) actions that let it rest (the lander's main engine off: ``[0, 1, 3]``);
            empty: any.
        where: a predicate that must hold on the newest latent (``None``: anywhere).
    """

    object: str
    steps: int
    motion: float
    actions: tuple[int, ...] = ()
    where: PredicateSpec | None = None

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or not 1 <= self.steps <= MAX_REST_STEPS:
            raise FieldError("steps", f"expected an integer from 1 to {MAX_REST_STEPS}, got {brief(self.steps)}")
        if isinstance(self.motion, bool) or not isinstance(self.motion, (int, float)) or not 0 < self.motion < float("inf"):
            raise FieldError("motion", f"expected px a step > 0, got {brief(self.motion)}")
        object.__setattr__(self, "actions", tuple(self.actions))
        if any(isinstance(a, bool) or not isinstance(a, int) for a in self.actions):
            raise FieldError("actions", f"expected a list of integer actions, got {brief(list(self.actions))}")


def check_rest(rest: RestSpec, object_names: Sequence[str]) -> None:
    """The objects ``rest`` names are the world's (``FieldError`` naming the field otherwise)."""
    if rest.object not in object_names:
        raise FieldError("rest.object", f"unknown object {rest.object!r}; objects: {list(object_names)}")
    if rest.where is not None:
        check_objects(rest.where, object_names, "rest.where")


def at_rest(rest: RestSpec, names: Sequence[str], xy: np.ndarray, actions: Sequence[Any], latent: Latent, frame_size: tuple[int, int]) -> bool:
    """Whether the episode whose centroids are ``xy`` (``(T, n, 2)``, oldest first, in the
    order of ``names``) and whose actions between them are ``actions`` (``T - 1``) has come to
    rest on its newest latent ``latent`` (an episode shorter than ``rest.steps`` has not)."""
    if len(xy) <= rest.steps or len(actions) < rest.steps:
        return False
    if rest.where is not None and not holds(rest.where, latent, frame_size):
        return False
    track = np.asarray(xy, float)[-(rest.steps + 1) :, list(names).index(rest.object)]
    if not (np.linalg.norm(np.diff(track, axis=0), axis=1) < rest.motion).all():
        return False
    return not rest.actions or all(int(a) in rest.actions for a in actions[-rest.steps :])
