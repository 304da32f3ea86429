"""World-to-pixel drawing with OpenCV: y up in the world, y down in the image, anti-aliased."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["Canvas", "check_options"]


class Canvas:
    """Draws world-unit shapes into an ``(H, W, 3)`` uint8 frame.

    Args:
        size: ``(height, width)`` in pixels.
        world: ``(x_min, x_max, y_min)``: the world's horizontal extent and its lowest visible
            height; the scale is ``width / (x_max - x_min)`` pixels per unit on both axes.
        background: RGB of the empty scene.
    """

    def __init__(self, size: tuple[int, int], world: tuple[float, float, float], background: Sequence[int]):
        self.h, self.w = size
        self.x0, x1, self.y0 = world
        self.scale = self.w / (x1 - self.x0)
        self.background = np.asarray(background, np.uint8)
        self.frame = np.empty((self.h, self.w, 3), np.uint8)

    def clear(self) -> np.ndarray:
        self.frame[:] = self.background
        return self.frame

    def px(self, points) -> np.ndarray:
        """World points ``(n, 2)`` to pixel coordinates (float)."""
        p = np.asarray(points, float).reshape(-1, 2)
        return np.stack([(p[:, 0] - self.x0) * self.scale, self.h - (p[:, 1] - self.y0) * self.scale], axis=1)

    def polygon(self, points, color) -> None:
        pts = np.rint(self.px(points) * 16).astype(np.int32)  # 4 fractional bits: sub-pixel edges
        cv2.fillPoly(self.frame, [pts], tuple(int(c) for c in color), lineType=cv2.LINE_AA, shift=4)

    def circle(self, center, radius: float, color) -> None:
        c = np.rint(self.px(center)[0] * 16).astype(int)
        cv2.circle(self.frame, (int(c[0]), int(c[1])), int(round(radius * self.scale * 16)), tuple(int(x) for x in color), -1, cv2.LINE_AA, 4)

    def line(self, a, b, color, width_px: int = 1) -> None:
        p = np.rint(self.px([a, b]) * 16).astype(int)
        cv2.line(self.frame, tuple(p[0]), tuple(p[1]), tuple(int(c) for c in color), width_px, cv2.LINE_AA, 4)


def check_options(options: dict | None, known: set[str]) -> dict:
    """``options`` as a dict, or a ``ValueError`` naming unknown keys."""
    options = dict(options or {})
    unknown = set(options) - known
    if unknown:
        raise ValueError(f"Unknown reset options {sorted(unknown)}; expected some of {sorted(known)}")
    return options
