"""The interpretable latent: object centroids, identity across frames, the static-object filter.

The centroid is the mean pixel coordinate of the mask, ``x`` = column and ``y`` = row (the
paper's formula divides by the image size ``LW``; the centre of mass divides by the mask's
area, which is what the paper means). :func:`weighted_centroid` counts anti-aliased edge
pixels by their coverage instead, and :func:`fit_line` estimates velocities over several frames.

Example:
    >>> import numpy as np
    >>> m = np.zeros((5, 8), bool); m[1:3, 4:8] = True
    >>> centroid(m)
    (5.5, 1.5)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fwm_gym.pipeline.segment.base import Segmentation

__all__ = ["centroid", "weighted_centroid", "centroids", "fit_line", "fit_velocity", "match_identities", "static_labels", "LatentTrack"]


def centroid(mask: np.ndarray) -> tuple[float, float] | None:
    """``(x, y)`` mean pixel coordinate of a boolean mask; ``None`` for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return float(xs.mean()), float(ys.mean())


def weighted_centroid(weights: np.ndarray) -> tuple[float, float] | None:
    """``(x, y)`` centre of mass of a per-pixel coverage map; ``None`` when it is all zero.

    Anti-aliased edge pixels count by the fraction of them the object covers, so the centroid
    moves smoothly with the object instead of in jumps of whole pixels entering a mask.
    """
    weights = np.asarray(weights, float)
    total = weights.sum()
    if not total > 0:
        return None
    ys, xs = np.indices(weights.shape)
    return float((xs * weights).sum() / total), float((ys * weights).sum() / total)


def fit_line(history: np.ndarray, window: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares straight line through the last ``window`` frames of a ``(T, ...)`` history.

    Returns:
        The line's value at the last frame and its slope (per frame), each of the shape of one
        frame. With a single frame the slope is zero.
    """
    history = np.asarray(history, float)
    if window is not None and window < 1:
        raise ValueError(f"Expected window >= 1, got {window}")
    h = history[-window:] if window else history
    if len(h) < 2:
        return np.array(h[-1]), np.zeros(h.shape[1:])
    t = np.arange(len(h), dtype=float) - (len(h) - 1) / 2
    mean = h.mean(axis=0)
    slope = np.tensordot(t, h - mean, axes=1) / (t**2).sum()
    return mean + slope * t[-1], slope


def fit_velocity(history: np.ndarray, window: int | None = None) -> np.ndarray:
    """Per-frame velocity: the slope of :func:`fit_line` over the last ``window`` frames.

    Over ``m`` frames the noise of each position is averaged down (the slope's variance is the
    positions' divided by ``sum((t - mean t)^2)``, 5 for ``m = 4``, against 2 for a difference of
    two frames).
    """
    return fit_line(history, window)[1]


def centroids(seg: Segmentation) -> dict[str, tuple[float, float] | None]:
    """Centroid of every labelled object (``None`` where the object is not visible)."""
    return {label: centroid(m) for label, m in zip(seg.labels, seg.masks)}


def _centroid_of_component(mask: np.ndarray) -> tuple[float, float]:
    point = centroid(mask)
    if point is None:
        raise ValueError("Expected a non-empty component mask, got an empty one")
    return point


def match_identities(frames: Sequence[Sequence[tuple[str, np.ndarray, np.ndarray]]], max_distance: float | None = None) -> list[Segmentation]:
    """Give components stable labels across frames.

    ``frames[t]`` lists ``(key, mask, extent)`` components of frame ``t``; a key (a colour, say)
    may hold several objects. Components of frame 0 are labelled ``key_0, key_1, ...`` by
    decreasing area (ties by position); in later frames a component takes the label of the nearest unmatched
    object of the same key seen before (within ``max_distance`` pixels, default: no limit),
    closest pairs first. A component left over gets a new label (an object appeared); a label
    with no component in a frame has an empty mask there (the object disappeared): neither is
    ever renumbered.
    """
    last: dict[str, tuple[str, tuple[float, float]]] = {}  # label -> (key, last centroid)
    counters: dict[str, int] = {}
    per_frame: list[dict[str, tuple[np.ndarray, np.ndarray]]] = []
    shape = None
    for comps in frames:
        assigned: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        # Largest first, ties by position: the result must not depend on the order of `comps`.
        comps = sorted(comps, key=lambda c: (-int(c[1].sum()), centroid(c[1]) or (0.0, 0.0)))
        for key in dict.fromkeys(c[0] for c in comps):
            mine = [c for c in comps if c[0] == key]
            cents = [_centroid_of_component(c[1]) for c in mine]
            known = [lab for lab, (k, _) in last.items() if k == key]
            pairs = sorted(
                (np.hypot(cents[i][0] - last[lab][1][0], cents[i][1] - last[lab][1][1]), i, lab) for i in range(len(mine)) for lab in known
            )
            used_c: set[int] = set()
            used_l: set[str] = set()
            for dist, i, lab in pairs:
                if i in used_c or lab in used_l or (max_distance is not None and dist > max_distance):
                    continue
                used_c.add(i)
                used_l.add(lab)
                assigned[lab] = (mine[i][1], mine[i][2])
            for i, c in enumerate(mine):
                if i not in used_c:
                    n = counters.get(key, 0)
                    counters[key] = n + 1
                    assigned[f"{key}_{n}"] = (c[1], c[2])
        for lab, (mask, _) in assigned.items():
            key = lab.rsplit("_", 1)[0]
            last[lab] = (key, _centroid_of_component(mask))
            shape = mask.shape
        per_frame.append(assigned)
    if shape is None:
        raise ValueError("No object was found in any frame")
    labels = list(last)
    empty = np.zeros(shape, bool)
    out = []
    for assigned in per_frame:
        masks = np.asarray([assigned.get(lab, (empty, empty))[0] for lab in labels], bool)
        extents = np.asarray([assigned.get(lab, (empty, empty))[1] for lab in labels], bool)
        out.append(Segmentation(list(labels), masks, extents))
    return out


def static_labels(history: Sequence[Mapping[str, tuple[float, float] | None]], tolerance: float = 0.25) -> list[str]:
    """Labels whose centroid never moves more than ``tolerance`` pixels over ``history``.

    The paper drops such objects (the background, say) from the prompt: they cost tokens and
    carry no dynamics. With a single frame nothing can be seen to move, so nothing is dropped.
    """
    if len(history) < 2:
        return []
    out = []
    for label in history[0]:
        points = [z[label] for z in history]
        if any(p is None for p in points):
            continue
        arr = np.asarray(points)
        if np.abs(arr - arr[0]).max() <= tolerance:
            out.append(label)
    return out


@dataclass
class LatentTrack:
    """The latent history of one imagined episode: ``(T, n, 2)`` centroids and ``T`` actions.

    ``actions[t]`` is the action applied at step ``t``; the last one is ``None`` until the agent
    acts on the newest frame.
    """

    names: tuple[str, ...]
    xy: np.ndarray
    actions: list[object]

    def as_dicts(self) -> list[dict[str, tuple[float, float]]]:
        return [{n: (float(p[0]), float(p[1])) for n, p in zip(self.names, z)} for z in self.xy]

    def latest(self) -> dict[str, tuple[float, float]]:
        return {n: (float(p[0]), float(p[1])) for n, p in zip(self.names, self.xy[-1])}

    def append(self, z: np.ndarray) -> None:
        self.xy = np.concatenate([self.xy, np.asarray(z, float)[None]], axis=0)
        self.actions.append(None)
