"""Heading points from pixels: how far a free body has turned, measured on its mask.

A world spec's heading point (:mod:`fwm_gym.world.headings`) sits at a point fixed on a body,
so perception has to say how far the body has turned. :class:`HeadingMeter` does so by
matching shapes. The body's coverage (the colour segmenter's anti-aliased weights, else its
mask) in a *reference* view is rotated about its centroid. The angle at which it best overlaps
the current coverage, centroid on centroid, is the turn:

* a 10-degree grid over the whole circle, then 1 degree about the best, then a parabola
  through the best three (sub-degree);
* the reference view is the first segmentation in which the body is seen **whole**: no pixel
  on the frame's border. With the heading's ``symmetric`` (the lander) it is first turned to
  where it is most nearly mirror-symmetric about the line towards the point, so the body's
  upright pose is the zero however it was turned when first seen whole. Without it, that first
  view's orientation is the zero. A meter keeps its reference across episodes: the body is
  rigid. :meth:`HeadingMeter.set_reference` sets it explicitly;
* a body that is not seen whole (on the border, or covering under :data:`WHOLE` of the
  reference's pixels: partly out of view or hidden) gives no heading point (``None``).
  Perception then fills the point from its body's last measured turn, unturned before any, and
  counts the entry as filled (:func:`~fwm_gym.pipeline.perception.fill_missing`).

How closely the measured turn follows the simulator's angle on the pymunk lander's frames is
measured in ``docs/lab/dream.md``.

Example:
    >>> import cv2
    >>> from fwm_gym.world.spec import load_spec
    >>> spec = load_spec("lunar_lander")
    >>> body = np.zeros((96, 144), np.float32)
    >>> _ = cv2.fillPoly(body, [np.array([[60, 50], [80, 50], [70, 36]])], 1.0)  # a triangle
    >>> meter = HeadingMeter(spec)
    >>> meter.set_reference(0, body)
    >>> turned = cv2.warpAffine(body, cv2.getRotationMatrix2D((70, 45), 30.0, 1.0), (144, 96))
    >>> round(float(np.rad2deg(meter.turn(0, turned))), 0)
    30.0
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fwm_gym.pipeline.latent import weighted_centroid
from fwm_gym.pipeline.segment.base import Segmentation
from fwm_gym.world.headings import heading_point
from fwm_gym.world.spec import WorldSpec

__all__ = ["HeadingMeter", "WHOLE", "with_empty_masks"]

WHOLE = 0.9  # a body covering less of the frame than this share of its reference is not seen whole
_COARSE, _FINE = 10.0, 1.0  # degrees


@dataclass
class _Reference:
    patch: np.ndarray  # (2r+1, 2r+1) float32 coverage, its centroid at the centre
    radius: int
    coverage: float  # the reference's summed coverage


def _coverage(seg: Segmentation, i: int) -> np.ndarray:
    return (seg.weights[i] if seg.weights is not None else seg.masks[i]).astype(np.float32)


def _patch(cov: np.ndarray, center: tuple[float, float], radius: int) -> np.ndarray:
    """``cov`` resampled (bilinear) on a ``2r+1`` square grid centred on ``center``."""
    side = 2 * radius + 1
    shift = np.array([[1, 0, radius - center[0]], [0, 1, radius - center[1]]], np.float32)
    return cv2.warpAffine(cov, shift, (side, side), flags=cv2.INTER_LINEAR)


def _rotated(patch: np.ndarray, radius: int, deg: float) -> np.ndarray:
    rotation = cv2.getRotationMatrix2D((float(radius), float(radius)), float(deg), 1.0)
    return cv2.warpAffine(patch, rotation, patch.shape[::-1], flags=cv2.INTER_LINEAR)


def _parabola(grid: np.ndarray, s: np.ndarray) -> float:
    """The grid's best point moved to the top of the parabola through it and its neighbours."""
    k = int(np.argmax(s))
    best = float(grid[k])
    if 0 < k < len(grid) - 1 and s[k - 1] - 2 * s[k] + s[k + 1] < 0:
        best += 0.5 * float(grid[1] - grid[0]) * (s[k - 1] - s[k + 1]) / (s[k - 1] - 2 * s[k] + s[k + 1])
    return best


