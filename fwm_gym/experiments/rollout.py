"""Closed-loop rollouts of one cell, batched: a test sequence's start, the reference split and
:func:`run_cell`.

A test sequence is seeded by ``(seed, index)`` alone: a seeded burn-in of its real world under
its controller, then :func:`~fwm_gym.pipeline.perception.gather` of ``m`` frames with every object in
view. Its controller then acts for ``horizon`` steps on its *own imagined* frame (closed loop,
as in the paper) and the same action drives its real world, which gives the truth. The rows of
a batch share one :meth:`~fwm_gym.predict.Predictor.predict` call per step; each row advances
on its own answer, so a sequence's records do not depend on the batch it ran in.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.cell import TEST_SEED, Cell, splits_path
from fwm_gym.experiments.data import MAX_TRIES, make_controller, make_real_world
from fwm_gym.experiments.metrics import frame_mse, frame_ssim
from fwm_gym.experiments.world_model import FrameWorldModel
from fwm_gym.pipeline.imagination import Imagination, step_all
from fwm_gym.pipeline.perception import Perception, gather
from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.worlds import World, get_world

__all__ = ["BATCH", "cached_splits", "reference_splits", "run_cell", "start_sequence"]

_MAX_BURN_IN = 40
# Steps a start may wait for every object to come into view (Gymnasium's lander starts above
# the frame).
_MAX_WAIT = 300
BATCH = 64  # rows per batched predict call of the predictors other than the LLMs
_STRIP_FRAMES = 8


@dataclass
class _Start:
    """A test sequence after its ``m`` real frames: its real env and controller go on."""

    index: int
    real: Any
    controller: Any
    frames: list[np.ndarray]
    actions: list[Any]
    info: dict[str, Any]
    seed: int


def start_sequence(world: World, m: int, index: int, eye: Perception, seed: int = TEST_SEED) -> _Start:
    """Test sequence ``index``: seeded by ``seed`` and ``index`` alone (not by the batch it runs in)."""
    rng = np.random.default_rng([seed, index])
    real = make_real_world(world, run_on=True)
    controller = make_controller(world, int(rng.integers(2**31)))
    reset_seed, burn_in = int(rng.integers(2**31)), int(rng.integers(0, _MAX_BURN_IN + 1))
    got = gather(real, m, controller, seed=reset_seed, burn_in=burn_in, in_view=eye.in_view, max_wait=_MAX_WAIT, max_tries=MAX_TRIES)
    if not eye.in_view(got.frames[-1]):
        raise RuntimeError(f"Sequence {index} of {world.name}: an object stayed out of view for {_MAX_WAIT} steps after the burn-in")
    return _Start(index, real, controller, list(got.frames), list(got.actions), got.infos[-1], int(rng.integers(2**31)))


def reference_splits(world: str | World, m: int, horizon: int, indices: Sequence[int], seed: int = TEST_SEED) -> np.ndarray:
    """The upright/falling split of test sequences: ``"upright"`` when the world's controller,
    acting on the *real* frames after the same start and with the same noise stream, keeps the
    spec's termination predicate true on every one of ``horizon`` true states; ``""`` for a world
    without the split. The same for every predictor, so its cells are split alike."""
    world = get_world(world)
    if not world.has_split:
        return np.full(len(indices), "", dtype="<U7")
    spec = world.world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    out = []
    for i in indices:
        s = start_sequence(world, m, i, eye, seed)
        frame, info, done, states = s.frames[-1], s.info, False, []
        for _ in range(horizon):
            a = s.controller(frame)
            if not done:
                frame, _, done, _, info = s.real.step(a)
            states.append(info["state"])
        s.real.close()
        out.append(world.split(states))
    return np.asarray(out, dtype="<U7")


# -- one cell ------------------------------------------------------------------------------------


def _empty_cell(world: World, name: str, m: int, horizon: int, n: int, scored: Sequence[int], splits: np.ndarray | None, seed: int) -> Cell:
    """A cell of ``n`` sequences with nothing recorded yet (NaN, ``False``)."""
    n_obj = len(world.world_spec.object_names)
    nan = np.full((n, horizon), np.nan)
    return Cell(
        world.name,
        name,
        m,
        horizon,
        pred=np.full((n, horizon, n_obj, 2), np.nan),
        real=np.full((n, horizon, n_obj, 2), np.nan),
        pred_safe=np.zeros((n, horizon), bool),
        real_safe=np.zeros((n, horizon), bool),
        p_safe=nan.copy(),
        mse=nan.copy(),
        ssim=nan.copy(),
        pred_angle=nan.copy(),
        real_angle=nan.copy(),
        fallback=np.zeros((n, horizon), bool),
        split=reference_splits(world, m, horizon, range(n), seed) if splits is None else np.asarray(splits),
        seed=seed,
        scored=tuple(sorted(set(scored))),
    )


@dataclass
class _Rollout:
    """What the steps of one cell share: its world, eye, predictor, cell and frame strip."""

    world: World
    eye: Perception
    predictor: Any
    cell: Cell
    strip_at: set[int]
    strip: list[tuple[np.ndarray, np.ndarray]]

    @property
    def frame_model(self) -> bool:
        return isinstance(self.predictor, FrameWorldModel)

    def reset(self, starts: list[_Start], slots: list[int]) -> list[Imagination]:
        """Reset the predictor's rows for ``starts``: their imaginations (none for a frame model)."""
        if self.frame_model:
            self.predictor.reset([s.frames for s in starts], [s.actions for s in starts], [s.seed for s in starts])
            return []
        spec, eye = self.world.world_spec, self.eye
        drop_static = bool(self.world.surrogate_kwargs.get("drop_static", False))  # as the surrogate env
        ims = []
        for slot, s in zip(slots, starts):
            segs = eye.segment(s.frames)
            ims.append(
                Imagination(spec, s.frames, s.actions, segs, eye.latents(segs)[0], drop_static=drop_static, slot=slot, max_steps=self.cell.horizon)
            )
            self.predictor.reset(slot, s.seed)
        return ims

    def imagine(self, t: int, rows: list[int], ims: list[Imagination], actions: list[Any]) -> list[np.ndarray]:
        """Step ``t`` of the rows' imaginations (one batched call); their imagined frames."""
        cell, names = self.cell, self.world.world_spec.object_names
        if self.frame_model:
            imagined, p_safe = self.predictor.step(actions)
            cell.p_safe[rows, t] = p_safe
            cell.pred_safe[rows, t] = p_safe >= 0.5
            if t + 1 in cell.scored:
                for r, frame in zip(rows, imagined):
                    seen = self.eye.points(self.eye.segment([frame])[0])  # weighted, as the imagined latents
                    cell.pred[r, t] = [(np.nan, np.nan) if p is None else p for p in seen]
                    cell.fallback[r, t] = any(p is None for p in seen)
            return list(imagined)
        steps = step_all(self.predictor, ims, actions)  # one predictor call per step for all rows
        for r, st in zip(rows, steps):
            cell.pred[r, t] = [st.latent[o] for o in names]
            cell.pred_safe[r, t] = st.safe
            cell.fallback[r, t] = st.prediction.fallback is not None
        return [st.rebuilt() for st in steps]

    def record_real(self, t: int, s: _Start, frame: np.ndarray, info: dict[str, Any], imagined: np.ndarray) -> None:
        """Step ``t`` of sequence ``s``'s real world (its ``frame`` and ``info``) against its imagined frame."""
        cell, world, r = self.cell, self.world, s.index
        cell.real_safe[r, t] = world.label(info)
        if world.pole is not None:
            cell.real_angle[r, t] = world.angle(world.true_latent(info["state"]))
            if np.isfinite(cell.pred[r, t]).all():
                cell.pred_angle[r, t] = world.angle(dict(zip(world.world_spec.object_names, cell.pred[r, t])))
        if t + 1 in cell.scored:
            z = self.eye.points(self.eye.segment([frame])[0])  # weighted, as the imagined latents
            cell.real[r, t] = [(np.nan, np.nan) if p is None else p for p in z]
            cell.mse[r, t] = frame_mse(imagined, frame)
            cell.ssim[r, t] = frame_ssim(imagined, frame)
        if r == 0 and t + 1 in self.strip_at:
            self.strip.append((frame.copy(), imagined.copy()))

    def run_batch(self, starts: list[_Start], slots: list[int], on_step: Callable[[int], None] | None) -> None:
        """The closed-loop steps of one batch of sequences, each real world driven alongside."""
        ims = self.reset(starts, slots)
        imagined = [s.frames[-1] for s in starts]
        real_frames, real_infos, real_done = [s.frames[-1] for s in starts], [s.info for s in starts], [False] * len(starts)
        rows = [s.index for s in starts]
        for t in range(self.cell.horizon):
            actions = [s.controller(f) for s, f in zip(starts, imagined)]
            imagined = self.imagine(t, rows, ims, actions)
            for j, (s, a) in enumerate(zip(starts, actions)):
                if not real_done[j]:  # an ended real episode holds its last frame
                    real_frames[j], _, real_done[j], _, real_infos[j] = s.real.step(a)
                self.record_real(t, s, real_frames[j], real_infos[j], imagined[j])
            if on_step is not None:
                on_step(len(starts))


