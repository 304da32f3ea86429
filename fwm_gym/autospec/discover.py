"""Finding a world's objects in its frames: background, colours, components, tracks.

From ``(T, H, W, 3)`` frames of a rollout (:mod:`fwm_gym.autospec.rollout`):

1. **Background**: the per-pixel median over the frames (an object that moves is on a pixel in
   fewer than half of them); the spec's background colour is the most common flat colour of it.
2. **Colours**: the flat colours (a pixel whose 3x3 neighbourhood is one colour, so no edge
   blend) that cover at least ``min_pixels`` pixels a frame on average, near ones merged.
3. **Components**: every frame is segmented by colour (:class:`~fwm_gym.pipeline.segment.ColorSegmenter`,
   one palette entry per colour) and split into connected components. A component whose pixels
   have its colour in at least ``static_share`` of the frames is *static* (a wall, the ground).
4. **Tracks**: each colour's other components are linked over frames by least total distance
   (Hungarian), within ``gate`` (a quarter of the frame's larger side). A track of at least
   ``min_frames`` frames whose centroid spans at least ``min_motion`` px, moving in at least
   ``min_moving`` of its steps, at most ``max_jumps`` of them jumps (:attr:`Track.jumps`), is
   a *mover*; one that appears, changes or
   jumps between places but does not move like a body (score digits, a blinking light) is
   *flicker*.

A colour with movers holds as many objects as it most often shows movers at once (two acrobot links, a ball and a paddle of one colour); they are told apart by where
they are (:mod:`fwm_gym.pipeline.segment.instances`), their ``at`` points the centres of a k-means of
the movers' positions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fwm_gym.pipeline.segment.color import ColorSegmenter, ColorSegmenterConfig
from fwm_gym.pipeline.segment.instances import assign

__all__ = ["Component", "Track", "Scene", "background_of", "flat_colors", "components", "track", "discover"]


@dataclass
class Component:
    """One connected component of one colour in one frame (box ``x0, y0, x1, y1``, end exclusive)."""

    t: int
    color: int
    centre: tuple[float, float]
    area: int
    box: tuple[int, int, int, int]
    static: bool


@dataclass
class Track:
    """Components of one colour linked over frames."""

    color: int
    parts: list[Component] = field(default_factory=list)

    @property
    def span(self) -> float:
        """The larger side of the box its centroids span, px."""
        c = np.asarray([p.centre for p in self.parts])
        return float((c.max(0) - c.min(0)).max())

    @property
    def jumps(self) -> float:
        """The fraction of its moving steps that are jumps: to a box that does not overlap the
        last one, off the last step's motion by more than its own size (a track hopping
        between score digits; a ball's steady flight is no jump, however fast)."""
        c = np.asarray([p.centre for p in self.parts])
        if len(c) < 2:
            return 0.0
        d = np.diff(c, axis=0)
        before = np.concatenate([np.zeros((1, 2)), d[:-1]])  # at rest before the first step
        moving = np.abs(d).max(1) > 0.25
        size = np.asarray([max(p.box[2] - p.box[0], p.box[3] - p.box[1]) for p in self.parts[1:]])
        apart = np.asarray([not _overlap(a.box, b.box) for a, b in zip(self.parts[:-1], self.parts[1:])])
        jump = apart & (np.abs(d - before).max(1) > size)
        return float(jump.sum() / max(1, moving.sum()))

    @property
    def moving(self) -> float:
        """The fraction of its frame-to-frame steps in which it moves (more than 0.25 px)."""
        c = np.asarray([p.centre for p in self.parts])
        return float((np.abs(np.diff(c, axis=0)).max(1) > 0.25).mean()) if len(c) > 1 else 0.0

    def axes_span(self) -> tuple[float, float]:
        c = np.asarray([p.centre for p in self.parts])
        d = c.max(0) - c.min(0)
        return float(d[0]), float(d[1])


