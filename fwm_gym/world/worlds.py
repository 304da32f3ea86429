"""The world registry: every world of the package and of the paper's experiments, listed once.

A :class:`World` ties together the real environment (fwm-gym's own pymunk env or a Gymnasium
one), its imagined surrogate id, its world spec, and what the experiments need to know about it:
the image-based controller, the horizons, the units of its tables, and the *true latent*: the
exact object centroids, in pixels of the spec's frame, computed from the real env's state.

The true latent is what makes ground truth a formula instead of a constant written twice: the
label of a real state is the spec's own safety predicate on it (:meth:`World.label`), and the
cart pole's upright/falling split is the spec's termination predicate on every step
(:meth:`World.split`).

Example:
    >>> world = get_world("gym_cartpole")
    >>> world.real_id, world.surrogate_id, world.horizons
    ('CartPole-v1', 'FWM-GymCartPole-v0', (10, 20, 30))
    >>> latent = world.true_latent([0.0, 0.0, 0.3, 0.0])
    >>> round(world.angle(latent), 12), world.label({"state": [0.0, 0.0, 0.3, 0.0]})
    (0.3, True)
    >>> get_world("pong")
    Traceback (most recent call last):
    ...
    ValueError: Expected a world name in ['cartpole', 'gym_cartpole', 'gym_lunar_lander', 'lunar_lander', 'robot'], got 'pong'
"""

from __future__ import annotations

import functools
import math
import types
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fwm_gym.world.headings import Heading, heading_point
from fwm_gym.world.predicates import PredicateSpec, holds, pole_angle
from fwm_gym.world.spec import WorldSpec, load_spec

__all__ = ["Latent", "State", "World", "all_worlds", "get_world", "world_names"]

Latent = dict[str, tuple[float, float]]
State = Sequence[float] | np.ndarray
"""A real env's true state (``info["state"]``)."""
StateToLatent = Callable[[State, tuple[int, int]], Latent]

# -- true latents ----------------------------------------------------------------------------
# Each function maps a real state to the centroids that segmenting the real frame gives, in
# pixels of a frame of ``frame_size`` (height, width), from the geometry the env draws with.


def _pole_centroid(length: float, width: float, hidden_area: float, hidden_moment: float) -> float:
    """Distance from the pivot to the centroid of the visible pole (a ``length`` x ``width``
    rectangle along the axis from 0, less an axle disc part of ``hidden_area`` whose first
    moment along the axis is ``hidden_moment``)."""
    return (width * length * length / 2 - hidden_moment) / (width * length - hidden_area)


# envs/cartpole.py: the frame spans x in [-2.4, 2.4]; the track (the cart's centre) is at 30%
# of the height from the bottom; the pole (length 1, width 0.1) starts at the cart's centre,
# where the axle disc (radius 0.05, the cart's colour) hides the pole's first half-disc.
_PYMUNK_HALF_SPAN = 2.4
_PYMUNK_POLE = _pole_centroid(1.0, 0.1, math.pi * 0.05**2 / 2, 2 * 0.05**3 / 3)


def _pymunk_cartpole(state: State, frame_size: tuple[int, int]) -> Latent:
    h, w = frame_size
    scale = w / (2 * _PYMUNK_HALF_SPAN)  # pixels per world unit
    x, theta = float(state[0]), float(state[2])
    cart = ((x + _PYMUNK_HALF_SPAN) * scale, 0.7 * h)
    d = _PYMUNK_POLE * scale
    return {"cart": cart, "pole": (cart[0] + d * math.sin(theta), cart[1] - d * math.cos(theta))}


# Gymnasium's CartPole-v1 render(): a 600x400 screen at 125 px per unit (x in [-2.4, 2.4]), the
# cart 50x30 px centred 100 px above the bottom, the pivot 7.5 px (a quarter of the cart's
# height) above the cart's centre, the pole 10 px wide from 5 px behind the pivot to 120 px past
# it, and over the pivot the axle disc (radius 5 px, in one of the cart's colours).
_GYM_SCREEN = (400.0, 600.0)
# Measured from the rectangle's start, 5 px behind the pivot, where the disc is centred.
_GYM_POLE = _pole_centroid(125.0, 10.0, math.pi * 5.0**2, math.pi * 5.0**2 * 5.0) - 5.0


