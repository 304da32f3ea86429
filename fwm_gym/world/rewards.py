"""Rewards on the interpretable latent, as a registry of typed functions (like the predicates).

A world spec names its reward by a registered kind and JSON parameters (:class:`RewardSpec`);
:func:`reward_of` evaluates it on a :class:`Transition`: the latents of the episode so far
(the last three, ending with the new one), the action taken and whether the step terminated.
Velocities are per-step differences of the latents, so a reward can be shaped on speed.

Adding a kind is writing one function decorated with :func:`reward_kind`; its keyword-only
parameters are the JSON parameters, checked (with their JSON paths) when a spec loads:

    >>> spec = RewardSpec("constant", {"value": 1.0})
    >>> reward_of(spec, Transition(({"cart": (1.0, 2.0)},), 0, False, (96, 144)))
    1.0
    >>> RewardSpec("constant", {"value": "1"})
    Traceback (most recent call last):
    ...
    ValueError: params.value: expected a number, got '1'

The shipped kinds:

* ``constant``: ``value`` every step (Gymnasium's CartPole: 1 per step, the terminating one too).
* ``indicator``: ``value`` while a predicate holds on the new latent, else ``otherwise``
  (the robot: 1 per safe step).
* ``lander_shaping``: Gymnasium's LunarLander shaping on one object's centroid (see
  :func:`lander_shaping`).
"""

from __future__ import annotations

import inspect
import math
import types
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, get_type_hints

from fwm_gym.world.json_values import at
from fwm_gym.world.predicates import KindSpec, Latent, ObjectName, PredicateSpec, check_objects, check_params, holds

__all__ = ["REWARDS", "RewardSpec", "Transition", "check_reward_objects", "lander_shaping", "reward_kind", "reward_of"]


@dataclass(frozen=True)
class Transition:
    """What a reward sees of one step.

    Attributes:
        latents: the episode's latest latents, oldest first, ending with the step's new latent:
            the last three where the episode has them (the reset frames' latents count).
        action: the action taken.
        terminated: whether the step ends the episode (the spec's termination predicate
            failed, or its body came to rest).
        frame_size: ``(height, width)`` of the frame the latents are in pixels of.
        rested: whether the step ends it because the spec's body came to rest
            (:mod:`fwm_gym.world.rest`).
    """

    latents: Sequence[Latent]
    action: Any
    terminated: bool
    frame_size: tuple[int, int]
    rested: bool = False


@dataclass(frozen=True)
class _Kind:
    fn: Callable[..., float]
    hints: Mapping[str, Any]
    required: tuple[str, ...]


REWARDS: dict[str, _Kind] = {}


def reward_kind(name: str) -> Callable[[Callable[..., float]], Callable[..., float]]:
    """Register ``fn(transition, *, <params>) -> float`` as reward kind ``name`` (parameter
    annotations as for :func:`fwm_gym.world.predicates.predicate`)."""

    def register(fn: Callable[..., float]) -> Callable[..., float]:
        if name in REWARDS:
            raise ValueError(f"Expected a new reward kind, got {name!r} (already registered)")
        params = list(inspect.signature(fn).parameters.values())
        if not params or any(p.kind is not p.KEYWORD_ONLY for p in params[1:]):
            raise TypeError(f"Expected reward {name!r} to take (transition, *, <params>), got {inspect.signature(fn)}")
        all_hints = get_type_hints(fn)
        hints = {p.name: all_hints[p.name] for p in params[1:]}
        REWARDS[name] = _Kind(fn, types.MappingProxyType(hints), tuple(p.name for p in params[1:] if p.default is p.empty))
        return fn

    return register


class RewardSpec(KindSpec):
    """A registered reward kind (see :data:`REWARDS`) with its parameters (read-only; lists
    stored as tuples, nested predicates as :class:`~fwm_gym.world.predicates.PredicateSpec`)."""

    @staticmethod
    def _parse(kind: Any, params: Any, path: str) -> Mapping[str, Any]:
        return _parse_params(kind, params, path)


def _parse_params(kind: Any, params: Any, path: str) -> Mapping[str, Any]:
    entry = REWARDS.get(kind) if isinstance(kind, str) else None
    if entry is None:
        raise ValueError(f"{at(path, 'kind')}: Unknown reward kind {kind!r}; known: {sorted(REWARDS)}")
    return check_params(params, entry.hints, entry.required, f"reward {kind!r}", at(path, "params"))


def check_reward_objects(spec: RewardSpec, object_names: Collection[str], path: str = "reward") -> None:
    """Raise ``ValueError`` (naming the JSON path) if ``spec`` names an object the world lacks."""
    hints = REWARDS[spec.kind].hints
    for name, value in spec.params.items():
        where = f"{path}.params.{name}"
        names_object = hints[name] is ObjectName or hints[name] == (ObjectName | None)
        if names_object and value is not None and value not in object_names:
            raise ValueError(f"{where}: unknown object {value!r}; objects: {list(object_names)}")
        if isinstance(value, PredicateSpec):
            check_objects(value, object_names, where)