@dataclass
class Scene:
    """What :func:`discover` found (see the module docstring)."""

    background: tuple[int, int, int]
    plate: np.ndarray
    colors: list[tuple[int, int, int]]
    comps: list[list[Component]]
    tracks: list[Track]
    masks: list[dict[int, np.ndarray]]  # per frame: colour index -> its cleaned mask
    movers: list[Track]
    flicker: list[Track]
    statics: list[Component]


def background_of(frames: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The median plate ``(H, W, 3)`` and its most common flat colour."""
    plate = np.median(frames, axis=0).astype(np.uint8)
    colors = flat_colors(plate[None], min_pixels=1, merge=0.0)
    if not colors:
        raise ValueError("No flat-coloured region in the frames' median: cannot find a background colour")
    return plate, colors[0]


def _flat(frame: np.ndarray) -> np.ndarray:
    # A 2x2 block of one colour (3x3 would miss the small objects of a shrunk render).
    k = np.ones((2, 2), np.uint8)
    spread = cv2.dilate(frame, k).astype(np.int16) - cv2.erode(frame, k)
    return np.asarray(spread.max(axis=2) <= 8)


def flat_colors(frames: np.ndarray, min_pixels: float = 1.0, merge: float = 24.0, limit: int = 24) -> list[tuple[int, int, int]]:
    """Flat colours of ``frames``, most common first: at least ``min_pixels`` per frame on
    average, a colour within ``merge`` (RGB distance) of a more common one dropped."""
    pixels = np.concatenate([f[_flat(f)] for f in frames]) if len(frames) else np.zeros((0, 3), np.uint8)
    if len(pixels) == 0:
        return []
    packed = (pixels[:, 0].astype(np.int32) << 16) | (pixels[:, 1].astype(np.int32) << 8) | pixels[:, 2]
    values, counts = np.unique(packed, return_counts=True)
    order = np.argsort(-counts, kind="stable")
    kept: list[np.ndarray] = []
    for i in order:
        if counts[i] < min_pixels * len(frames) or len(kept) >= limit:
            break
        v = int(values[i])
        c = np.array([v >> 16, (v >> 8) & 255, v & 255], float)
        if all(np.linalg.norm(c - k) >= merge for k in kept) or not kept:
            kept.append(c)
    return [tuple(int(v) for v in c) for c in kept]  # type: ignore[misc]


def components(
    frames: np.ndarray, background: tuple[int, int, int], colors: list[tuple[int, int, int]], static_share: float = 0.9, min_pixels: int = 2
) -> tuple[list[list[Component]], list[dict[int, np.ndarray]]]:
    """Each frame's components of each colour (step 3 of the module docstring) and its masks."""
    seg = ColorSegmenter({f"c{i}": [c] for i, c in enumerate(colors)}, background, ColorSegmenterConfig(soft=False, min_pixels=min_pixels))
    masks = []
    for f in frames:
        s = seg.segment_frame(f)
        masks.append({i: s.masks[i] for i in range(len(colors))})
    share = {i: np.mean([m[i] for m in masks], axis=0) for i in range(len(colors))}
    out: list[list[Component]] = []
    for t, m in enumerate(masks):
        frame_comps = []
        for i, mask in m.items():
            n, comp, stats, cents = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
            for c in range(1, n):
                x, y, w, h, area = (int(v) for v in stats[c])
                here = comp == c
                static = bool(share[i][here].mean() >= static_share)
                if static:  # the box of its lasting pixels (not of a mover touching it)
                    ys, xs = np.nonzero(here & (share[i] >= static_share))
                    if len(xs):
                        x, y, w, h = int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)
                frame_comps.append(Component(t, i, (float(cents[c][0]), float(cents[c][1])), area, (x, y, x + w, y + h), static))
        out.append(frame_comps)
    return out, masks


