"""Training-free segmentation by colour: blend-aware colour assignment + connected components.

Rendered simulator frames draw each object in a flat colour; the only trouble is the
anti-aliased edge, where a pixel is a blend ``b + alpha * (c - b)`` of an object colour ``c``
and the background ``b`` (and, after resizing a frame down, most of a thin object can be such
blends). Nearest-colour quantisation gets these wrong (a grey edge of a black cart is nearer to
a blue axle than to black). Instead every pixel is projected onto the segment from the
background to each object colour; the colour with the smallest residual wins, and ``alpha``
says how much of the pixel is that colour: ``alpha >= core_alpha`` puts it in the object's mask
(used for centroids), a smaller ``alpha`` only in its extent (moved along when a frame is
rebuilt, so that no faint outline is left behind). In palette mode each object also gets its
per-pixel coverage near its mask (a pixel where two objects meet unmixed into both), from which
:class:`~fwm_gym.pipeline.perception.Perception` takes sub-pixel centroids.

Two modes:

* **palette** (the world spec names the objects and their colours): one object per entry; its
  label is the object's name, so identity across frames is by colour.
* **discovery** (no palette): :meth:`ColorSegmenter.fit` finds the flat colours of the first
  frames by k-means over pixels whose neighbourhood is uniform (so edge blends are not mistaken
  for colours); every connected component is an object, and identity across frames is kept by
  :func:`fwm_gym.pipeline.latent.match_identities`.

Example:
    >>> import numpy as np
    >>> frame = np.full((20, 20, 3), 255, np.uint8); frame[5:9, 2:6] = 0
    >>> seg = ColorSegmenter({"box": [(0, 0, 0)]}, background=(255, 255, 255))
    >>> s = seg.segment_sequence([frame])[0]
    >>> s.labels, int(s.masks[0].sum())
    (['box'], 16)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fwm_gym.pipeline.segment.base import Segmentation
from fwm_gym.pipeline.segment.instances import mask_centre, split_instances

__all__ = ["ColorSegmenterConfig", "ColorSegmenter", "check_frame"]


@dataclass(frozen=True)
class ColorSegmenterConfig:
    """Tuning of :class:`ColorSegmenter`.

    Attributes:
        core_alpha: fraction of object colour from which a pixel is in the object's mask.
        edge_alpha: fraction of object colour from which a pixel is in the object's extent.
        max_residual: RGB distance from the background-to-colour segment beyond which a pixel is
            not explained by that colour (it then belongs to no object).
        open_px: a morphological opening of this size removes structures thinner than it from the
            masks (the 1-pixel track line of Gymnasium's cart pole, which has the cart's colour).
            0 or 1 disables it.
        min_pixels: connected components smaller than this are dropped as noise.
        edge_px: the extent reaches at most this many pixels beyond the mask.
        n_colors: discovery mode, the number of k-means colours (background included).
        merge_distance: discovery mode, k-means centres closer than this RGB distance are merged.
        soft: palette mode, also give each object's per-pixel coverage over its extent
            (:attr:`Segmentation.weights`), from which centroids are sub-pixel precise.
        soft_px: the coverage is counted at most this many pixels beyond the mask.
        pair_margin: a pixel is unmixed as a blend of two object colours (and the background)
            only when that explains it better than one colour by this RGB distance (one colour
            fits any pixel a little better with a second one: the uint8 rounding).
    """

    core_alpha: float = 0.5
    edge_alpha: float = 0.1
    max_residual: float = 48.0
    open_px: int = 2
    min_pixels: int = 2
    edge_px: int = 2
    n_colors: int = 8
    merge_distance: float = 24.0
    soft: bool = True
    soft_px: int = 1
    pair_margin: float = 1.0


def check_frame(frame: np.ndarray) -> np.ndarray:
    """Return ``frame`` if it is an ``(H, W, 3)`` uint8 image, else raise ``ValueError``."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"Expected an (H, W, 3) uint8 frame, got {frame.dtype} array of shape {frame.shape}")
    return frame


def _members(index: np.ndarray, colors: np.ndarray, n_colors: int) -> np.ndarray:
    """``np.isin(index, colors)`` for colour indices ``-1 .. n_colors - 1``, by a lookup table."""
    table = np.zeros(n_colors + 1, bool)
    table[np.asarray(colors) + 1] = True
    return table[index + 1]