def reward_of(spec: RewardSpec, transition: Transition) -> float:
    """The reward of one step under ``spec``."""
    return float(REWARDS[spec.kind].fn(transition, **spec.params))


@reward_kind("constant")
def _constant(transition: Transition, *, value: float = 1.0) -> float:
    """``value`` every step."""
    return value


@reward_kind("indicator")
def _indicator(transition: Transition, *, predicate: PredicateSpec, value: float = 1.0, otherwise: float = 0.0) -> float:
    """``value`` while ``predicate`` holds on the new latent, else ``otherwise``."""
    return value if holds(predicate, transition.latents[-1], transition.frame_size) else otherwise


def lander_shaping(
    latents: Sequence[Latent],
    frame_size: tuple[int, int],
    *,
    object: str,
    pad_x: float,
    half_x: float,
    pad_y: float,
    half_y: float,
    speed_x: float,
    speed_y: float,
    distance_weight: float = 100.0,
    speed_weight: float = 100.0,
    heading: str | None = None,
    angle_weight: float = 100.0,
) -> float:
    """Gymnasium's LunarLander shaping term ``-100 * |position| - 100 * |velocity|`` on the
    newest latent, with the velocity its per-step difference from the latent before (0 with one),
    and ``- 100 * |angle|`` where a ``heading`` point of the lander is given (its angle about the
    lander's centroid, 0 straight above it: :mod:`fwm_gym.world.headings`).

    The position in Gymnasium's state units is ``((x / width - pad_x) / half_x, (pad_y -
    y / height) / half_y)`` (``pad_y``: the lander's centroid height when it stands on the pad,
    as a fraction of the frame height from the top); the velocity is ``(speed_x * dx / width,
    speed_y * dy / height)`` with ``dx, dy`` the per-step motion in pixels.
    """
    h, w = frame_size
    x, y = latents[-1][object]
    sx, sy = (x / w - pad_x) / half_x, (pad_y - y / h) / half_y
    if len(latents) > 1:
        px, py = latents[-2][object]
        vx, vy = speed_x * (x - px) / w, speed_y * (y - py) / h
    else:
        vx = vy = 0.0
    tilt = 0.0
    if heading is not None:
        hx, hy = latents[-1][heading]
        tilt = abs(math.atan2(hx - x, y - hy))
    return -distance_weight * math.hypot(sx, sy) - speed_weight * math.hypot(vx, vy) - angle_weight * tilt


@reward_kind("lander_shaping")
def _lander(
    transition: Transition,
    *,
    object: ObjectName,
    pad_x: float = 0.5,
    half_x: float = 0.5,
    pad_y: float = 0.705,
    half_y: float = 0.5,
    speed_x: float = 200.0,
    speed_y: float = 88.89,
    distance_weight: float = 100.0,
    speed_weight: float = 100.0,
    action_costs: Sequence[float] = (),
    ground_y: float = 1.0,
    landing_speed: float = 0.5,
    landing_bonus: float = 100.0,
    crash_penalty: float = 100.0,
    heading: ObjectName | None = None,
    angle_weight: float = 100.0,
) -> float:
    """Gymnasium's LunarLander reward as far as a centroid latent shows it.

    ``shaping_t - shaping_{t-1}`` (:func:`lander_shaping`; 0 on a step with fewer than three
    latents, as Gymnasium's first step) minus ``action_costs[action]`` (fuel). On a terminating
    step the reward is ``+landing_bonus`` when the lander came to rest (the spec's ``rest``,
    Gymnasium's rule) or when the centroid reached the ground (``y / height >= ground_y``) at a
    speed (state units) below ``landing_speed`` (``0``: never, only resting lands), else
    ``-crash_penalty`` (a crash, or leaving the frame), as Gymnasium's ``+100`` / ``-100``. The lander's angle is in
    the shaping where the spec gives it a ``heading`` point; its leg contacts are not in the
    latent, so their terms are left out.
    """
    fs = transition.frame_size
    latents = transition.latents
    shape: dict[str, Any] = {
        "object": object,
        "pad_x": pad_x,
        "half_x": half_x,
        "pad_y": pad_y,
        "half_y": half_y,
        "speed_x": speed_x,
        "speed_y": speed_y,
        "distance_weight": distance_weight,
        "speed_weight": speed_weight,
        "heading": heading,
        "angle_weight": angle_weight,
    }
    if transition.terminated:
        x, y = latents[-1][object]
        speed_only: dict[str, Any] = {**shape, "distance_weight": 0.0, "speed_weight": 1.0, "heading": None}
        speed = -lander_shaping(latents[-2:], fs, **speed_only)
        landed = transition.rested or (y / fs[0] >= ground_y and speed < landing_speed and 0.0 < x < fs[1])
        return landing_bonus if landed else -crash_penalty
    reward = lander_shaping(latents, fs, **shape) - lander_shaping(latents[:-1], fs, **shape) if len(latents) >= 3 else 0.0
    if action_costs:
        a = int(transition.action)
        if not 0 <= a < len(action_costs):
            raise ValueError(f"Expected an action index below {len(action_costs)} (the spec's action_costs), got {transition.action!r}")
        reward -= action_costs[a]
    return reward
