"""Algorithm 2 (output disassembly): rebuild the next frame by moving each object's pixels.

Three choices the paper leaves open, decided here:

* **Where vacated pixels come from.** A *background plate* is built from the reset frames: each
  pixel takes its value from the latest real frame in which no object covered it (so a track
  line hidden behind the cart in the last frame is restored when the cart moves on), and the
  spec's background colour where no frame ever showed it.
* **What is moved.** Every imagined frame is rebuilt from the last *real* frame with each
  object's *cumulative* displacement ``round(z_pred - z_real)``. Moving the previous imagined
  frame instead (the literal Algorithm 2) would compound rounding and lose for good every
  pixel that once left the frame; the two agree whenever shifts are whole pixels.
* **Bodies that turn.** An object may be given an affine map instead of a shift (a hinged body:
  :func:`fwm_gym.world.links.link_transforms` turns it about its pivot). Its bounding box of pixels,
  colours premultiplied by its extent, is warped with ``cv2.warpAffine``; by default bilinearly,
  so that the extent becomes a coverage that blends the turned edge over the frame beneath
  (nearest neighbour, ``interpolation="nearest"``, keeps it a mask but draws a thin pole with
  one-pixel jogs: on the cart poles' tuning windows its pole IoU was lower, see
  ``docs/lab/rotation.md``). A pixel counts as clipped when its mapped centre, rounded, falls
  outside the frame.

Objects are drawn in the spec's order, later on top; pixels shifted past the border are dropped
and counted.

Example:
    >>> import numpy as np
    >>> ref = np.full((4, 6, 3), 255, np.uint8); ref[1, 1] = 0
    >>> ext = np.zeros((1, 4, 6), bool); ext[0, 1, 1] = True
    >>> r = FrameRebuilder(ref, ext, background_plate([ref], [ext], (255, 255, 255)))
    >>> out, clipped = r.render(np.array([[2, 1]]))
    >>> out[2, 3].tolist(), out[1, 1].tolist(), clipped.tolist()
    ([0, 0, 0], [255, 255, 255], [0])
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["background_plate", "FrameRebuilder"]

_INTERPOLATIONS = {"nearest", "linear"}


def background_plate(frames: Sequence[np.ndarray], extents: Sequence[np.ndarray], background: Sequence[int]) -> np.ndarray:
    """The empty scene: per pixel, the latest frame's value where no object's extent covers it."""
    h, w = frames[0].shape[:2]
    plate = np.empty((h, w, 3), np.uint8)
    plate[:] = np.asarray(background, np.uint8)
    for frame, ext in zip(frames, extents):
        if len(ext):
            free: np.ndarray = ~np.any(ext, axis=0)
            np.copyto(plate, frame, where=free[..., None])
        else:
            plate[:] = frame
    return plate


class FrameRebuilder:
    """Renders imagined frames from the last real frame and per-object pixel offsets.

    Args:
        reference: the last real frame ``(H, W, 3)`` uint8.
        extents: ``(n, H, W)`` bool, the pixels of each object in ``reference`` (drawing order).
        plate: the empty scene, from :func:`background_plate`.
        interpolation: how an object given an affine map is resampled: ``"nearest"`` (colours
            and extent sampled at the nearest source pixel) or ``"linear"`` (bilinear, the
            extent becoming a coverage that blends the object's edge over what lies beneath).
    """

    def __init__(self, reference: np.ndarray, extents: np.ndarray, plate: np.ndarray, interpolation: str = "linear"):
        if interpolation not in _INTERPOLATIONS:
            raise ValueError(f"Expected interpolation in {sorted(_INTERPOLATIONS)}, got {interpolation!r}")
        self.interpolation = interpolation
        if reference.shape != plate.shape or extents.shape[1:] != reference.shape[:2]:
            raise ValueError(f"Expected matching shapes, got reference {reference.shape}, extents {extents.shape}, plate {plate.shape}")
        self.reference = reference
        self.shape = reference.shape[:2]
        self.base = reference.copy()
        covered = extents.any(axis=0)
        self.base[covered] = plate[covered]
        self.pixels = [np.nonzero(e) for e in extents]
        self.colors = [reference[ys, xs] for ys, xs in self.pixels]
        self._patches: dict[int, tuple[int, int, np.ndarray]] = {}

    def render(self, offsets: np.ndarray, transforms: Sequence[np.ndarray | None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The frame with object ``i`` moved by ``offsets[i] = (dx, dy)`` whole pixels, or mapped
        by ``transforms[i]`` where that is a ``2x3`` affine matrix (reference px -> frame px).

        Returns:
            The frame, and per object the number of its pixels that fell outside the frame.
        """
        offsets = np.asarray(offsets)
        n = len(self.pixels)
        if offsets.shape != (n, 2):
            raise ValueError(f"Expected offsets of shape ({n}, 2), got {offsets.shape}")
        if transforms is not None and len(transforms) != n:
            raise ValueError(f"Expected one transform (or None) per object, {n}, got {len(transforms)}")
        out = self.base.copy()
        h, w = self.shape
        clipped = np.zeros(n, np.int64)
        for i, ((ys, xs), color) in enumerate(zip(self.pixels, self.colors)):
            matrix = None if transforms is None else transforms[i]
            if matrix is not None:
                clipped[i] = self._warp_into(out, i, np.asarray(matrix, float))
                continue
            dx, dy = int(offsets[i, 0]), int(offsets[i, 1])
            ny, nx = ys + dy, xs + dx
            inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            out[ny[inside], nx[inside]] = color[inside]
            clipped[i] = len(ys) - int(inside.sum())
        return out, clipped

    def _patch(self, i: int) -> tuple[int, int, np.ndarray]:
        """Object ``i``'s bounding box corner and its pixels there as ``(h, w, 4)`` float32: the
        colours where the extent is (0 elsewhere) and the extent itself (cached)."""
        if i not in self._patches:
            ys, xs = self.pixels[i]
            x0, y0 = int(xs.min()), int(ys.min())
            patch = np.zeros((int(ys.max()) - y0 + 1, int(xs.max()) - x0 + 1, 4), np.float32)
            patch[ys - y0, xs - x0, :3] = self.colors[i]
            patch[ys - y0, xs - x0, 3] = 1.0
            self._patches[i] = (x0, y0, patch)
        return self._patches[i]

    def _warp_into(self, out: np.ndarray, i: int, matrix: np.ndarray) -> int:
        """Draw object ``i`` mapped by the affine ``matrix`` onto ``out``; the pixels clipped.

        Only the object's bounding box is warped, into the box its corners map to."""
        if matrix.shape != (2, 3) or not np.isfinite(matrix).all():
            raise ValueError(f"Expected a finite 2x3 affine matrix for object {i}, got {matrix.tolist()!r}")
        ys, xs = self.pixels[i]
        if len(ys) == 0:
            return 0
        h, w = self.shape
        mx = np.rint(matrix[0, 0] * xs + matrix[0, 1] * ys + matrix[0, 2])
        my = np.rint(matrix[1, 0] * xs + matrix[1, 1] * ys + matrix[1, 2])
        clipped = len(xs) - int(((mx >= 0) & (mx < w) & (my >= 0) & (my < h)).sum())
        x0, y0, patch = self._patch(i)
        ph, pw = patch.shape[:2]
        (a, b, tx), (c, d, ty) = matrix.tolist()
        xs4, ys4 = (x0 - 0.5, x0 + pw - 0.5) * 2, (y0 - 0.5,) * 2 + (y0 + ph - 0.5,) * 2
        cx, cy = [a * x + b * y + tx for x, y in zip(xs4, ys4)], [c * x + d * y + ty for x, y in zip(xs4, ys4)]
        lx, ly = max(math.floor(min(cx)) - 1, 0), max(math.floor(min(cy)) - 1, 0)
        hx, hy = min(math.ceil(max(cx)) + 1, w - 1), min(math.ceil(max(cy)) + 1, h - 1)
        if hx < lx or hy < ly:
            return clipped
        # Patch coordinates -> coordinates in the destination box.
        local = np.array([[a, b, a * x0 + b * y0 + tx - lx], [c, d, c * x0 + d * y0 + ty - ly]])
        flags = cv2.INTER_NEAREST if self.interpolation == "nearest" else cv2.INTER_LINEAR
        moved = cv2.warpAffine(patch, local, (hx - lx + 1, hy - ly + 1), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        region = out[ly : hy + 1, lx : hx + 1]
        # The extent as coverage: colours premultiplied by it, blended over what is there (a
        # nearest sample's coverage is 0 or 1; a colour never exceeds 255 times its coverage).
        region[:] = np.rint(moved[..., :3] + (1.0 - moved[..., 3:]) * region)
        return clipped