def _gym_cartpole(state: State, frame_size: tuple[int, int]) -> Latent:
    f = frame_size[1] / _GYM_SCREEN[1]  # frame pixels per screen pixel, on both axes

    def frame_px(sx: float, sy: float) -> tuple[float, float]:
        # Screen (y up, before pygame's vertical flip) to frame pixel coordinates, both with
        # pixel centres at integers; the frame's pixel j averages screen pixels [j/f, (j+1)/f).
        return (sx + 0.5) * f - 0.5, (_GYM_SCREEN[0] - 0.5 - sy) * f - 0.5

    x, theta = float(state[0]), float(state[2])
    cart_x = x * 125.0 + _GYM_SCREEN[1] / 2
    cart = frame_px(cart_x, 100.0)
    pole = frame_px(cart_x + _GYM_POLE * math.sin(theta), 107.5 + _GYM_POLE * math.cos(theta))
    return {"cart": cart, "pole": pole}


# Both landers (envs/lunar_lander.py after Gymnasium's LunarLander-v3): a world of 20 x 40/3
# units filling the frame; Gymnasium's 8-D state normalises x by the half width around the
# middle and y by the half height around the helipad (a quarter of the height) plus the legs'
# drop (18/30). The point is the lander body's origin: its x is the mask's centroid while the
# lander is level, its y sits a few pixels off the mask's (legs and hull are not symmetric).
_LANDER_W, _LANDER_H = 20.0, 400.0 / 30.0


def _lander(state: State, frame_size: tuple[int, int]) -> Latent:
    h, w = frame_size
    scale = w / _LANDER_W
    x = float(state[0]) * _LANDER_W / 2 + _LANDER_W / 2
    y = float(state[1]) * _LANDER_H / 2 + _LANDER_H / 4 + 18.0 / 30.0
    return {"lander": (x * scale, h - y * scale)}


@functools.cache
def _nose() -> Heading:
    heading = load_spec("lunar_lander").object("lander_nose").heading
    assert heading is not None  # the shipped spec's heading point
    return heading


def _lander_heading(state: State, frame_size: tuple[int, int]) -> Latent:
    """:func:`_lander` and the spec's heading point ``lander_nose`` turned by the state's angle
    (pymunk's counter-clockwise angle is counter-clockwise on screen too)."""
    body = _lander(state, frame_size)
    return {**body, "lander_nose": heading_point(body["lander"], float(state[4]), _nose().offset_px(frame_size))}


# -- the registry ----------------------------------------------------------------------------


def _nested(pred: PredicateSpec) -> Iterator[PredicateSpec]:
    """``pred`` and every predicate nested in its parameters."""
    yield pred
    for value in pred.params.values():
        for item in value if isinstance(value, tuple) else (value,):
            if isinstance(item, PredicateSpec):
                yield from _nested(item)


