"""Safety predicates phi on the interpretable latent (object centroids), and horizon verdicts.

The paper's point is that a centroid latent has a physical meaning, so safety is a formula on
it rather than a learned classifier. Predicates are named here and referenced from world specs
by name and JSON-safe parameters (:class:`fwm_gym.spec.PredicateSpec`).

A latent is a mapping ``object name -> (x, y)`` in pixels of a frame of ``frame_size``
``(height, width)``. Parameters are given in frame-relative units so that a spec does not
depend on the frame size it is rendered at.

Example:
    >>> from fwm_gym.spec import PredicateSpec
    >>> upright = PredicateSpec("pole_angle", {"cart": "c", "pole": "p", "max_abs_angle": 0.785})
    >>> evaluate(upright, {"c": (50.0, 80.0), "p": (52.0, 60.0)}, (100, 100))
    True
    >>> evaluate(upright, {"c": (50.0, 80.0), "p": (75.0, 78.0)}, (100, 100))
    False
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

from fwm_gym.spec import PredicateSpec

__all__ = ["PREDICATES", "evaluate", "check_predicate", "pole_angle", "horizon_verdict"]

Latent = Mapping[str, Sequence[float]]


def pole_angle(latent: Latent, cart: str, pole: str, frame_size: tuple[int, int], pivot_dy: float = 0.0) -> float:
    """Angle of the pole from the vertical, in radians, positive when it leans right.

    The pivot is the cart's centroid moved up by ``pivot_dy`` (a fraction of the frame height);
    the angle is that of the line from the pivot to the pole's centroid (the paper computes the
    angle "by the centroids of the cart and pole").
    """
    cx, cy = latent[cart]
    px, py = latent[pole]
    pivot_y = cy - pivot_dy * frame_size[0]
    return math.atan2(px - cx, pivot_y - py)


def _pole_angle(latent: Latent, frame_size: tuple[int, int], *, cart: str, pole: str, max_abs_angle: float, pivot_dy: float = 0.0) -> bool:
    return abs(pole_angle(latent, cart, pole, frame_size, pivot_dy)) < max_abs_angle


def _coord_range(
    latent: Latent,
    frame_size: tuple[int, int],
    *,
    object: str,
    axis: str = "x",
    low: float = -math.inf,
    high: float = math.inf,
    scale: float = 1.0,
) -> bool:
    """``low < coord < high`` with coord in units of ``scale`` per frame extent (1: fractions)."""
    index = {"x": 0, "y": 1}[axis]
    extent = frame_size[1] if axis == "x" else frame_size[0]
    value = latent[object][index] / extent * scale
    return low < value < high


def _min_distance(latent: Latent, frame_size: tuple[int, int], *, object: str, others: Sequence[str], threshold: float) -> bool:
    """Every other object's centroid is farther than ``threshold`` (fraction of the larger side)."""
    x, y = latent[object]
    limit = threshold * max(frame_size)
    return all(math.hypot(latent[o][0] - x, latent[o][1] - y) > limit for o in others)


def _all_of(latent: Latent, frame_size: tuple[int, int], *, predicates: Sequence[Mapping[str, Any]]) -> bool:
    return all(evaluate(PredicateSpec(**p), latent, frame_size) for p in predicates)


PREDICATES: dict[str, Callable[..., bool]] = {
    "pole_angle": _pole_angle,
    "coord_range": _coord_range,
    "min_distance": _min_distance,
    "all_of": _all_of,
}

_OBJECT_PARAMS = {"cart", "pole", "object"}


def _referenced_objects(pred: PredicateSpec) -> Iterable[str]:
    for key, value in pred.params.items():
        if key in _OBJECT_PARAMS:
            yield value
        elif key == "others":
            yield from value
        elif key == "predicates":
            for sub in value:
                yield from _referenced_objects(PredicateSpec(**sub))


def check_predicate(pred: PredicateSpec, object_names: Sequence[str]) -> None:
    """Raise ``ValueError`` unless ``pred`` names a known predicate over known objects."""
    if pred.kind not in PREDICATES:
        raise ValueError(f"Unknown predicate kind {pred.kind!r}; known: {sorted(PREDICATES)}")
    if pred.kind == "all_of":
        for sub in pred.params.get("predicates", []):
            check_predicate(PredicateSpec(**sub), object_names)
    missing = sorted(set(_referenced_objects(pred)) - set(object_names))
    if missing:
        raise ValueError(f"Predicate {pred.kind!r} names unknown objects {missing}; objects: {list(object_names)}")


def evaluate(pred: PredicateSpec, latent: Latent, frame_size: tuple[int, int]) -> bool:
    """Evaluate ``pred`` on a latent (``name -> (x, y)`` pixels)."""
    try:
        fn = PREDICATES[pred.kind]
    except KeyError:
        raise ValueError(f"Unknown predicate kind {pred.kind!r}; known: {sorted(PREDICATES)}") from None
    return bool(fn(latent, frame_size, **pred.params))


def horizon_verdict(verdicts: Iterable[bool]) -> bool:
    """The paper's horizon safety: phi holds at every step t+m, ..., t+m+k."""
    return all(verdicts)