def track(comps: list[list[Component]], gate: float, min_pixels: int = 2) -> list[Track]:
    """Link each colour's non-static components over frames (step 4 of the module docstring)."""
    tracks: list[Track] = []
    alive: dict[int, list[int]] = {}  # colour -> indices of tracks seen in the previous frame
    for frame_comps in comps:
        now: dict[int, list[int]] = {}
        for color in sorted({c.color for c in frame_comps}):
            mine = [c for c in frame_comps if c.color == color and not c.static and c.area >= min_pixels]
            prev = alive.get(color, [])
            matched: set[int] = set()
            if mine and prev:
                last = np.asarray([tracks[k].parts[-1].centre for k in prev])
                here = np.asarray([c.centre for c in mine])
                cost = np.hypot(last[:, None, 0] - here[None, :, 0], last[:, None, 1] - here[None, :, 1])
                for r, c in zip(*assign(cost)):
                    if cost[r, c] <= gate:
                        tracks[prev[r]].parts.append(mine[c])
                        matched.add(int(c))
                        now.setdefault(color, []).append(prev[r])
            for j, c in enumerate(mine):
                if j not in matched:
                    tracks.append(Track(color, [c]))
                    now.setdefault(color, []).append(len(tracks) - 1)
        alive = now
    return tracks


def discover(
    frames: np.ndarray,
    min_motion: float = 1.5,
    static_share: float = 0.9,
    min_pixels: int = 2,
    min_moving: float = 0.1,
    max_jumps: float = 0.4,
    min_frames: int = 5,
) -> Scene:
    """Background, colours, components and tracks of ``frames`` (the module docstring)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) < 2:
        raise ValueError(f"Expected at least 2 frames of (H, W, 3), got an array of shape {frames.shape}")
    plate, background = background_of(frames)
    colors = [c for c in flat_colors(frames[:: max(1, len(frames) // 60)]) if np.linalg.norm(np.subtract(c, background)) >= 24]
    if not colors:
        raise ValueError(f"The frames show only their background colour {background}: nothing to segment (an empty or one-colour render?)")
    comps, masks = components(frames, background, colors, static_share, min_pixels)
    gate = 0.25 * max(frames.shape[1:3])
    tracks = track(comps, gate, min_pixels)
    movers = [k for k in tracks if len(k.parts) >= min_frames and k.span >= min_motion and k.moving >= min_moving and k.jumps <= max_jumps]
    flicker = [k for k in tracks if k not in movers]
    statics = _static_structures(comps)
    return Scene(background, plate, colors, comps, tracks, masks, movers, flicker, statics)


def _static_structures(comps: list[list[Component]]) -> list[Component]:
    """One component per static structure (colour and box), from the frame that shows most of them."""
    best: dict[tuple[int, tuple[int, int, int, int]], Component] = {}
    for frame_comps in comps:
        for c in frame_comps:
            if c.static:
                key = (c.color, c.box)
                if key not in best:
                    best[key] = c
    # Boxes that overlap for one colour (a wall seen in two shapes) are one structure: the larger.
    out: list[Component] = []
    for c in sorted(best.values(), key=lambda c: -c.area):
        if not any(o.color == c.color and _overlap(o.box, c.box) for o in out):
            out.append(c)
    return out


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def instance_count(scene: Scene, color: int, n_frames: int) -> int:
    """How many objects a moving colour holds: the most common number of its movers at once,
    over the frames that show at least one (ties: the larger)."""
    per_frame = np.zeros(n_frames, int)
    for k in scene.movers:
        if k.color == color:
            for p in k.parts:
                per_frame[p.t] += 1
    shown = per_frame[per_frame > 0]
    if not len(shown):
        return 1
    counts = np.bincount(shown)
    return int(np.flatnonzero(counts == counts.max()).max())


def instance_points(scene: Scene, color: int, n: int) -> list[tuple[float, float]]:
    """``n`` ``at`` points of a colour's objects: k-means centres of its movers' positions,
    ordered top to bottom, then left to right."""
    pts = np.asarray([p.centre for k in scene.movers if k.color == color for p in k.parts], np.float32)
    if n == 1 or len(pts) < n:
        chosen = pts.mean(0, keepdims=True) if n == 1 else pts[:n]
        return [(float(p[0]), float(p[1])) for p in chosen]
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(pts, n, None, (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.1), 5, cv2.KMEANS_PP_CENTERS)
    out = [(float(c[0]), float(c[1])) for c in centres]
    return sorted(out, key=lambda p: (round(p[1]), p[0]))