def _upright(patch: np.ndarray, radius: int, axis: tuple[float, float]) -> np.ndarray:
    """``patch`` turned (by at most 90 degrees) to where it is most nearly mirror-symmetric
    about the line through its centre along ``axis``."""
    u = np.asarray(axis, float) / np.hypot(*axis)
    reflect = 2 * np.outer(u, u) - np.eye(2)  # the mirror about the axis, through the centre
    mirror = np.hstack([reflect, (np.eye(2) - reflect) @ np.full((2, 1), float(radius))]).astype(np.float32)

    def score(deg: float) -> float:
        turned = _rotated(patch, radius, deg)
        return float((turned * cv2.warpAffine(turned, mirror, patch.shape[::-1], flags=cv2.INTER_LINEAR)).sum())

    grid = np.arange(-90.0, 90.5, _FINE)
    return _rotated(patch, radius, _parabola(grid, np.array([score(d) for d in grid])))


def _on_border(cov: np.ndarray) -> bool:
    return bool(cov[0].any() or cov[-1].any() or cov[:, 0].any() or cov[:, -1].any())


class HeadingMeter:
    """Places a world spec's heading points from segmentations (see the module docstring).

    Args:
        world_spec: the world; its objects with a ``heading`` are the points placed.
    """

    def __init__(self, world_spec: WorldSpec):
        names = world_spec.object_names
        self.links = [
            (i, names.index(o.heading.of), o.heading.offset_px(world_spec.frame_size))
            for i, o in enumerate(world_spec.objects)
            if o.heading is not None
        ]
        self.symmetric = {  # by the body's index: the axis its shape is symmetric about
            names.index(o.heading.of): o.heading.offset_px(world_spec.frame_size)
            for o in world_spec.objects
            if o.heading is not None and o.heading.symmetric
        }
        self.references: dict[int, _Reference] = {}  # by the body's object index

    def __bool__(self) -> bool:
        return bool(self.links)

    def set_reference(self, body: int, coverage: np.ndarray) -> None:
        """Take ``coverage`` (``(H, W)`` weights or mask of object index ``body``) as the body's
        zero orientation."""
        cov = np.asarray(coverage, np.float32)
        center = weighted_centroid(cov)
        if center is None:
            raise ValueError(f"Expected a reference view with the body's pixels, got an empty coverage for object {body}")
        ys, xs = np.nonzero(cov)
        radius = int(np.ceil(np.hypot(xs - center[0], ys - center[1]).max())) + 2
        patch = _patch(cov, center, radius)
        if body in self.symmetric:
            patch = _upright(patch, radius, self.symmetric[body])
        self.references[body] = _Reference(patch, radius, float(cov.sum()))

    def turn(self, body: int, coverage: np.ndarray) -> float:
        """The body's turn in radians (counter-clockwise on screen, in ``(-pi, pi]``) from its
        reference to ``coverage``."""
        ref = self.references[body]
        cov = np.asarray(coverage, np.float32)
        center = weighted_centroid(cov)
        if center is None:
            raise ValueError(f"Expected the body's pixels, got an empty coverage for object {body}")
        now, r = _patch(cov, center, ref.radius), ref.radius

        def score(deg: float) -> float:
            return float((_rotated(ref.patch, r, deg) * now).sum())

        coarse = np.arange(-180.0, 180.0, _COARSE)
        best = coarse[int(np.argmax([score(d) for d in coarse]))]
        fine = best + np.arange(-_COARSE, _COARSE + _FINE / 2, _FINE)
        deg = _parabola(fine, np.array([score(d) for d in fine]))
        return float(np.angle(np.exp(1j * np.deg2rad(deg))))

    def place(self, seg: Segmentation, points: list[tuple[float, float] | None]) -> list[tuple[float, float] | None]:
        """``points`` (the objects' centroids in spec order, heading points ``None``) with each
        heading point placed where its body is seen whole, else left ``None``."""
        out = list(points)
        for i, body, offset in self.links:
            center = points[body]
            if center is None:
                continue
            cov = _coverage(seg, body)
            if _on_border(cov):
                continue
            if body not in self.references:
                self.set_reference(body, cov)
            if float(cov.sum()) < WHOLE * self.references[body].coverage:
                continue
            out[i] = heading_point(center, self.turn(body, cov), offset)
        return out


def with_empty_masks(seg: Segmentation, names: Sequence[str]) -> Segmentation:
    """``seg`` with its objects in ``names``' order, an empty mask for each name it lacks."""
    empty = np.zeros(seg.masks.shape[1:], bool)
    pick = [seg.labels.index(n) if n in seg.labels else -1 for n in names]

    def stack(a: np.ndarray, fill: np.ndarray) -> np.ndarray:
        return np.stack([a[i] if i >= 0 else fill for i in pick])

    weights = None if seg.weights is None else stack(seg.weights, empty.astype(seg.weights.dtype))
    return Segmentation(list(names), stack(seg.masks, empty), stack(seg.extents, empty), weights)
