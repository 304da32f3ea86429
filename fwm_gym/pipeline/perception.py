"""Perception: real frames in, named object masks and centroid latents out.

This is the paper's encoder side, with no Gymnasium adapter logic in it:

* :func:`gather` runs a real env for ``m`` frames (after an optional burn-in, waiting until
  every object is in view, retrying from a fresh reset when the episode ends early). It is the
  one warm-up loop of the package: the wrapper, the dataset collector and the evaluation use it.
* :class:`Perception` converts and resizes frames to the world spec's size, segments them
  (:mod:`fwm_gym.pipeline.segment`), gives the spec's names to masks of a segmenter that labels by
  itself (SAM), and turns masks into the ``(T, n, 2)`` centroid latent: weighted by each
  pixel's coverage where the segmenter gives it (the colour segmenter does), which makes the
  centroids sub-pixel precise, else the mean pixel of each mask.
  :func:`sequence_latents` is that latent for any sequence's frames (a dataset's), and
  :func:`fill_missing` the one rule for an object missing from some frames (counted).

Example:
    >>> import gymnasium as gym
    >>> from fwm_gym.pipeline.segment import ColorSegmenter
    >>> from fwm_gym.world.spec import load_spec
    >>> spec = load_spec("cartpole")
    >>> eye = Perception(spec, ColorSegmenter.from_spec(spec))
    >>> env = gym.make("CartPole-v1", render_mode="rgb_array")
    >>> got = gather(env, 3, lambda frame: 1, seed=0, frame_of=lambda obs: eye.frame(env.render()))
    >>> len(got.frames), got.actions, got.frames[0].shape
    (3, [1, 1], (100, 150, 3))
    >>> xy, backfilled = eye.latents(eye.segment(got.frames))
    >>> xy.shape, backfilled
    ((3, 2, 2), 0)
    >>> z = np.array([[[np.nan, np.nan]], [[1.0, 2.0]], [[np.nan, np.nan]], [[3.0, 4.0]]])
    >>> filled, n = fill_missing(z)
    >>> filled[:, 0].tolist(), n
    ([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [3.0, 4.0]], 2)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

from fwm_gym.pipeline.heading import HeadingMeter, with_empty_masks
from fwm_gym.pipeline.latent import centroid, weighted_centroid
from fwm_gym.pipeline.reset_options import RESET_OPTIONS, frames_from_options
from fwm_gym.pipeline.segment import ColorSegmenter, Segmentation, Segmenter
from fwm_gym.world.regions import apply_crop
from fwm_gym.world.spec import WorldSpec

__all__ = [
    "EpisodeTooShortError",
    "Gathered",
    "gather",
    "Perception",
    "NeverSeenError",
    "fill_missing",
    "sequence_latents",
    "to_rgb_frame",
    "is_image_space",
    "frames_from_options",
    "RESET_OPTIONS",
]


def to_rgb_frame(frame: Any) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 copy of a rendered frame, or a ``ValueError`` saying what it is.

    Accepted and converted: grayscale ``(H, W)`` or ``(H, W, 1)`` (channel repeated), RGBA
    (alpha dropped), float frames with values in ``[0, 1]`` (scaled by 255) or ``[0, 255]``
    (rounded). Refused: anything else, and frames with NaN or values outside those ranges.
    """
    if frame is None:
        raise ValueError("Expected a rendered frame, got None (does the env render with render_mode='rgb_array'?)")
    arr = np.asarray(frame)
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or min(arr.shape[:2]) < 1:
        raise ValueError(f"Expected an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) frame, got shape {arr.shape}")
    arr = arr[..., :3]
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise ValueError("Expected a frame of finite values, got NaN or infinity")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"Expected float frame values in [0, 1] or [0, 255], got [{lo}, {hi}]")
        scale = 255.0 if hi <= 1.0 else 1.0
        return np.rint(arr * scale).astype(np.uint8)
    if np.issubdtype(arr.dtype, np.integer):
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise ValueError(f"Expected integer frame values in [0, 255], got [{lo}, {hi}]")
        return arr.astype(np.uint8)
    raise ValueError(f"Expected a numeric frame, got dtype {arr.dtype}")


def is_image_space(space: gym.Space) -> bool:
    """Whether observations of ``space`` are images (then they are the frames)."""
    return isinstance(space, gym.spaces.Box) and space.dtype == np.uint8 and len(space.shape) in (2, 3)


@dataclass
class Gathered:
    """What :func:`gather` saw of the real env.

    Attributes:
        frames: the ``m`` frames (as returned by ``frame_of``), oldest first.
        actions: the ``m - 1`` actions between them.
        obs: the real env's last observation.
        infos: the real env's ``info`` of each frame.
        waited: extra steps taken (the window sliding) until every object was in view.
        tries: resets it took (1 when the first episode lasted).
    """

    frames: list[Any]
    actions: list[Any]
    obs: Any
    infos: list[dict[str, Any]] = field(default_factory=list)
    waited: int = 0
    tries: int = 1


