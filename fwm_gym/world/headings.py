"""Heading points: a second point on a free rigid body, so that the latent carries its turn.

A centroid says where a body is, not how it is turned. A hinged body's turn is in the latent
already: the line from its pivot to its centroid (:mod:`fwm_gym.world.links`). A free body,
such as the lander, has no such point in the frame, and it is steered through its tilt: the
side engines turn it, then the main engine pushes along it. A world spec can give such a body
a *heading point* (``ObjectSpec.heading``, JSON ``"heading": {"of": "lander", "offset": [0.0,
-0.1]}``). That is an object with no colours of its own, at a point fixed on the body: the
body's centroid plus ``offset`` (fractions of the frame's width and height, image axes: ``dy <
0`` is above the centroid) when the body has its reference orientation, turned with the body
from there:

* perception measures the body's turn from its pixels (:mod:`fwm_gym.pipeline.heading`) and
  places the point (:func:`heading_point`);
* predictors forecast it like any other object. A ``rigid_link`` constraint on it (anchor: the
  body) keeps it at its distance, so only its angle about the body is free;
* the latent observation and the rebuild treat it as hinged to the body at the body's
  centroid (:attr:`~fwm_gym.world.spec.ObjectSpec.hinge`). Its angle is the body's turn, and
  the rebuild turns the body's pixels by it (:func:`~fwm_gym.world.links.link_transforms`).

Turns are counter-clockwise on screen for positive angles, as :func:`cv2.getRotationMatrix2D`
and a y-up simulator (pymunk, Box2D) seen through a y-down image agree.

Example:
    >>> x, y = heading_point((50.0, 40.0), 0.0, (0.0, -10.0))
    >>> round(x, 6), round(y, 6)  # upright: 10 px above the centroid
    (50.0, 30.0)
    >>> x, y = heading_point((50.0, 40.0), math.pi / 2, (0.0, -10.0))
    >>> round(x, 6), round(y, 6)  # a quarter turn counter-clockwise: 10 px to the left
    (40.0, 40.0)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from fwm_gym.world.json_values import FieldError, brief
from fwm_gym.world.links import frame_offset

__all__ = ["Heading", "check_headings", "heading_point"]


@dataclass(frozen=True)
class Heading:
    """Where a heading point sits on its body (the JSON of ``ObjectSpec.heading``).

    Attributes:
        of: the body the point is fixed on (an object with colours, not hinged to another).
        offset: the point's place relative to the body's centroid in the reference
            orientation, ``(dx, dy)`` as fractions of the frame's width and height, image axes.
            It must not be ``(0, 0)``: a point on the centroid has no direction.
        symmetric: the body is mirror-symmetric about the line from its centroid towards the
            point in its reference orientation (the lander, upright). Its zero is then found
            from its shape: the mirror-symmetric orientation nearest the first view in which
            perception sees it whole. Without it, that first view is the zero.
    """

    of: str
    offset: tuple[float, float] = (0.0, -0.1)
    symmetric: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.of, str):
            raise FieldError("of", f"expected an object name, got {brief(self.of)}")
        dx, dy = frame_offset(self.offset)
        if dx == 0.0 and dy == 0.0:
            raise FieldError("offset", "expected a point off the body's centroid, got [0, 0] (it would have no direction)")
        object.__setattr__(self, "offset", (dx, dy))

    def offset_px(self, frame_size: tuple[int, int]) -> tuple[float, float]:
        """The offset in pixels of a ``(height, width)`` frame."""
        h, w = frame_size
        return (self.offset[0] * w, self.offset[1] * h)


def heading_point(center: Sequence[float], angle: float, offset_px: Sequence[float]) -> tuple[float, float]:
    """The point ``offset_px`` from ``center`` turned by ``angle`` radians, counter-clockwise on
    screen (image axes, ``y`` down)."""
    c, s = math.cos(angle), math.sin(angle)
    dx, dy = float(offset_px[0]), float(offset_px[1])
    return (float(center[0]) + c * dx + s * dy, float(center[1]) - s * dx + c * dy)


def check_headings(objects: Sequence[tuple[str, Heading | None, bool, bool]]) -> None:
    """:class:`FieldError` at ``objects[i]...`` for a heading point with colours or a pivot of
    its own, on an unknown object, on itself or on another heading point, on a hinged body, or a
    second point on one body. ``objects``: ``(name, heading, has colours, has a pivot)`` in spec
    order."""
    names = [name for name, *_ in objects]
    by_name = {name: (heading, pivoted) for name, heading, _, pivoted in objects}
    bodies: dict[str, str] = {}
    for i, (name, heading, colored, pivoted) in enumerate(objects):
        if heading is None:
            continue  # its colours are checked by ObjectSpec
        where = f"objects[{i}].heading.of"
        if colored:
            raise FieldError(
                f"objects[{i}].colors", f"expected no colours for the heading point {name!r} (it is placed from {heading.of!r}'s pixels)"
            )
        if pivoted:
            raise FieldError(f"objects[{i}].pivot", f"expected no pivot for the heading point {name!r} (it turns about {heading.of!r}'s centroid)")
        if heading.of == name or heading.of not in names:
            raise FieldError(where, f"expected another object of the spec, got {heading.of!r}; objects: {names}")
        body_heading, body_pivoted = by_name[heading.of]
        if body_heading is not None or body_pivoted:
            raise FieldError(where, f"expected a free body, got {heading.of!r}, which is itself {'a heading point' if body_heading else 'hinged'}")
        if heading.of in bodies:
            raise FieldError(where, f"expected one heading point per body, got {bodies[heading.of]!r} and {name!r} on {heading.of!r}")
        bodies[heading.of] = name
