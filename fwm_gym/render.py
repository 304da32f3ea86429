"""Algorithm 2 (output disassembly): rebuild the next frame by moving each object's pixels.

Two choices the paper leaves open, decided here:

* **Where vacated pixels come from.** A *background plate* is built from the reset frames: each
  pixel takes its value from the latest real frame in which no object covered it (so a track
  line hidden behind the cart in the last frame is restored when the cart moves on), and the
  spec's background colour where no frame ever showed it.
* **What is moved.** Every imagined frame is rebuilt from the last *real* frame with each
  object's *cumulative* displacement ``round(z_pred - z_real)``. Moving the previous imagined
  frame instead (the literal Algorithm 2) would compound rounding and lose for good every
  pixel that once left the frame; the two agree whenever shifts are whole pixels.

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

from collections.abc import Sequence

import numpy as np

__all__ = ["background_plate", "FrameRebuilder"]


def background_plate(frames: Sequence[np.ndarray], extents: Sequence[np.ndarray], background: Sequence[int]) -> np.ndarray:
    """The empty scene: per pixel, the latest frame's value where no object's extent covers it."""
    h, w = frames[0].shape[:2]
    plate = np.empty((h, w, 3), np.uint8)
    plate[:] = np.asarray(background, np.uint8)
    for frame, ext in zip(frames, extents):
        free = ~ext.any(axis=0) if len(ext) else np.ones((h, w), bool)
        plate[free] = frame[free]
    return plate


class FrameRebuilder:
    """Renders imagined frames from the last real frame and per-object pixel offsets.

    Args:
        reference: the last real frame ``(H, W, 3)`` uint8.
        extents: ``(n, H, W)`` bool, the pixels of each object in ``reference`` (drawing order).
        plate: the empty scene, from :func:`background_plate`.
    """

    def __init__(self, reference: np.ndarray, extents: np.ndarray, plate: np.ndarray):
        if reference.shape != plate.shape or extents.shape[1:] != reference.shape[:2]:
            raise ValueError(f"Expected matching shapes, got reference {reference.shape}, extents {extents.shape}, plate {plate.shape}")
        self.reference = reference
        self.shape = reference.shape[:2]
        self.base = reference.copy()
        covered = extents.any(axis=0)
        self.base[covered] = plate[covered]
        self.pixels = [np.nonzero(e) for e in extents]
        self.colors = [reference[ys, xs] for ys, xs in self.pixels]

    def render(self, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The frame with object ``i`` moved by ``offsets[i] = (dx, dy)`` whole pixels.

        Returns:
            The frame, and per object the number of its pixels that fell outside the frame.
        """
        offsets = np.asarray(offsets)
        if offsets.shape != (len(self.pixels), 2):
            raise ValueError(f"Expected offsets of shape ({len(self.pixels)}, 2), got {offsets.shape}")
        out = self.base.copy()
        h, w = self.shape
        clipped = np.zeros(len(self.pixels), np.int64)
        for i, ((ys, xs), color) in enumerate(zip(self.pixels, self.colors)):
            dx, dy = int(offsets[i, 0]), int(offsets[i, 1])
            ny, nx = ys + dy, xs + dx
            inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            out[ny[inside], nx[inside]] = color[inside]
            clipped[i] = len(ys) - int(inside.sum())
        return out, clipped