class EpisodeTooShortError(RuntimeError, ValueError):
    """The real env's episodes end before the reset frames are gathered: a ``RuntimeError`` (a
    start that can be tried again) and a ``ValueError`` (the history asked for is too long for
    the env: one line on the command line)."""


def gather(
    env: gym.Env,
    m: int,
    policy: Callable[[Any], Any],
    *,
    seed: int | None = None,
    burn_in: int = 0,
    in_view: Callable[[Any], bool] | None = None,
    max_wait: int = 0,
    max_tries: int = 10,
    frame_of: Callable[[Any], Any] | None = None,
) -> Gathered:
    """Run ``env`` for ``m`` frames under ``policy(frame) -> action``.

    Each try resets ``env`` (with ``seed`` on the first try; later tries continue the env's own
    random stream, so the result still depends on ``seed`` alone), takes ``burn_in`` steps,
    then records ``m`` frames. While ``in_view(last frame)`` is false, it steps on, the window
    sliding, at most ``max_wait`` extra steps. A try whose episode ends before that is over is
    dropped; after ``max_tries`` such tries it raises :class:`EpisodeTooShortError`.

    Args:
        frame_of: the frame of an observation (default: the observation itself).
    """
    if m < 1 or max_tries < 1:
        raise ValueError(f"Expected m >= 1 and max_tries >= 1, got {m}, {max_tries}")
    frame_of = frame_of or (lambda obs: obs)
    for attempt in range(max_tries):
        obs, info = env.reset(seed=seed if attempt == 0 else None)
        frame, ended = frame_of(obs), False
        for _ in range(burn_in):
            obs, _, terminated, truncated, info = env.step(policy(frame))
            frame, ended = frame_of(obs), terminated or truncated
            if ended:
                break
        if ended:
            continue
        frames, infos, waited = [frame], [info], 0
        actions: list[Any] = []
        while not ended:
            if len(frames) == m and (in_view is None or waited >= max_wait or in_view(frames[-1])):
                return Gathered(frames, actions, obs, infos, waited, attempt + 1)
            action = policy(frames[-1])
            obs, _, terminated, truncated, info = env.step(action)
            frames.append(frame_of(obs))
            actions.append(action)
            infos.append(info)
            ended = terminated or truncated
            if len(frames) > m:  # still waiting for the objects to come into view
                frames, actions, infos, waited = frames[1:], actions[1:], infos[1:], waited + 1
    raise EpisodeTooShortError(f"The real env ended within {burn_in + m} steps (plus up to {max_wait} waiting) in {max_tries} tries; lower history m")


