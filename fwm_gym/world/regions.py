"""Regions of a world spec's frame: the crop of the rendered frame, and static objects.

Ordinary games draw more than the objects that move: score digits and a HUD in the colours of
the players, walls in the colour of the ball, rows of bricks. A world spec handles them as data:

* ``crop`` (``[top, left, bottom, right]``, pixels of the *rendered* frame, end exclusive) is cut
  out of every real frame before it is resized to ``frame_size``
  (:meth:`fwm_gym.pipeline.perception.Perception.frame`): what lies outside (a score line) is never seen.
* ``static`` lists :class:`StaticSpec` objects: a name, colours and a box of the (cropped,
  resized) frame. The colour segmenter gives their pixels to no moving object, so a wall in the
  ball's colour is not the ball; they are not in the latent (never predicted, never moved) and
  stay in the background plate of Algorithm 2.

Example:
    >>> StaticSpec("wall", [(236, 236, 236)], (0, 0, 160, 8)).box
    (0, 0, 160, 8)
    >>> check_crop((10, 0, 5, 20))
    Traceback (most recent call last):
    ...
    fwm_gym.world.json_values.FieldError: crop: expected top < bottom and left < right, got [10, 0, 5, 20]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fwm_gym.world.json_values import FieldError, brief
from fwm_gym.world.spec_fields import named_colors

__all__ = ["StaticSpec", "check_crop", "check_point", "check_statics", "apply_crop", "MAX_CROP_SIDE"]

MAX_CROP_SIDE = 16384  # px of a rendered frame


def _ints(value: Any, n: int, field: str, what: str) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in value)
        if any(isinstance(v, bool) or int(v) != v for v in value):
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise FieldError(field, f"expected {what}, got {brief(value)}") from None
    if len(out) != n:
        raise FieldError(field, f"expected {what}, got {brief(value)}")
    return out


@dataclass(frozen=True)
class StaticSpec:
    """A static object of the world (a wall, the ground, a row of bricks).

    Attributes:
        name: its name (``[a-z_][a-z0-9_]*``, distinct from the objects' names).
        colors: its RGB colours.
        box: ``(x0, y0, x1, y1)`` in pixels of the spec's frame (end exclusive): the pixels of
            these colours inside it belong to this static object and to no moving object.
    """

    name: str
    colors: tuple[tuple[int, int, int], ...]
    box: tuple[int, int, int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "colors", named_colors(self.name, self.colors))  # a moving object's rules
        x0, y0, x1, y1 = _ints(self.box, 4, "box", "a box [x0, y0, x1, y1] of four integers")
        if not (0 <= x0 < x1 and 0 <= y0 < y1):
            raise FieldError("box", f"expected 0 <= x0 < x1 and 0 <= y0 < y1, got {brief(self.box)}")
        object.__setattr__(self, "box", (x0, y0, x1, y1))

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The box as a boolean mask of a frame of ``shape`` ``(H, W)``."""
        out = np.zeros(shape, bool)
        x0, y0, x1, y1 = self.box
        out[y0:y1, x0:x1] = True
        return out


def check_point(point: Any, field: str) -> tuple[float, float] | None:
    """``None`` or a point ``(x, y)`` of two finite numbers, else a :class:`FieldError`."""
    if point is None:
        return None
    at = tuple(point) if isinstance(point, (list, tuple)) else ()
    if len(at) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in at):
        raise FieldError(field, f"expected a point [x, y] of two finite numbers, got {brief(point)}")
    return float(at[0]), float(at[1])


def check_crop(crop: Any) -> tuple[int, int, int, int] | None:
    """The crop as four integers, or a :class:`FieldError` naming ``crop``."""
    if crop is None:
        return None
    top, left, bottom, right = _ints(crop, 4, "crop", "a crop [top, left, bottom, right] of four integers")
    if not (top < bottom and left < right):
        raise FieldError("crop", f"expected top < bottom and left < right, got {brief(list(crop))}")
    if top < 0 or left < 0 or bottom > MAX_CROP_SIDE or right > MAX_CROP_SIDE:
        raise FieldError("crop", f"expected a crop inside a frame of at most {MAX_CROP_SIDE}x{MAX_CROP_SIDE}, got {brief(crop)}")
    return top, left, bottom, right


def check_statics(statics: Sequence[StaticSpec], object_names: Sequence[str], frame_size: tuple[int, int]) -> None:
    """Static objects with unique names (not an object's) and boxes inside the frame."""
    h, w = frame_size
    seen = set(object_names)
    for i, s in enumerate(statics):
        if s.name in seen:
            raise FieldError(f"static[{i}].name", f"expected a name used by no object or other static object, got {s.name!r} again")
        seen.add(s.name)
        x0, y0, x1, y1 = s.box
        if x1 > w or y1 > h:
            raise FieldError(f"static[{i}].box", f"expected a box inside the {h}x{w} frame (x1 <= {w}, y1 <= {h}), got {list(s.box)}")


def apply_crop(frame: np.ndarray, crop: tuple[int, int, int, int] | None) -> np.ndarray:
    """``frame`` cut to ``crop``; a frame too small for it is a ``ValueError``."""
    if crop is None:
        return frame
    top, left, bottom, right = crop
    h, w = frame.shape[:2]
    if bottom > h or right > w:
        raise ValueError(
            f"The world spec's crop [top, left, bottom, right] = {list(crop)} does not fit a rendered frame of {h}x{w}: "
            "is the spec made for another env (or frames already cropped)?"
        )
    return frame[top:bottom, left:right]
