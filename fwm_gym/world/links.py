"""Hinged bodies: which object turns about a pivot on which, and the pixel motion that follows.

Algorithm 2 moves each object's pixels by its centroid's change, so a body that turns (the cart
pole's pole, a pendulum's link) would be drawn at its reset angle for ever. A world spec can say
that an object is hinged to another (``ObjectSpec.pivot``, JSON ``"pivot": {"parent": "cart",
"offset": [0.0, -0.01875]}``): the pivot is a point fixed on the parent, the parent's centroid
plus ``offset`` (fractions of the frame's width and height, image axes: ``y`` grows downwards)
in the last real frame, and it moves with the parent's pixels from there. The latent already
holds both ends, so the body's angle is that of the line from the pivot to its centroid, and
:func:`link_transforms` turns each hinged body by the change of that angle:

* the body's pixels are turned by ``dtheta = angle(new) - angle(reference)`` about the pivot and
  placed so that their centroid lands on the predicted one (``T(q) = R(q - c_ref) + c_new``).
  Where the pivot-to-centroid distance is kept (the world's ``rigid_link`` constraint keeps it),
  the pivot then lands on the moved pivot exactly: a turn about the pivot plus the parent's
  motion. Where it is not, the centroid wins, as in the shift-only rebuild;
* a parent's own turn carries its children's pivots (a chain of links), so parents are
  transformed first; the links must not form a cycle (:func:`check_pivots`);
* a body whose centroid sits on its pivot (closer than ``1e-6`` px) has no angle: it is only
  moved;
* a heading point (:mod:`fwm_gym.world.headings`) is hinged at its body's centroid and has no
  pixels: its turn is the body's, so the body's pixels are turned by it about the body's
  centroid, which lands on the body's predicted centroid.

The offset is taken in the frame's axes at the last real frame: exact for a pivot on a parent
that does not turn there (the cart), an approximation for a link of a chain that is already
turned at reset.

Example:
    >>> import numpy as np
    >>> pivots = resolve_pivots([("cart", None), ("pole", Pivot("cart", (0.0, 0.0)))], (100, 100))
    >>> ref = np.array([[50.0, 50.0], [50.0, 40.0]])  # the pole stands straight up, 10 px
    >>> new = np.array([[50.0, 50.0], [60.0, 50.0]])  # it has fallen flat to the right
    >>> t = link_transforms(pivots, ref, new)
    >>> t[0] is None, np.round(t[1], 6).tolist()  # a quarter turn clockwise on screen
    (True, [[0.0, -1.0, 100.0], [1.0, 0.0, 0.0]])
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fwm_gym.world.json_values import FieldError, brief

__all__ = ["Pivot", "ResolvedPivot", "check_pivots", "frame_offset", "resolve_pivots", "link_transforms"]

_NO_ANGLE = 1e-6  # px: a body this close to its pivot has no direction


@dataclass(frozen=True)
class Pivot:
    """Where an object is hinged (the JSON of ``ObjectSpec.pivot``).

    Attributes:
        parent: the object that carries the pivot (the cart).
        offset: the pivot's place relative to the parent's centroid, ``(dx, dy)`` as fractions
            of the frame's width and height, image axes (``dy < 0``: above the centroid).
    """

    parent: str
    offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.parent, str):
            raise FieldError("parent", f"expected an object name, got {brief(self.parent)}")
        object.__setattr__(self, "offset", frame_offset(self.offset))


def frame_offset(value: Any) -> tuple[float, float]:
    """``value`` as ``(dx, dy)``, fractions of the frame in ``[-1, 1]`` (a :class:`FieldError`
    at ``offset`` or ``offset[i]``): a pivot's or a heading point's offset."""
    try:
        dx, dy = (float(v) for v in value)
    except (TypeError, ValueError):
        raise FieldError("offset", f"expected [dx, dy], fractions of the frame, got {brief(value)}") from None
    for i, v in enumerate((dx, dy)):
        if not (math.isfinite(v) and -1.0 <= v <= 1.0):
            raise FieldError(f"offset[{i}]", f"expected a fraction of the frame in [-1, 1], got {brief(value[i])}")
    return dx, dy


@dataclass(frozen=True)
class ResolvedPivot:
    """A link by object index, the offset in pixels (see :func:`resolve_pivots`)."""

    child: int
    parent: int
    offset_px: tuple[float, float]
    turns_parent: bool = False  # a heading point: its turn is the parent's own


def check_pivots(objects: Sequence[tuple[str, Pivot | None]]) -> None:
    """:class:`FieldError` at ``objects[i].pivot...`` for a pivot on an unknown object, on the
    object itself, or links that form a cycle. ``objects``: ``(name, pivot)`` in spec order."""
    parents = {name: p.parent for name, p in objects if p is not None}
    names = [name for name, _ in objects]
    for i, (name, pivot) in enumerate(objects):
        if pivot is None:
            continue
        where = f"objects[{i}].pivot.parent"
        if pivot.parent == name:
            raise FieldError(where, f"expected another object than {name!r} itself to carry its pivot")
        if pivot.parent not in names:
            raise FieldError(where, f"unknown object {pivot.parent!r}; objects: {names}")
        seen, at = [name], pivot.parent
        while at in parents:
            if at in seen:
                cycle = " -> ".join([*seen[seen.index(at) :], at])
                raise FieldError(where, f"expected links without a cycle, got {cycle}")
            seen.append(at)
            at = parents[at]


def resolve_pivots(
    objects: Sequence[tuple[str, Pivot | None]], frame_size: tuple[int, int], heading_points: Collection[str] = ()
) -> list[ResolvedPivot]:
    """The checked links of ``(name, pivot)`` objects, parents before children, offsets in px
    of a ``(height, width)`` frame; the objects named in ``heading_points`` turn their parent."""
    check_pivots(objects)
    h, w = frame_size
    index = {name: i for i, (name, _) in enumerate(objects)}
    pending = [(index[name], index[p.parent], (p.offset[0] * w, p.offset[1] * h)) for name, p in objects if p is not None]
    placed: set[int] = set()
    out: list[ResolvedPivot] = []
    children = {c for c, _, _ in pending}
    while pending:  # no cycle (checked), so each pass places at least one link
        ready = [lk for lk in pending if lk[1] not in children or lk[1] in placed]
        ready.sort(key=lambda lk: objects[lk[0]][0] not in heading_points)  # a body's own turn before its children's
        for child, parent, offset in ready:
            out.append(ResolvedPivot(child, parent, offset, objects[child][0] in heading_points))
            placed.add(child)
        pending = [lk for lk in pending if lk[0] not in placed]
    return out


def _angle(dx: float, dy: float) -> float | None:
    return math.atan2(dy, dx) if math.hypot(dx, dy) >= _NO_ANGLE else None


def link_transforms(pivots: Sequence[ResolvedPivot], reference: np.ndarray, xy: np.ndarray) -> list[np.ndarray | None]:
    """Per object the ``2x3`` affine map (reference px -> imagined px) of a hinged body, ``None``
    for an object that is only shifted.

    Args:
        pivots: from :func:`resolve_pivots` (parents first).
        reference: ``(n, 2)`` centroids of the last real frame.
        xy: ``(n, 2)`` imagined centroids.
    """
    ref, new = np.asarray(reference, float).tolist(), np.asarray(xy, float).tolist()  # plain floats: a few links, per step
    turns: dict[int, tuple[float, float]] = {}  # (cos, sin) of each turned object's turn
    out: list[np.ndarray | None] = [None] * len(ref)
    for link in pivots:
        c, p = link.child, link.parent
        px, py = ref[p][0] + link.offset_px[0], ref[p][1] + link.offset_px[1]
        pc, ps = turns.get(p, (1.0, 0.0))  # the pivot is a point fixed on the parent: moved with it
        qx, qy = px - ref[p][0], py - ref[p][1]
        nx, ny = pc * qx - ps * qy + new[p][0], ps * qx + pc * qy + new[p][1]
        before, after = _angle(ref[c][0] - px, ref[c][1] - py), _angle(new[c][0] - nx, new[c][1] - ny)
        turn = after - before if before is not None and after is not None else 0.0
        cos, sin = math.cos(turn), math.sin(turn)
        turns[c] = (cos, sin)
        tx = new[c][0] - (cos * ref[c][0] - sin * ref[c][1])
        ty = new[c][1] - (sin * ref[c][0] + cos * ref[c][1])
        out[c] = np.array([[cos, -sin, tx], [sin, cos, ty]])
        if link.turns_parent:  # a heading point: the body turns about its own centroid
            turns[p] = (cos, sin)
            tx, ty = new[p][0] - (cos * ref[p][0] - sin * ref[p][1]), new[p][1] - (sin * ref[p][0] + cos * ref[p][1])
            out[p] = np.array([[cos, -sin, tx], [sin, cos, ty]])
    return out
