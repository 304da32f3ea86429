"""Constraints: what the world's geometry keeps fixed, applied to every predictor's answer.

A predictor answers each object's next centroid on its own: nothing in a constant-velocity guess,
an MLP or an LLM knows that the pole is hinged to the cart. Their small errors then add up
along the one direction the real world forbids: the imagined pole *shortens*, its centroid
drifting towards the cart, until :func:`~fwm_gym.world.predicates.pole_angle` reads a lean that the
predicted motion never had, and the imagined pole falls where the real one balances (the
measurements are in the docs' lab pages).

A world spec lists its constraints as data (``"constraints"`` in the JSON), and
:class:`~fwm_gym.pipeline.imagination.Imagination` applies them after the guard to every imagined step,
whichever predictor answered. The only kind so far:

* :class:`RigidLink` (``"kind": "rigid_link"``): the ``body``'s centroid keeps its distance to a
  pivot on the ``anchor`` (the anchor's centroid moved up by ``pivot_dy`` of the frame height,
  as in the ``pole_angle`` predicate). The distance is measured on the last reset frame (the
  one the imagined steps start from, so a frozen answer stays frozen): nothing about the real
  world is assumed but that it is rigid. After each step the body
  is moved along the line from the pivot to its predicted centroid onto that circle, so the
  predicted angle is kept and only the length is corrected. How far it moved is reported per
  step in ``info["constrained_px"]``.

Example:
    >>> link = RigidLink(anchor="cart", body="pole")
    >>> names, reset = ("cart", "pole"), np.array([[[10.0, 50.0], [10.0, 40.0]]])  # 10 px long
    >>> length = link.measure(names, reset, (100, 150))
    >>> xy, moved = link.apply(names, np.array([[12.0, 50.0], [12.0, 45.0]]), length, (100, 150))
    >>> xy.tolist(), round(moved, 3)  # the pole (5 px from the pivot) is put back at 10 px
    ([[12.0, 50.0], [12.0, 40.0]], 5.0)
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["RigidLink", "check_constraint", "measure_all", "apply_all"]


@dataclass(frozen=True)
class RigidLink:
    """The ``body``'s centroid stays at its reset distance from a pivot on the ``anchor``
    (see the module docstring).

    Attributes:
        anchor: the object that carries the pivot (the cart).
        body: the object hinged to it (the pole); both its coordinates must be predicted.
        pivot_dy: the pivot's height above the anchor's centroid, a fraction of the frame height.
        kind: ``"rigid_link"``.
    """

    anchor: str
    body: str
    pivot_dy: float = 0.0
    kind: Literal["rigid_link"] = "rigid_link"

    def _pivot(self, anchor_xy: np.ndarray, frame_size: tuple[int, int]) -> np.ndarray:
        return np.asarray(anchor_xy, float) - np.array([0.0, self.pivot_dy * frame_size[0]])

    def measure(self, names: Sequence[str], xy: np.ndarray, frame_size: tuple[int, int]) -> float:
        """The pivot-to-body distance in the newest row of a ``(T, n, 2)`` track (the last reset
        frame), px."""
        a, b = names.index(self.anchor), names.index(self.body)
        last = np.asarray(xy, float)[-1]
        return float(np.hypot(*(last[b] - self._pivot(last[a], frame_size))))

    def apply(
        self, names: Sequence[str], xy: np.ndarray, length: float, frame_size: tuple[int, int], previous: np.ndarray | None = None
    ) -> tuple[np.ndarray, float]:
        """``(xy', moved)``: the ``(n, 2)`` answer with the body put back at ``length`` from the
        pivot, and how far the body moved (px). A body predicted exactly on the pivot keeps the
        direction it had in ``previous`` (the last latent; straight up without one, or where it
        was on the pivot there too)."""
        a, b = names.index(self.anchor), names.index(self.body)
        out = np.array(xy, float)
        pivot = self._pivot(out[a], frame_size)
        d = out[b] - pivot
        if float(np.hypot(*d)) < 1e-9:  # no direction: the previous one, else straight up
            d = np.zeros(2) if previous is None else np.asarray(previous[b], float) - self._pivot(previous[a], frame_size)
            if float(np.hypot(*d)) < 1e-9:
                d = np.array([0.0, -1.0])
        new = pivot + d * (length / float(np.hypot(*d)))
        moved = float(np.hypot(*(new - out[b])))
        out[b] = new
        return out, moved


def check_constraint(constraint: RigidLink, objects: dict[str, tuple[str, ...]], path: str = "constraints") -> None:
    """``ValueError`` (naming ``path``) if the constraint names an unknown object, links an
    object to itself, or moves a coordinate the spec holds. ``objects``: name -> coords."""
    for role in ("anchor", "body"):
        name = getattr(constraint, role)
        if name not in objects:
            raise ValueError(f"{path}.{role}: unknown object {name!r}; objects: {list(objects)} (change or drop the spec's constraints)")
    if constraint.anchor == constraint.body:
        raise ValueError(f"{path}: expected two different objects, got {constraint.anchor!r} twice")
    if tuple(objects[constraint.body]) != ("x", "y"):
        raise ValueError(
            f"{path}.body: a rigid link moves both coordinates of {constraint.body!r}, whose coords are {list(objects[constraint.body])}"
        )


def measure_all(constraints: Collection[RigidLink], names: Sequence[str], xy: np.ndarray, frame_size: tuple[int, int]) -> list[float]:
    """Every constraint's length on the reset track ``xy`` (its newest row)."""
    return [c.measure(names, xy, frame_size) for c in constraints]


def apply_all(
    constraints: Sequence[RigidLink],
    lengths: Sequence[float],
    names: Sequence[str],
    xy: np.ndarray,
    frame_size: tuple[int, int],
    previous: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, float]]:
    """``xy`` with every constraint applied in order, and each body's displacement (px)."""
    moved: dict[str, float] = {}
    for c, length in zip(constraints, lengths):
        xy, px = c.apply(names, xy, length, frame_size, previous)
        moved[c.body] = moved.get(c.body, 0.0) + px
    return xy, moved