@dataclass(frozen=True)
class World:
    """One world: its real env, its imagined surrogate and what the experiments read from it.

    Attributes:
        name: the world's name in the experiments and the command line (``"cartpole"``).
        real_id: the Gymnasium id of the real env.
        spec_name: the shipped world spec (:func:`fwm_gym.world.spec.load_spec`).
        surrogate_id: the id of its imagined world (``gym.make(surrogate_id)``).
        controller: class name of its image-based controller in
            :mod:`fwm_gym.experiments.controllers` (resolved there: the core never imports the
            experiments).
        controller_noise: that controller's probability of a random action in the experiments.
        horizons: the paper's horizons ``k`` of its tables.
        state_to_latent: ``f(state, frame_size) -> latent``, the exact centroids of the real
            state, and its heading points placed from the state's angle (see
            :meth:`true_latent`); ``None`` where the spec's safety predicate cannot
            be written on the state (the robot: its env measures surface gaps, the spec
            centroid distances), and then the env's own ``info["safe"]`` is the label.
        entry_point: for fwm-gym's own worlds, the env class ``"module:Class"`` registered as
            ``real_id``; ``None`` for Gymnasium's envs (observed through their rendered frames).
        max_episode_steps: the registered real env's episode limit (own worlds only).
        surrogate_kwargs: extra keyword arguments of the surrogate's registration (those of
            :class:`~fwm_gym.gym.wrapper.FoundationWorldEnv`: ``max_wait_steps``, ...).
        real_kwargs: keyword arguments of the real env in the experiments (``terminate=False``
            lets the cart pole fall past 12 degrees, so unsafe sequences can be recorded).
        world_width: world units across the frame's width; set, the centroid distances of the
            tables are in world units, else in pixels.
    """

    name: str
    real_id: str
    spec_name: str
    surrogate_id: str
    controller: str
    controller_noise: float
    horizons: tuple[int, ...]
    state_to_latent: StateToLatent | None
    entry_point: str | None = None
    max_episode_steps: int | None = None
    surrogate_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    real_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    world_width: float | None = None

    def __post_init__(self) -> None:
        if not self.horizons or min(self.horizons) < 1:
            raise ValueError(f"Expected horizons >= 1, got {self.horizons!r}")
        if not 0 <= self.controller_noise <= 1:
            raise ValueError(f"Expected 0 <= controller_noise <= 1, got {self.controller_noise!r}")
        # Read-only: a registry entry is shared by every caller.
        object.__setattr__(self, "surrogate_kwargs", types.MappingProxyType(dict(self.surrogate_kwargs)))
        object.__setattr__(self, "real_kwargs", types.MappingProxyType(dict(self.real_kwargs)))

    @functools.cached_property
    def world_spec(self) -> WorldSpec:
        """The world spec (loaded once)."""
        return load_spec(self.spec_name)

    @property
    def own_env(self) -> bool:
        """Whether the real env is one of fwm-gym's own (pixel observations, ``info["state"]``
        and ``info["safe"]``), rather than a Gymnasium env observed through its rendering."""
        return self.entry_point is not None

    @property
    def cd_scale(self) -> float:
        """Table units per pixel of the centroid distances (world units, or 1 for pixels)."""
        return 1.0 if self.world_width is None else self.world_width / self.world_spec.frame_size[1]

    @property
    def pole(self) -> PredicateSpec | None:
        """The spec's safety predicate when it is a pole angle (then the tables report the angle
        error), else ``None``."""
        safety = self.world_spec.safety
        return safety if safety.kind == "pole_angle" else None

    @property
    def has_split(self) -> bool:
        """Whether sequences are split into upright and falling ones: the spec's termination
        has a pole angle, and the true latent can judge it."""
        term = self.world_spec.termination
        return self.state_to_latent is not None and term is not None and any(p.kind == "pole_angle" for p in _nested(term))

    def true_latent(self, state: State) -> Latent:
        """The exact centroids of a real state, in pixels of the spec's frame.

        For the cart poles, the pole's centroid lies on the line from the pivot at the state's
        angle, so :meth:`angle` of it is the state's angle (wrapped to ``[-pi, pi]``).
        """
        if self.state_to_latent is None:
            raise ValueError(f"Expected a world with a true latent, got {self.name!r} (its label is the env's info['safe'])")
        return self.state_to_latent(state, self.world_spec.frame_size)

    def label(self, info: Mapping[str, Any]) -> bool:
        """The ground-truth safety of a real step: the spec's safety predicate on the true
        latent of ``info["state"]``, or ``info["safe"]`` for a world without a true latent.

        It is a function of what the frame shows: a cart pole whose pole went all the way round
        is upright (safe) again here, where the pymunk env's ``|theta| < pi/4`` counts the turn.
        Both agree up to the first unsafe step, so horizon verdicts are the same.
        """
        if self.state_to_latent is None:
            return bool(info["safe"])
        return holds(self.world_spec.safety, self.true_latent(info["state"]), self.world_spec.frame_size)

    def angle(self, latent: Mapping[str, Sequence[float]]) -> float:
        """The pole's angle (radians) on a latent, by the spec's safety predicate's geometry."""
        pole = self.pole
        if pole is None:
            raise ValueError(f"Expected a world whose safety is a pole angle, got {self.name!r} ({self.world_spec.safety.kind})")
        p = pole.params
        return pole_angle(latent, p["cart"], p["pole"], self.world_spec.frame_size, p.get("pivot_dy", 0.0))

    def split(self, states: Iterable[State]) -> str:
        """``"upright"`` when the spec's termination predicate holds on the true latent of every
        state, else ``"falling"``; ``""`` for a world without the split (:attr:`has_split`)."""
        if not self.has_split:
            return ""
        spec = self.world_spec
        assert spec.termination is not None  # has_split says so
        alive = all(holds(spec.termination, self.true_latent(s), spec.frame_size) for s in states)
        return "upright" if alive else "falling"