class Perception:
    """Frames -> named segmentations -> centroid latents, for one world spec.

    Args:
        world_spec: the world (frame size, object names and colours).
        segmenter: the segmentation model Omega.
    """

    def __init__(self, world_spec: WorldSpec, segmenter: Segmenter):
        self.world_spec = world_spec
        self.segmenter = segmenter
        self.headings = HeadingMeter(world_spec)  # the spec's heading points, placed from their bodies' pixels
        # The frame in_view() last segmented and its segmentation: a reset's last frame, which
        # segment() then need not segment again where the segmenter segments frame by frame.
        self._viewed: tuple[np.ndarray, Segmentation] | None = None

    def frame(self, raw: Any) -> np.ndarray:
        """A rendered frame converted to RGB uint8, cut to the spec's ``crop`` and resized to
        its ``frame_size``; a frame already of ``frame_size`` is taken as it is (cut before)."""
        frame = to_rgb_frame(raw)
        h, w = self.world_spec.frame_size
        if frame.shape[:2] == (h, w):
            return frame
        frame = apply_crop(frame, self.world_spec.crop)
        if frame.shape[:2] == (h, w):
            return np.ascontiguousarray(frame)
        return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)

    @staticmethod
    def check_pixels(env: gym.Env) -> None:
        """Refuse an env that gives no frames: neither image observations nor ``rgb_array`` renders."""
        if not is_image_space(env.observation_space) and env.render_mode != "rgb_array":
            raise ValueError(
                f"FoundationWorldEnv needs pixel frames: the wrapped env's observations are {env.observation_space} "
                f"and its render_mode is {env.render_mode!r}; make it with render_mode='rgb_array'"
            )

    def real_frame(self, env: gym.Env, obs: Any) -> np.ndarray:
        """The frame of ``env`` after it returned ``obs``: the observation itself when it is an
        image, else ``env.render()``."""
        raw = obs if is_image_space(env.observation_space) else env.render()
        if raw is None or not hasattr(raw, "shape"):
            raise ValueError(f"Expected the wrapped env to give an image frame, got {type(raw).__name__}: {raw!r:.80}")
        return self.frame(raw)

    def reset_frames(
        self, env: gym.Env, m: int, policy: Callable[[Any], Any], seed: int | None, options: dict[str, Any] | None, max_wait: int
    ) -> tuple[list[np.ndarray], list[Any], dict[str, Any]]:
        """The frames, actions and ``info`` of an imagined env's reset: handed in through
        ``options`` (:func:`frames_from_options`), or :func:`gather`-ed from ``env`` under
        ``policy``, waiting up to ``max_wait`` steps for every object to come into view."""
        self._viewed = None  # only this gather's in_view may spare segment() a frame
        if options:
            frames, actions = frames_from_options(options, env.action_space, self.frame, m)
            return frames, actions, {"reset_waited": 0}
        got = gather(env, m, policy, seed=seed, in_view=self.in_view, max_wait=max_wait, frame_of=lambda obs: self.real_frame(env, obs))
        info: dict[str, Any] = {"reset_waited": got.waited}
        if not is_image_space(env.observation_space):
            info["real_state"] = np.asarray(got.obs)
        return got.frames, got.actions, info

    def segment(self, frames: Sequence[np.ndarray]) -> list[Segmentation]:
        """One segmentation per frame, with the spec's object names as labels (a heading point's
        mask is empty: it has no pixels). A segmenter that labels objects with the spec's names
        and whose ``frame_by_frame`` is true segments a frame alone as in any sequence: the last
        frame :meth:`in_view` segmented (the same array) is not segmented again."""
        viewed, self._viewed = self._viewed, None
        if viewed is not None and len(frames) > 1 and frames[-1] is viewed[0] and self._frame_by_frame():
            return [*self.segment(frames[:-1]), viewed[1]]
        segs = self._name_objects(self.segmenter.segment_sequence(frames), frames)
        if not self.headings:
            return segs
        return [with_empty_masks(s, self.world_spec.object_names) for s in segs]

    def _frame_by_frame(self) -> bool:
        """Whether the segmenter segments each frame alone and labels with the spec's names."""
        names = {o.name for o in self.world_spec.objects if o.heading is None}
        return bool(getattr(self.segmenter, "frame_by_frame", False)) and names <= set(getattr(self.segmenter, "labels", ()))

    def in_view(self, frame: np.ndarray) -> bool:
        """Whether every object of the spec is visible in ``frame`` (a heading point has no pixels)."""
        heads = self.world_spec.heading_points
        seg = self.segment([frame])[0]
        self._viewed = (frame, seg)
        points = self.points(seg, headings=False)
        return all(p is not None for n, p in zip(self.world_spec.object_names, points) if n not in heads)

    def _name_objects(self, segs: list[Segmentation], frames: Sequence[np.ndarray]) -> list[Segmentation]:
        """Name the masks of a segmenter that labels by itself: each spec object takes the mask
        of the first frame whose mean colour is nearest one of its colours, nearest pairs first."""
        names = [o.name for o in self.world_spec.objects if o.heading is None]
        if all(set(names) <= set(s.labels) for s in segs):
            return segs
        first = segs[0]
        colors = [frames[0][m].mean(axis=0) if m.any() else np.full(3, np.inf) for m in first.masks]
        pairs = sorted(
            (min(np.linalg.norm(colors[i] - np.asarray(c, float)) for c in self.world_spec.object(n).colors), i, n)
            for i in range(len(first.labels))
            for n in names
        )
        chosen: dict[str, str] = {}
        for _, i, n in pairs:
            if n not in chosen and first.labels[i] not in chosen.values():
                chosen[n] = first.labels[i]
        missing = [n for n in names if n not in chosen]
        if missing:
            raise ValueError(f"Segmentation found {len(first.labels)} objects, none left for {missing}")
        out = []
        for s in segs:
            idx = [s.labels.index(chosen[n]) for n in names]
            out.append(s.select(names, idx))
        return out

    def points(self, seg: Segmentation, headings: bool = True) -> list[tuple[float, float] | None]:
        """The centroid of each spec object in one segmentation (``None``: not visible): from
        its coverage weights where the segmenter gives them, else from its mask; a heading
        point from its body's turn (:class:`~fwm_gym.pipeline.heading.HeadingMeter`), or
        ``None`` without ``headings`` (the turn is not measured)."""
        out = []
        for n in self.world_spec.object_names:
            i = seg.labels.index(n)
            out.append(centroid(seg.masks[i]) if seg.weights is None else weighted_centroid(seg.weights[i]))
        return self.headings.place(seg, out) if self.headings and headings else out

    def latents(self, segs: Sequence[Segmentation], frames: Sequence[np.ndarray] | None = None, last_in_view: bool = True) -> tuple[np.ndarray, int]:
        """``(T, n, 2)`` centroids of the spec's objects, missing ones filled by
        :func:`fill_missing`, and how many entries were filled.

        With ``last_in_view`` (a reset: the imagined steps start from the last frame) every
        object must be visible in the last frame. With the ``frames`` the error says why an
        object may be missing (a grayscale frame, a frame of one colour).
        """
        points = [self.points(s) for s in segs]
        names = self.world_spec.object_names
        heads = self.world_spec.heading_points  # filled from their bodies' turns
        missing = [n for n, p in zip(names, points[-1]) if p is None and n not in heads]
        if missing and last_in_view:
            seen = [n for n, p in zip(names, points[-1]) if p is not None]
            why = self._why_missing(frames[-1], missing) if frames else ""
            raise ValueError(f"Segmentation found no {missing} in the last reset frame (objects found: {seen}){why}")
        xy = np.array([[(np.nan, np.nan) if p is None else p for p in row] for row in points], float)
        return fill_missing(xy, names, self.headings.links)

    def _why_missing(self, frame: np.ndarray, missing: Sequence[str]) -> str:
        """A hint at why ``missing`` objects were not found in ``frame`` (or ``""``)."""
        frame = np.asarray(frame)
        if frame.ndim != 3 or frame.shape[2] != 3 or not frame.size:
            return ""
        pixels = frame.reshape(-1, 3)
        if (pixels == pixels[0]).all():
            return f": the frame is one colour everywhere {tuple(int(v) for v in pixels[0])}, nothing is drawn in it"
        if (pixels[:, 0] == pixels[:, 1]).all() and (pixels[:, 1] == pixels[:, 2]).all():
            coloured = [n for n in missing if any(len(set(c)) > 1 for c in self.world_spec.object(n).colors)]
            if coloured:
                return (
                    ": the frame is grayscale (R = G = B everywhere: a gray render, or a 1-channel observation made RGB), while "
                    f"{coloured} are found by their colours {[self.world_spec.object(n).colors for n in coloured]}; "
                    "hand in colour frames, or use a spec whose colours are the objects' gray levels"
                )
        return ""