def run_cell(
    world: str | World,
    predictor: Any,
    name: str,
    m: int,
    horizon: int,
    sequences: int,
    scored: Sequence[int],
    batch: int = BATCH,
    splits: np.ndarray | None = None,
    on_step: Callable[[int], None] | None = None,
    seed: int = TEST_SEED,
    slots: list[int] | None = None,
) -> Cell:
    """Run ``sequences`` closed-loop sequences of one cell, ``batch`` at a time.

    Args:
        world: the world (or its name).
        predictor: a :class:`~fwm_gym.predict.Predictor` or a :class:`FrameWorldModel`.
        name: the predictor's name (for the records).
        m: real frames at reset.
        horizon: imagined steps.
        sequences: test sequences ``0 .. sequences - 1``.
        scored: the steps ``k`` (1-based) at which real centroids and frame scores are taken.
        batch: sequences stepped together (one predict call per step for all of them).
        splits: the sequences' :func:`reference_splits` (computed when ``None``).
        on_step: called with the number of sequences after each batched step (progress).
        seed: base seed of the test sequences.
        slots: the predictor's slots to use, one per batch row (each reset per sequence); more
            are opened and appended, so that cells sharing the list reuse them (``run_grid``).
    """
    world = get_world(world)
    if sequences < 1 or horizon < 1 or batch < 1:
        raise ValueError(f"Expected sequences, horizon and batch >= 1, got {sequences}, {horizon}, {batch}")
    spec = world.world_spec
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    cell = _empty_cell(world, name, m, horizon, sequences, scored, splits, seed)
    rollout = _Rollout(world, eye, predictor, cell, set(range(1, horizon + 1, max(1, horizon // _STRIP_FRAMES))), [])
    slots = [] if slots is None else slots
    while not rollout.frame_model and len(slots) < min(batch, sequences):
        slots.append(predictor.open_slot())
    tic = time.perf_counter()
    for first in range(0, sequences, batch):
        starts = [start_sequence(world, m, i, eye, seed) for i in range(first, min(first + batch, sequences))]
        rollout.run_batch(starts, slots, on_step)
        for s in starts:
            s.real.close()
    cell.seconds = time.perf_counter() - tic
    if rollout.strip:
        cell.strip = np.stack([np.stack([p[0] for p in rollout.strip]), np.stack([p[1] for p in rollout.strip])])
    return cell


def cached_splits(world: World, m: int, horizon: int, sequences: int, seed: int, out: str | Path | None, fresh: bool = False) -> np.ndarray:
    """:func:`reference_splits` of sequences ``0 .. sequences-1``, kept under ``out/splits``
    (when ``out`` is given) so that the cells of one ``m`` compute them once, in any process.
    ``fresh`` recomputes them."""
    if out is None or not world.has_split:
        return reference_splits(world, m, horizon, range(sequences), seed)
    path = splits_path(out, world.name, m, horizon, sequences, seed)
    if not fresh and path.exists():
        split = np.load(path, allow_pickle=False)
        if len(split) == sequences:
            return split
    split = reference_splits(world, m, horizon, range(sequences), seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")  # atomic: another worker may write it too
    np.save(tmp, split)
    os.replace(tmp, path)
    return split
