"""Does a spec find every moving thing? A check independent of the spec's colours.

:func:`coverage` segments real frames with a spec (the perception an imagined env resets
with: crop, resize, colour segmenter with instances and static objects) and compares the
masks with *blobs* found without any colour model: pixels that differ from the frames'
per-pixel median by more than ``threshold`` (RGB, any channel) and are not the background
colour (a brick knocked out is a change, not an object), cut into connected components of at
least ``min_pixels``; what a 2x2 opening removes (a 1-px sliver of a car entering the frame, a
1-px ring) is left out, as the colour segmenter leaves it out (``open_px``), and counted apart
(``all_found_with_thin``). A blob is *found* when at least half of it lies within one pixel of some
object's extent. A frame is fully found when all its blobs are; the figure reported is the
fraction of such frames, with every object's visible fraction beside it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from fwm_gym.pipeline.perception import Perception
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.spec import WorldSpec

__all__ = ["blobs", "coverage"]


def blobs(frames: np.ndarray, background: Sequence[int], threshold: int = 40, min_pixels: int = 3, thin: bool = False) -> list[list[np.ndarray]]:
    """Each frame's moving blobs (boolean masks), as the module docstring defines them;
    ``thin=False`` leaves out what a 2x2 opening removes (the colour segmenter's ``open_px``)."""
    frames = np.asarray(frames)
    plate = np.median(frames, axis=0)
    bg = np.asarray(background, float)
    out = []
    k = np.ones((2, 2), np.uint8)
    for f in frames:
        changed = (np.abs(f.astype(float) - plate).max(-1) > threshold) & (np.abs(f.astype(float) - bg).max(-1) > threshold)
        if not thin:
            changed = cv2.dilate(cv2.erode(changed.astype(np.uint8), k, anchor=(0, 0)), k, anchor=(1, 1)).astype(bool)
        n, comp, stats, _ = cv2.connectedComponentsWithStats(changed.astype(np.uint8), connectivity=8)
        out.append([comp == c for c in range(1, n) if stats[c, cv2.CC_STAT_AREA] >= min_pixels])
    return out


def coverage(spec: WorldSpec, raw_frames: Sequence[np.ndarray]) -> dict[str, Any]:
    """How often ``spec`` finds every blob of ``raw_frames`` (rendered frames), and per object
    the fraction of frames it is visible in."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    frames = np.asarray([eye.frame(f) for f in raw_frames])
    segs = eye.segment(list(frames))
    k = np.ones((3, 3), np.uint8)
    near = [cv2.dilate(np.asarray(s.extents.any(0), np.uint8), k).astype(bool) for s in segs]
    out: dict[str, Any] = {"frames": len(frames)}
    for key, thin in (("", False), ("_with_thin", True)):
        found_all, n_blobs, missed = [], 0, 0
        for where, frame_blobs in zip(near, blobs(frames, spec.background, thin=thin)):
            miss = sum(1 for b in frame_blobs if where[b].mean() < 0.5)
            n_blobs, missed = n_blobs + len(frame_blobs), missed + miss
            found_all.append(miss == 0)
        out.update({f"all_found{key}": float(np.mean(found_all)), f"blobs{key}": n_blobs, f"missed{key}": missed})
    out["visible"] = {n: float(np.mean([s.masks[i].any() for s in segs])) for i, n in enumerate(spec.object_names)}
    return out