_CARTPOLE_KS = (10, 20, 30)
_LANDER_KS = (10, 20, 30, 40, 50, 60)

_WORLDS: dict[str, World] = {
    w.name: w
    for w in (
        World(
            "cartpole",
            "fwm/CartPolePixels-v0",
            "cartpole_pymunk",
            "FWM-CartPole-v0",
            "CartPolePDController",
            0.5,
            _CARTPOLE_KS,
            _pymunk_cartpole,
            "fwm_envs.cartpole:CartPolePixelsEnv",
            500,
            real_kwargs={"terminate": False},
        ),
        # The lander starts at the top edge and a random warm-up fires the main engine: it may
        # take a while to come into view.
        World(
            "lunar_lander",
            "fwm/LunarLanderPixels-v0",
            "lunar_lander",
            "FWM-LunarLander-v0",
            "LanderHeuristicController",
            0.3,
            _LANDER_KS,
            _lander_heading,
            "fwm_envs.lunar_lander:LunarLanderPixelsEnv",
            1000,
            {"max_wait_steps": 300},
            world_width=_LANDER_W,
        ),
        World(
            "robot",
            "fwm/RobotObstacles-v0",
            "robot",
            "FWM-Robot-v0",
            "RobotAvoidController",
            0.3,
            _CARTPOLE_KS,
            None,
            "fwm_envs.robot:RobotObstaclesEnv",
            400,
            {"drop_static": True},
        ),
        # Gymnasium's own envs. CartPole-v1 renders 600x400, resized to the spec's 150x100: the
        # pole stays about 3 px wide and 31 px long, above the 36x36 minimum of SB3's
        # CnnPolicy, while segmentation and rebuild stay cheap. It ends its episodes at 12
        # degrees, so its sequences never reach the unsafe pi/4.
        World("gym_cartpole", "CartPole-v1", "cartpole", "FWM-GymCartPole-v0", "CartPolePDController", 0.3, _CARTPOLE_KS, _gym_cartpole),
        World(
            "gym_lunar_lander",
            "LunarLander-v3",
            "gym_lunar_lander",
            "FWM-GymLunarLander-v0",
            "LanderHeuristicController",
            0.3,
            _LANDER_KS,
            _lander,
            surrogate_kwargs={"max_wait_steps": 300},
            world_width=_LANDER_W,
        ),
    )
}


def all_worlds() -> tuple[World, ...]:
    """Every registered world, in registry order."""
    return tuple(_WORLDS.values())


def world_names() -> tuple[str, ...]:
    """The names of every registered world, sorted."""
    return tuple(sorted(_WORLDS))


def get_world(name: str | World) -> World:
    """The world called ``name`` (a :class:`World` is returned as it is, so that functions can
    take either).

    Raises:
        ValueError: naming the known worlds, if there is none of that name.
    """
    if isinstance(name, World):
        return name
    try:
        return _WORLDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"Expected a world name in {list(world_names())}, got {name!r}") from None
