"""The shipped predicate kinds: ``pole_angle``, ``heading_angle``, ``coord_range``, ``min_distance``, ``all_of``,
``any_of``, ``not``.

Each is a function registered with :func:`fwm_gym.world.predicates.predicate`, with a check of what its
types do not say (an angle in range, a non-empty list). :mod:`fwm_gym.world.spec` imports this module,
so the kinds are registered before any spec loads (and whenever any module of the package is
imported, since the package imports the spec module).

    >>> from fwm_gym.world.predicates import PredicateSpec, holds
    >>> holds(PredicateSpec("coord_range", {"object": "ball", "high": 0.5}), {"ball": (10.0, 5.0)}, (100, 100))
    True
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

from fwm_gym.world.predicates import Axis, Latent, ObjectName, PredicateSpec, holds, pole_angle, predicate

__all__: list[str] = []  # nothing to import: the kinds are used by name, through the registry


def _check_pole_angle(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    if params["cart"] == params["pole"]:
        yield "pole", f"expected an object other than the cart, got {params['pole']!r} twice"
    if not 0 < params["max_abs_angle"] <= math.pi:
        yield "max_abs_angle", f"expected an angle in (0, pi] radians, got {params['max_abs_angle']!r}"
    if not -1 <= params.get("pivot_dy", 0.0) <= 1:
        yield "pivot_dy", f"expected a fraction of the frame height in [-1, 1], got {params['pivot_dy']!r}"


def _check_heading_angle(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    if params["object"] == params["heading"]:
        yield "heading", f"expected a heading point other than the body, got {params['heading']!r} twice"
    if not 0 < params["max_abs_angle"] <= math.pi:
        yield "max_abs_angle", f"expected an angle in (0, pi] radians, got {params['max_abs_angle']!r}"


def _check_coord_range(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    low, high = params.get("low", -math.inf), params.get("high", math.inf)
    if not low < high:
        yield "high", f"expected low < high, got low={low!r}, high={high!r}"
    if not params.get("scale", 1.0) > 0:
        yield "scale", f"expected a scale > 0, got {params['scale']!r}"


def _check_min_distance(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    if not params["others"]:
        yield "others", "expected at least one other object"
    elif params["object"] in params["others"]:
        yield "others", f"expected objects other than {params['object']!r} itself"
    if not 0 <= params["threshold"] <= 1:
        yield "threshold", f"expected a fraction of the frame's larger side in [0, 1], got {params['threshold']!r}"


def _check_some(params: Mapping[str, Any]) -> Iterator[tuple[str, str]]:
    if not params["predicates"]:
        yield "predicates", "expected at least one predicate"


@predicate("pole_angle", _check_pole_angle)
def _pole_upright(
    latent: Latent, frame_size: tuple[int, int], *, cart: ObjectName, pole: ObjectName, max_abs_angle: float, pivot_dy: float = 0.0
) -> bool:
    """The pole leans less than ``max_abs_angle`` radians from the vertical (see :func:`pole_angle`)."""
    return abs(pole_angle(latent, cart, pole, frame_size, pivot_dy)) < max_abs_angle


@predicate("heading_angle", _check_heading_angle)
def _heading_upright(latent: Latent, frame_size: tuple[int, int], *, object: ObjectName, heading: ObjectName, max_abs_angle: float) -> bool:
    """A free body (the lander) leans less than ``max_abs_angle`` radians: its ``heading`` point
    (:mod:`fwm_gym.world.headings`) lies within that angle of straight above its centroid."""
    return abs(pole_angle(latent, object, heading, frame_size)) < max_abs_angle


@predicate("coord_range", _check_coord_range)
def _coord_range(
    latent: Latent,
    frame_size: tuple[int, int],
    *,
    object: ObjectName,
    axis: Axis = "x",
    low: float = -math.inf,
    high: float = math.inf,
    scale: float = 1.0,
) -> bool:
    """``low < coord < high`` with coord in units of ``scale`` per frame extent (1: fractions)."""
    index, extent = (0, frame_size[1]) if axis == "x" else (1, frame_size[0])
    return low < latent[object][index] / extent * scale < high


@predicate("min_distance", _check_min_distance)
def _min_distance(latent: Latent, frame_size: tuple[int, int], *, object: ObjectName, others: Sequence[ObjectName], threshold: float) -> bool:
    """Every other object's centroid is farther than ``threshold`` (fraction of the larger side)."""
    x, y = latent[object]
    limit = threshold * max(frame_size)
    return all(math.hypot(latent[o][0] - x, latent[o][1] - y) > limit for o in others)


@predicate("all_of", _check_some)
def _all_of(latent: Latent, frame_size: tuple[int, int], *, predicates: Sequence[PredicateSpec]) -> bool:
    """Every nested predicate holds."""
    return all(holds(p, latent, frame_size) for p in predicates)


@predicate("any_of", _check_some)
def _any_of(latent: Latent, frame_size: tuple[int, int], *, predicates: Sequence[PredicateSpec]) -> bool:
    """At least one nested predicate holds."""
    return any(holds(p, latent, frame_size) for p in predicates)


@predicate("not")
def _not(latent: Latent, frame_size: tuple[int, int], *, predicate: PredicateSpec) -> bool:
    """The nested predicate does not hold."""
    return not holds(predicate, latent, frame_size)