class ColorSegmenter:
    """Colour segmentation (see the module docstring).

    Args:
        palette: ``object name -> list of RGB colours``; ``None`` selects discovery mode.
        background: RGB of the empty scene; ``None`` (discovery mode only) takes the most common
            flat colour of the fitted frames.
        config: tuning knobs.
        instances: palette mode, ``object name -> (x, y)`` for objects that share their colours
            with others (:mod:`fwm_gym.pipeline.segment.instances`): such objects with the same colours
            are one colour group whose components are split among them.
        statics: palette mode, ``(colours, (x0, y0, x1, y1))`` of static objects: pixels of
            those colours in the box belong to no object.
    """

    def __init__(
        self,
        palette: Mapping[str, Sequence[Sequence[int]]] | None = None,
        background: Sequence[int] | None = None,
        config: ColorSegmenterConfig | None = None,
        instances: Mapping[str, tuple[float, float]] | None = None,
        statics: Sequence[tuple[Sequence[Sequence[int]], tuple[int, int, int, int]]] = (),
    ):
        self.config = config or ColorSegmenterConfig()
        self.background = None if background is None else np.asarray(background, np.float32)
        self._colors: np.ndarray | None = None  # (K, 3) float
        self._owner: list[str] = []  # colour index -> object name (palette) or colour key
        self.discovery = palette is None
        self.instances = dict(instances or {})
        self.groups: dict[str, list[str]] = {}  # colour owner -> the instances sharing its colours
        self.statics = [(np.asarray(c, np.float32).reshape(-1, 3), tuple(int(v) for v in box)) for c, box in statics]
        if palette is not None:
            if self.background is None:
                raise ValueError("Expected a background colour with a palette, got None")
            colors, owner = [], []
            first: dict[tuple, str] = {}  # an instance group's colours -> its owner
            for name, cols in palette.items():
                key = tuple(tuple(int(v) for v in c) for c in cols)
                if name in self.instances and key in first:
                    self.groups[first[key]].append(name)
                    continue
                if name in self.instances:
                    first[key] = name
                    self.groups[name] = [name]
                for c in cols:
                    colors.append(c)
                    owner.append(name)
            self._set_colors(np.asarray(colors, np.float32), owner)
            self.labels = list(palette)

    @classmethod
    def from_spec(cls, spec, config: ColorSegmenterConfig | None = None) -> ColorSegmenter:
        """Palette mode for the objects of a :class:`~fwm_gym.world.spec.WorldSpec` (its instances'
        ``at`` points and its static objects included)."""
        instances = {o.name: o.at for o in spec.objects if getattr(o, "at", None) is not None}
        statics = [(s.colors, s.box) for s in getattr(spec, "static", ())]
        return cls({o.name: o.colors for o in spec.objects if o.colors}, spec.background, config, instances, statics)  # a heading point has none

    def _set_colors(self, colors: np.ndarray, owner: list[str]) -> None:
        assert self.background is not None  # set before any colour (palette) or by fit
        span = colors - self.background[None]
        if colors.size == 0 or np.any((span**2).sum(1) < 1.0):
            raise ValueError(f"Expected object colours distinct from the background {self.background.tolist()}, got {colors.tolist()}")
        self._colors = colors
        self._owner = owner

    def fit(self, frames: Sequence[np.ndarray]) -> ColorSegmenter:
        """Discovery mode: find the flat colours (and the background) of ``frames``."""
        pixels = []
        for frame in frames:
            frame = check_frame(frame)
            # A pixel is "flat" when its 3x3 neighbourhood has one colour: edge blends are not.
            spread = cv2.dilate(frame, np.ones((3, 3), np.uint8)).astype(np.int16) - cv2.erode(frame, np.ones((3, 3), np.uint8))
            flat = spread.max(axis=2) <= 8
            pixels.append(frame[flat])
        data = np.concatenate(pixels).astype(np.float32)
        if len(data) == 0:
            raise ValueError("No flat-coloured pixels in the frames to fit: cannot discover object colours")
        k = min(self.config.n_colors, len(np.unique(data, axis=0)))
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
        cv2.setRNGSeed(0)
        _, assign, centers = cv2.kmeans(data, k, None, criteria, 3, cv2.KMEANS_PP_CENTERS)
        counts = np.bincount(assign.ravel(), minlength=k)
        order = np.argsort(-counts)
        merged: list[tuple[np.ndarray, int]] = []
        for i in order:
            for j, (c, n) in enumerate(merged):
                if np.linalg.norm(centers[i] - c) < self.config.merge_distance:
                    merged[j] = (c, n + counts[i])
                    break
            else:
                merged.append((centers[i], counts[i]))
        if self.background is None:
            self.background = merged[0][0].astype(np.float32)
        rest = [c for c, _ in merged if np.linalg.norm(c - self.background) >= self.config.merge_distance]
        if not rest:
            raise ValueError("Only the background colour was found in the frames: no object to segment")
        self._set_colors(np.asarray(rest, np.float32), [f"c{i}" for i in range(len(rest))])
        return self

    def _off_background(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The indices (in the flattened frame) of the pixels that differ from the background
        (most of a frame is background: only those are unmixed), and ``(P, 3)`` those pixels
        less the background."""
        assert self.background is not None, "segment after fit()"
        pixels = frame.reshape(-1, 3)
        bg = self.background
        if np.array_equal(bg, np.clip(np.rint(bg), 0, 255)):  # a whole-number colour: compared as bytes
            where = np.flatnonzero((pixels != bg.astype(np.uint8)).any(1))
        else:
            where = np.flatnonzero((pixels.astype(np.float32) != bg).any(1))
        return where, pixels[where].astype(np.float32) - bg

    def _assign(self, frame: np.ndarray, off: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel: colour index (-1: none), its alpha, and whether it is core (``off``: the
        frame's :meth:`_off_background`, when already computed)."""
        cfg = self.config
        assert self.background is not None and self._colors is not None, "segment after fit()"
        pixels = frame.shape[0] * frame.shape[1]
        if cfg.edge_alpha > 0:
            # A pixel of the background's own colour has alpha 0 for every colour, below
            # edge_alpha: no colour, alpha 0, not core.
            where, d = off if off is not None else self._off_background(frame)
        else:
            where, d = np.arange(pixels), frame.reshape(-1, 3).astype(np.float32) - self.background
        span = self._colors - self.background[None]  # (K, 3)
        alpha = np.clip(d @ span.T / (span**2).sum(1), 0.0, 1.0)  # (P, K)
        resid = np.sqrt(((d[:, None, :] - alpha[..., None] * span[None]) ** 2).sum(-1))
        resid[alpha < cfg.edge_alpha] = np.inf
        best = resid.argmin(axis=1)
        rows = np.arange(len(d))
        index = np.full(pixels, -1, np.int64)
        index[where] = np.where(resid[rows, best] < cfg.max_residual, best, -1)
        best_alpha = np.zeros(pixels, np.float32)
        best_alpha[where] = alpha[rows, best]
        index, best_alpha = index.reshape(frame.shape[:2]), best_alpha.reshape(frame.shape[:2])
        index[self._static_pixels(frame)] = -1
        return index, best_alpha, best_alpha >= cfg.core_alpha

    def _static_pixels(self, frame: np.ndarray) -> np.ndarray:
        """``(H, W)`` bool: the pixels of static objects (their colours, or blends of them with
        the background, inside their boxes)."""
        out = np.zeros(frame.shape[:2], bool)
        assert self.background is not None
        for colors, (x0, y0, x1, y1) in self.statics:
            d = frame[y0:y1, x0:x1].astype(np.float32) - self.background
            span = colors - self.background[None]
            alpha = np.clip(np.einsum("hwc,kc->khw", d, span) / np.maximum((span**2).sum(1), 1.0)[:, None, None], 0.0, 1.0)
            resid = np.linalg.norm(d[None] - alpha[..., None] * span[:, None, None, :], axis=-1)
            out[y0:y1, x0:x1] = ((resid < self.config.max_residual) & (alpha >= self.config.edge_alpha)).any(0)
        return out

    def _coverage(self, frame: np.ndarray, off: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """``(K, H, W)``: the fraction of each pixel covered by each colour.

        Each pixel is unmixed as the background plus one colour, or plus two (where two objects
        meet, say a pole drawn over a cart), whichever explains it best; a pixel that neither
        explains within ``max_residual`` is covered by nothing. Only pixels off the background
        can be covered (``off``: the frame's :meth:`_off_background`, when already computed).
        """
        cfg = self.config
        assert self.background is not None and self._colors is not None, "segment after fit()"
        where, d = off if off is not None else self._off_background(frame)
        span = self._colors - self.background[None]  # (K, 3)
        k = len(span)
        single = np.clip(d @ span.T / (span**2).sum(1), 0.0, 1.0)  # (P, K)
        resid = np.sqrt(((d[:, None, :] - single[..., None] * span[None]) ** 2).sum(-1))
        best = resid.argmin(1)
        cover = np.zeros_like(single)
        rows = np.arange(len(d))
        cover[rows, best] = single[rows, best]
        best_resid = resid[rows, best]
        for i in range(k):
            for j in range(i + 1, k):
                a = np.stack([span[i], span[j]], 1)  # (3, 2)
                gram = a.T @ a
                if abs(np.linalg.det(gram)) < 1e-6 * float(np.abs(gram).max()) ** 2:
                    continue  # collinear colours: one explains what the pair does
                ab = np.clip(d @ a @ np.linalg.inv(gram), 0.0, 1.0)  # gram is symmetric
                total = ab.sum(1, keepdims=True)
                ab = np.where(total > 1.0, ab / np.maximum(total, 1e-9), ab)
                r = np.linalg.norm(d - ab @ a.T, axis=1)
                better = r < best_resid - cfg.pair_margin
                cover[better] = 0.0
                cover[better, i], cover[better, j] = ab[better, 0], ab[better, 1]
                best_resid = np.where(better, r, best_resid)
        cover[best_resid >= cfg.max_residual] = 0.0
        out = np.zeros((frame.shape[0] * frame.shape[1], k), np.float32)
        out[where] = cover
        return out.T.reshape(k, *frame.shape[:2])

    def _clean(self, mask: np.ndarray) -> np.ndarray:
        cfg = self.config
        m: np.ndarray = mask.astype(np.uint8)
        if cfg.open_px > 1:
            # An opening by hand: cv2.morphologyEx anchors an even kernel at its centre for both
            # passes, which shifts the result by a pixel; the dilation must use the reflection.
            k, a = np.ones((cfg.open_px, cfg.open_px), np.uint8), cfg.open_px - 1
            m = cv2.dilate(cv2.erode(m, k, anchor=(0, 0)), k, anchor=(a, a))
        n, comp, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
        keep = np.zeros(n, bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= cfg.min_pixels
        return keep[np.asarray(comp)]

    def _extent(self, core: np.ndarray, member: np.ndarray) -> np.ndarray:
        k = 2 * self.config.edge_px + 1
        near = cv2.dilate(core.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
        return core | (member & near)

    def segment_frame(self, frame: np.ndarray, priors: Mapping[str, tuple[float, float]] | None = None) -> Segmentation:
        """Palette mode: one mask per palette object (empty when the object is not visible).

        Args:
            priors: where each same-colour instance was last seen (default: its ``at`` point).
        """
        if self.discovery:
            raise RuntimeError("Discovery mode segments sequences (identity needs tracking): use segment_sequence")
        frame = check_frame(frame)
        cfg = self.config
        off = self._off_background(frame)
        index, _, core = self._assign(frame, off)
        owner = np.asarray(self._owner)
        cover = self._coverage(frame, off) if cfg.soft else None
        if cover is not None and self.statics:
            cover[:, self._static_pixels(frame)] = 0.0
        found: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # name -> (mask, colour indices)
        for name in self.labels:
            if name in found or name not in self._owner:
                continue  # an instance placed with its group, below
            mine = np.flatnonzero(owner == name)
            mask = self._clean(_members(index, mine, len(owner)) & core)
            if name in self.groups:
                where = {n: (priors or {}).get(n, self.instances[n]) for n in self.groups[name]}
                for n, part in split_instances(mask, where, float(cfg.edge_px)).items():
                    found[n] = (part, mine)
            else:
                found[name] = (mask, mine)
        masks, extents, weights = [], [], []
        for name in self.labels:
            mask, mine = found[name]
            member = _members(index, mine, len(owner))
            masks.append(mask)
            extents.append(self._extent(mask, member))
            if cover is not None:
                # Only near the object's own pixels: elsewhere its colour is other structures
                # (the track line) or noise.
                near = cv2.dilate(mask.astype(np.uint8), np.ones((2 * cfg.soft_px + 1,) * 2, np.uint8)).astype(bool)
                weights.append(np.where(near, cover[mine].sum(0), 0.0))
        soft = np.asarray(weights, np.float32) if cover is not None else None
        return Segmentation(list(self.labels), np.asarray(masks, bool), np.asarray(extents, bool), soft)

    def _components(self, frame: np.ndarray) -> list[tuple[str, np.ndarray, np.ndarray]]:
        index, _, core = self._assign(frame)
        out = []
        for k, key in enumerate(self._owner):
            member = index == k
            clean = self._clean(member & core).astype(np.uint8)
            n, comp = cv2.connectedComponents(clean, connectivity=8)
            for c in range(1, n):
                mask = comp == c
                out.append((key, mask, self._extent(mask, member)))
        return out

    @property
    def frame_by_frame(self) -> bool:
        """Whether a frame's segmentation is the same alone as in any sequence (palette mode
        without same-colour instances, whose identities follow the sequence)."""
        return not self.discovery and not self.groups

    def segment_sequence(self, frames: Sequence[np.ndarray]) -> list[Segmentation]:
        if not self.discovery:
            if not self.groups:
                return [self.segment_frame(f) for f in frames]
            # Same-colour instances keep their identity: each frame's prior is the last centroid.
            priors: dict[str, tuple[float, float]] = {}
            out = []
            for f in frames:
                seg = self.segment_frame(f, priors)
                for name, mask in zip(seg.labels, seg.masks):
                    point = mask_centre(mask)
                    if point is not None and name in self.instances:
                        priors[name] = point
                out.append(seg)
            return out
        from fwm_gym.pipeline.latent import match_identities

        frames = [check_frame(f) for f in frames]
        if self._colors is None:
            self.fit(frames)
        return match_identities([self._components(f) for f in frames])