class NeverSeenError(ValueError):
    """An object of the spec is found in no frame of a sequence: it has no latent to fill from."""


def fill_missing(
    xy: np.ndarray, names: Sequence[str] | None = None, headings: Sequence[tuple[int, int, tuple[float, float]]] = ()
) -> tuple[np.ndarray, int]:
    """``(T, n, 2)`` centroids with NaN where an object was not found, filled, and how many
    ``(frame, object)`` entries were filled: before an object is first seen it takes its first
    seen position, after that it keeps its last seen one. An object never seen (named with
    ``names``) is a :class:`NeverSeenError`.

    ``headings`` (``(point, body, offset px)`` triples, the ``links`` of
    :class:`~fwm_gym.pipeline.heading.HeadingMeter`) are filled by their turn instead: a heading
    point keeps its place *relative to its body* (its last measured turn), and one never
    measured sits at its body's centroid plus ``offset`` (unturned)."""
    z = np.array(xy, float)
    filled = 0
    for i, body, offset in headings:
        z[:, i] -= z[:, body]
        if not np.isfinite(z[:, i]).all(axis=1).any():
            z[:, i], filled = offset, filled + len(z)
    seen = np.isfinite(z).all(axis=2)  # (T, n)
    never = [names[int(j)] if names is not None else int(j) for j in np.flatnonzero(~seen.any(axis=0))]
    if never:
        raise NeverSeenError(f"Objects {never} are never seen in the sequence's {len(z)} frames")
    t = np.arange(len(z))[:, None]
    last = np.maximum.accumulate(np.where(seen, t, -1), axis=0)  # the last frame each was seen, -1 before
    src = np.where(last >= 0, last, seen.argmax(axis=0)[None, :])
    out = z[src, np.arange(z.shape[1])[None, :]]
    for i, body, _ in headings:
        out[:, i] += out[:, body]
    return out, filled + int((~seen).sum())


def sequence_latents(frames: Sequence[np.ndarray] | np.ndarray, spec: WorldSpec) -> tuple[np.ndarray, int]:
    """The ``(T, n, 2)`` latent of one sequence's frames as the envs see them (the spec's colour
    segmenter, coverage-weighted centroids), missing objects filled by :func:`fill_missing`,
    and how many entries were filled. An object never seen in the frames is a
    :class:`NeverSeenError` (a ``ValueError``)."""
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    return eye.latents(eye.segment(list(frames)), last_in_view=False)
