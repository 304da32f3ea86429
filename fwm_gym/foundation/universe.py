"""A seeded universe of procedurally drawn pymunk object worlds, seen as object centroids in pixels.

The training data of the foundation world model: each scene has 1-4 bodies with random physics, a random action
space mapped at random onto the scene's controls, a random policy, a random camera and random segmentation-like
observation noise. The scene templates are :mod:`fwm_gym.foundation.scenes`'s (:data:`TEMPLATES`).

``actions[t]`` (``discrete[t]`` or ``continuous[t]``) is applied at step ``t`` and takes frame ``t`` to frame
``t + 1``; the last action of a sequence is drawn but unused. With ``branches=B`` each scene is also stepped
from ``B`` of its states under every other action (the ``branch_*`` arrays): an action's effect from one
state, the counterfactual that no policy's habits can stand in for.

Every scene is determined by its seed: ``scene_seed(seed, i)`` for scene ``i`` of universe ``seed``, numbers at or
above :data:`UNIVERSE_SEED`, so disjoint from the benchmarks' seeds (0 to 99,999).

Example:
    >>> batch = generate(3, steps=8, seed=0)
    >>> len(batch), batch.xy.shape, batch.xy.dtype
    (3, (3, 8, 4, 2), dtype('float32'))
    >>> bool((generate(3, steps=8, seed=0).clean[:, :, :1] == batch.clean[:, :, :1]).all())
    True
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from fwm_gym.foundation.scene_kit import Branches, Mix, branching, current_mix, mixed
from fwm_gym.foundation.scenes import MAX_ACTION_DIMS, MAX_ACTIONS, PROBABILITIES, SCENES, SHARES, TEMPLATES, Raw
from fwm_gym.predict.base import PredictionRequest

__all__ = [
    "scene_requests",
    "MAX_ACTIONS",
    "MAX_ACTION_DIMS",
    "MAX_OBJECTS",
    "Mix",
    "TEMPLATES",
    "template_shares",
    "UNIVERSE_SEED",
    "UniverseBatch",
    "generate",
    "generate_scene",
    "scene_seed",
]

MAX_OBJECTS = 4
UNIVERSE_SEED = 1_000_000
_STRIDE = 10_000_000  # scenes per universe seed
_FRAMES = [(96, 96), (100, 150), (96, 144), (64, 64), (84, 84), (128, 128), (210, 160)]  # (H, W) of common worlds
_REDRAWS = 20


@dataclass
class UniverseBatch:
    """N scenes of T frames, seen as at most :data:`MAX_OBJECTS` object centroids in pixels (x right, y down).

    Attributes:
        xy: (N, T, 4, 2) float32 observed (noisy) centroids; NaN where not present.
        clean: (N, T, 4, 2) float32 exact centroids; NaN only in padding slots.
        present: (N, T, 4) bool, the object is seen in this frame (False: a padding slot, lost by the
            segmentation, or outside the frame).
        n_objects: (N,) int64 in 1..4; slots >= n_objects are padding.
        discrete: (N, T) int64 action indices; -1 where the scene's actions are continuous.
        continuous: (N, T, 3) float32 in [-1, 1]; 0 in unused dims and in discrete scenes.
        n_actions: (N,) int64, the discrete count (2..8) or the continuous dims (1..3).
        is_discrete: (N,) bool.
        frame_size: (N, 2) int64 (H, W).
        template: (N,) int64 index into :data:`TEMPLATES`.
        seeds: (N,) int64, the seed of each scene (:func:`generate_scene` remakes it).
        branch_t: (N, B) int64, the steps at which the scene was also stepped under every other
            action (``generate(..., branches=B)``; B = 0 without); -1 where a scene has fewer.
        branch_discrete: (N, B, 8) int64, the alternative indices (-1: padding or continuous).
        branch_continuous: (N, B, 8, 3) float32, the alternative continuous actions.
        branch_next: (N, B, 8, 4, 2) float32, the exact centroids one frame after ``branch_t``
            under each alternative (NaN: padding).
    """

    xy: np.ndarray
    clean: np.ndarray
    present: np.ndarray
    n_objects: np.ndarray
    discrete: np.ndarray
    continuous: np.ndarray
    n_actions: np.ndarray
    is_discrete: np.ndarray
    frame_size: np.ndarray
    template: np.ndarray
    seeds: np.ndarray
    branch_t: np.ndarray
    branch_discrete: np.ndarray
    branch_continuous: np.ndarray
    branch_next: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Writes the batch with ``np.savez_compressed``.

        Args:
            path: the file (numpy adds ``.npz`` where missing).
        """
        np.savez_compressed(path, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> UniverseBatch:
        """Reads a batch written by :meth:`save`.

        Args:
            path: the ``.npz`` file.

        Returns:
            The batch.
        """
        with np.load(path) as data:
            arrays = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        n = len(arrays["xy"])
        empty = _branch_arrays(None, 0, np.zeros(5), None, np.arange(MAX_OBJECTS))  # a file from before the branches
        return cls(**{**{k: np.repeat(v, n, 0) for k, v in empty.items()}, **arrays})

    @staticmethod
    def concat(batches: Iterable[UniverseBatch]) -> UniverseBatch:
        """Joins batches of the same T along the scenes.

        Args:
            batches: one or more batches.

        Returns:
            The batch of all their scenes, in order.

        Raises:
            ValueError: when ``batches`` is empty.
        """
        batches = list(batches)
        if not batches:
            raise ValueError("Expected at least one batch to concatenate")
        return UniverseBatch(**{f.name: np.concatenate([getattr(b, f.name) for b in batches]) for f in fields(UniverseBatch)})


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of universe ``seed``: ``UNIVERSE_SEED + seed * 10**7 + index``.

    Args:
        seed: the universe's seed, >= 0.
        index: the scene's index, in [0, 10**7).

    Returns:
        A seed >= :data:`UNIVERSE_SEED`, different for every (seed, index).

    Raises:
        ValueError: for a negative seed or an index out of range.

    Example:
        >>> scene_seed(0, 0), scene_seed(1, 5)
        (1000000, 11000005)
    """
    if seed < 0 or not 0 <= index < _STRIDE:
        raise ValueError(f"Expected seed >= 0 and 0 <= index < {_STRIDE}, got seed={seed}, index={index}")
    return UNIVERSE_SEED + int(seed) * _STRIDE + int(index)


def _camera(rng: np.random.Generator, raw: Raw, hw: tuple[int, int]) -> np.ndarray:
    """World (y up) to pixels (y down), as ``(cx, cy, scale, W / 2, H / 2)`` for :func:`_to_pixels`: the
    scene's extent fitted to the frame, scaled so that motions are ~0.05-6 px."""
    h, w = hw
    world = raw.world
    if raw.extent is None:
        lo, hi = world.reshape(-1, 2).min(0), world.reshape(-1, 2).max(0)
        pad = 0.1 * (hi - lo).max() + 1e-3
        x0, y0, x1, y1 = lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad
    else:
        x0, y0, x1, y1 = raw.extent
    ex, ey = max(x1 - x0, 1e-6), max(y1 - y0, 1e-6)
    scale = min(w / ex, h / ey) * float(rng.uniform(0.75, 1.0) if rng.random() < 0.85 else rng.uniform(1.0, 1.6))
    steps = np.linalg.norm(np.diff(world, axis=0), axis=-1)
    moving = steps[steps > 1e-9]
    if moving.size and np.isfinite(moving).all():
        typical = float(np.median(moving)) * scale
        if typical > 4.0:
            scale *= 4.0 / typical * float(rng.uniform(0.5, 1.0))
        elif typical < 0.08:
            scale *= min(0.08 / typical * float(rng.uniform(1.0, 2.0)), 4.0)
    cx = (x0 + x1) / 2 + float(rng.uniform(-0.1, 0.1)) * ex
    cy = (y0 + y1) / 2 + float(rng.uniform(-0.1, 0.1)) * ey
    return np.array([cx, cy, scale, w / 2, h / 2])


def _to_pixels(world: np.ndarray, camera: np.ndarray) -> np.ndarray:
    cx, cy, scale, half_w, half_h = camera
    px = np.empty_like(world)
    px[..., 0] = (world[..., 0] - cx) * scale + half_w
    px[..., 1] = half_h - (world[..., 1] - cy) * scale
    return px


def template_shares(templates: tuple[str, ...] = ()) -> np.ndarray:
    """The probability of each of :data:`TEMPLATES` in a universe drawn from only ``templates``, at
    their :data:`~fwm_gym.foundation.scenes.SHARES` renormalised (empty: the default mix,
    :data:`PROBABILITIES`, where a template newer than the universal model has none)."""
    unknown = sorted(set(templates) - set(TEMPLATES))
    if unknown:
        raise ValueError(f"Unknown scene templates {unknown}; expected some of {list(TEMPLATES)}")
    if not templates:
        return PROBABILITIES
    p = np.where([t in templates for t in TEMPLATES], SHARES, 0.0)
    return p / p.sum()


def _draw(rng: np.random.Generator, steps: int) -> tuple[int, Raw, tuple[int, int], np.ndarray]:
    template = int(rng.choice(len(TEMPLATES), p=template_shares(current_mix().templates)))
    raw = SCENES[TEMPLATES[template]](rng, steps)
    if rng.random() < 0.3:
        hw = _FRAMES[int(rng.integers(len(_FRAMES)))]
    else:
        hw = (int(rng.integers(64, 257)), int(rng.integers(64, 257)))
    return template, raw, hw, _camera(rng, raw, hw)


def _branch_times(scene_seed: int, attempt: int, steps: int, count: int) -> Branches:
    """The scene's branch record: ``count`` distinct steps in ``[1, steps - 2]`` from a generator of its own."""
    rng = np.random.default_rng([scene_seed, attempt, 0xB2A])
    pool = np.arange(1, max(2, steps - 1))
    return Branches(frozenset(int(t) for t in rng.choice(pool, min(count, len(pool)), replace=False)), rng)


def _branch_arrays(record: Branches | None, count: int, camera: np.ndarray, raw: Raw | None, order: np.ndarray) -> dict[str, np.ndarray]:
    """The record as padded arrays (see :class:`UniverseBatch`'s ``branch_*``), in pixels, objects in ``order``
    (the static objects a template appends after the stepped bodies stay where the scene has them)."""
    times = np.full(count, -1, np.int64)
    disc = np.full((count, MAX_ACTIONS), -1, np.int64)
    cont = np.zeros((count, MAX_ACTIONS, MAX_ACTION_DIMS), np.float32)
    nxt = np.full((count, MAX_ACTIONS, MAX_OBJECTS, 2), np.nan, np.float32)
    for i, (t, codes, stepped) in enumerate(zip(record.at, record.codes, record.world) if record and raw else ()):
        assert raw is not None
        world = np.repeat(raw.world[t + 1][None], len(stepped), 0)
        world[:, : stepped.shape[1]] = stepped
        j, k = world.shape[:2]
        times[i] = t
        nxt[i, :j, :k] = _to_pixels(world, camera)[:, order]
        if raw.is_discrete:
            disc[i, :j] = codes
        else:
            cont[i, :j, : codes.shape[1]] = codes
    return {"branch_t": times[None], "branch_discrete": disc[None], "branch_continuous": cont[None], "branch_next": nxt[None]}


def _drift(scene_seed: int, attempt: int, shape: tuple[int, ...], largest: float) -> np.ndarray | float:
    """The scene's drifting offsets of ``shape`` (steps, objects, 2) (:attr:`Mix.drift`), from a generator of
    its own so that a universe without drift draws what it drew before; 0 where it has none."""
    if largest <= 0.0:  # the default universe: no generator drawn for every scene
        return 0.0
    rng = np.random.default_rng([scene_seed, attempt, 0xD21F])
    if rng.random() < 0.5:
        return 0.0
    sigma, rho = rng.uniform(0.0, largest), rng.uniform(0.8, 0.99)
    kicks = rng.normal(0.0, sigma, shape)
    kicks[0] /= np.sqrt(1.0 - rho * rho)  # the walk starts from where it stays on average
    for t in range(1, shape[0]):
        kicks[t] += rho * kicks[t - 1]
    return kicks


def generate_scene(scene_seed: int, steps: int, mix: Mix | None = None, branches: int = 0) -> UniverseBatch:
    """One scene (N = 1), determined by its seed.

    A scene whose physics blows up (a non-finite centroid, or one more than 10 frame sizes away) is drawn again
    from seeds derived from ``scene_seed``.

    Args:
        scene_seed: the scene's seed (see :func:`scene_seed`).
        steps: the frames T, >= 2.
        mix: what the action maps and policies are drawn from (default: :class:`Mix`'s defaults).
        branches: steps at which the scene is also stepped under every other action (the
            ``branch_*`` arrays); the scene itself is the same for any count, but for the solver's
            warm start (a perturbation far below an action's effect).

    Returns:
        The scene.

    Raises:
        ValueError: for fewer than 2 steps.
        RuntimeError: when every redraw blew up.
    """
    if steps < 2:
        raise ValueError(f"Expected steps >= 2, got {steps}")
    for attempt in range(_REDRAWS):
        rng = np.random.default_rng(scene_seed if attempt == 0 else [scene_seed, attempt])
        record = _branch_times(scene_seed, attempt, steps, branches) if branches else None
        with mixed(mix or Mix()), branching(record) if record else contextlib.nullcontext():
            template, raw, (h, w), camera = _draw(rng, steps)
        px = _to_pixels(raw.world, camera)
        if np.isfinite(px).all() and np.abs(px - np.array([w / 2, h / 2])).max() <= 10 * max(h, w):
            break
    else:  # pragma: no cover - a redraw practically always succeeds
        raise RuntimeError(f"Scene {scene_seed} blew up in {_REDRAWS} draws")
    k = px.shape[1]
    order = rng.permutation(k)
    clean = np.full((steps, MAX_OBJECTS, 2), np.nan)
    clean[:, :k] = px[:, order]
    std = 0.0 if rng.random() < 0.2 else float(rng.uniform(0.0, (mix or Mix()).jitter))
    xy = clean + rng.normal(0.0, 1.0, clean.shape) * std + _drift(scene_seed, attempt, clean.shape, (mix or Mix()).drift)
    quantum = float(rng.choice([0.0, 0.5, 0.125], p=[0.5, 0.25, 0.25]))
    if quantum:
        xy = np.round(xy / quantum) * quantum
    p_lost = 0.0 if rng.random() < 0.4 else float(rng.uniform(0.0, 0.03))
    present = np.zeros((steps, MAX_OBJECTS), bool)
    with np.errstate(invalid="ignore"):
        inside = (clean[..., 0] >= 0) & (clean[..., 0] < w) & (clean[..., 1] >= 0) & (clean[..., 1] < h)
    present[:, :k] = inside[:, :k] & (rng.random((steps, k)) >= p_lost)
    xy[~present] = np.nan
    discrete = np.full(steps, -1, np.int64)
    continuous = np.zeros((steps, MAX_ACTION_DIMS), np.float32)
    if raw.is_discrete:
        discrete[:] = raw.actions
    else:
        continuous[:, : raw.n_actions] = raw.actions
    return UniverseBatch(
        xy=xy.astype(np.float32)[None],
        clean=clean.astype(np.float32)[None],
        present=present[None],
        n_objects=np.array([k], np.int64),
        discrete=discrete[None],
        continuous=continuous[None],
        n_actions=np.array([raw.n_actions], np.int64),
        is_discrete=np.array([raw.is_discrete]),
        frame_size=np.array([[h, w]], np.int64),
        template=np.array([template], np.int64),
        seeds=np.array([scene_seed], np.int64),
        **_branch_arrays(record, branches, camera, raw, order),
    )


def _chunk(args: tuple[Sequence[int], int, Mix | None, int]) -> UniverseBatch:
    seeds, steps, mix, branches = args
    return UniverseBatch.concat(generate_scene(s, steps, mix, branches) for s in seeds)


def generate(
    n: int, steps: int = 40, seed: int = 0, jobs: int = 1, progress: bool = False, mix: Mix | None = None, branches: int = 0
) -> UniverseBatch:
    """``n`` scenes of universe ``seed``: scene ``i`` from ``scene_seed(seed, i)``.

    Args:
        n: the number of scenes, >= 1.
        steps: the frames of each, >= 2.
        seed: the universe's seed, >= 0.
        jobs: worker processes (a spawn-context Pool over chunks of scenes); the arrays are the same for any count.
        progress: show a tqdm bar.
        mix: what the action maps and policies are drawn from (default: :class:`Mix`'s defaults).
        branches: counterfactual branch steps per scene (:func:`generate_scene`).

    Returns:
        The scenes, in order.

    Raises:
        ValueError: for ``n < 1``.
    """
    if n < 1:
        raise ValueError(f"Expected n >= 1, got {n}")
    template_shares((mix or Mix()).templates)  # unknown template names fail here, before any worker
    from tqdm.auto import tqdm

    seeds = [scene_seed(seed, i) for i in range(n)]
    size = max(1, min(500, math.ceil(n / (max(jobs, 1) * 8))))
    chunks = [(seeds[i : i + size], steps, mix, branches) for i in range(0, n, size)]
    parts: list[UniverseBatch] = []
    with tqdm(total=n, disable=not progress, unit="scene") as bar:
        if jobs <= 1 or len(chunks) == 1:
            for chunk in chunks:
                parts.append(_chunk(chunk))
                bar.update(len(chunk[0]))
        else:
            with multiprocessing.get_context("spawn").Pool(min(jobs, len(chunks))) as pool:
                for part in pool.imap(_chunk, chunks):
                    parts.append(part)
                    bar.update(len(part))
    return UniverseBatch.concat(parts)


def scene_requests(universe: UniverseBatch, rows: int) -> list[PredictionRequest]:
    """One request per scene of ``universe``: its first ``rows`` noisy rows as real history, with
    their actions (what telling the templates apart is measured on)."""
    out = []
    for i in range(len(universe)):
        n, dims = int(universe.n_objects[i]), int(universe.n_actions[i])
        if universe.is_discrete[i]:
            acts: list[Any] = [int(a) for a in universe.discrete[i, :rows]]
        else:
            acts = [universe.continuous[i, t, :dims] for t in range(rows)]
        size = (int(universe.frame_size[i, 0]), int(universe.frame_size[i, 1]))
        out.append(PredictionRequest(tuple(f"o{j}" for j in range(n)), universe.xy[i, :rows, :n].astype(float), acts, size, observed=rows))
    return out
