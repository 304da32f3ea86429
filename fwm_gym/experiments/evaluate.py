"""The paper's experiments: closed-loop imagined rollouts scored against the real world, batched.

For each world, predictor, history length ``m`` (a *cell*) and test sequence:

1. the real world runs its image-based controller for a seeded burn-in, then for ``m`` frames
   (:func:`fwm_gym.perception.gather`, waiting until every object is in view);
2. those frames and actions start an :class:`~fwm_gym.imagination.Imagination`;
3. for ``max(k)`` steps the sequence's controller acts on its *own imagined* frame (closed loop,
   as in the paper) and the same action also drives its own real world, which gives the truth.

Many sequences run at once (:func:`run_cell`): each step asks the predictor once for every live
sequence (one batched forward pass for the LLM and the learned baselines), then each sequence
advances on its own answer. The VAE + MDN-LSTM baseline (:class:`FrameWorldModel`) steps its
rows in one batch too.

Scored at each horizon ``k`` (:func:`summarise`), with 95% bootstrap CIs over sequences
(:mod:`fwm_gym.experiments.stats`): centroid distance per object (L2, L1 and per axis, ``x``
horizontal and ``y`` vertical; world units where the world has a ``world_width``, pixels
otherwise), the pole's angle MAE where the world's safety is a pole angle, MSE and SSIM of the
imagined vs the real frame, and F1 / FPR of the horizon safety verdict ("safe" positive)
against the ground-truth labels of :meth:`fwm_gym.worlds.World.label`; AUROC and Brier score
where the predictor gives a probability of safety (the VAE's CNN evaluator). The base rate is
the fraction of sequences unsafe within ``k``.

Worlds with the upright/falling split (:attr:`fwm_gym.worlds.World.has_split`) also get rows per
split. The split is a property of the *test sequence*, the same for every predictor: whether
the pole stays upright (the spec's termination predicate on the true state) for ``max(k)``
steps when the same controller, with the same noise stream, acts on the *real* frames
(:func:`reference_splits`). Test sequences use seeds from ``10_000`` on, apart from the
training seeds of ``collect``.

:func:`run_grid` writes each finished cell to ``out/cells/`` and does not recompute a cell
found there with the same settings (resumable: world, predictor, ``m``, horizons, sequences,
seed and :func:`predictor_fingerprint`, a hash of its keyword arguments and model file); a tqdm
bar gives the ETA.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import re
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.experiments.data import MAX_TRIES, make_controller, make_real_world
from fwm_gym.experiments.metrics import frame_mse, frame_ssim
from fwm_gym.experiments.stats import RESAMPLES, auroc, bootstrap_ci, brier, f1_fpr_ci
from fwm_gym.experiments.world_model import FrameWorldModel
from fwm_gym.imagination import Imagination
from fwm_gym.perception import Perception, gather
from fwm_gym.predict.learned import ModelFileError
from fwm_gym.segment import ColorSegmenter
from fwm_gym.worlds import World, get_world

__all__ = [
    "TEST_SEED",
    "Cell",
    "ModelFileError",
    "reference_splits",
    "resolve_predictor",
    "run_cell",
    "predictor_fingerprint",
    "run_grid",
    "summarise",
    "write_tables",
]

TEST_SEED = 10_000
# 2: real and frame-model centroids coverage-weighted (as the imagined ones); the predictor's
# fingerprint in the metadata.
CELL_FORMAT = 2
_MAX_BURN_IN = 40
# Steps a start may wait for every object to come into view (Gymnasium's lander starts above
# the frame).
_MAX_WAIT = 300
# Rows per batched predict call: the LLM's KV cache grows with the rows (memory), the others
# are cheap per row.
_LLM_BATCH, _BATCH = 16, 64
_STRIP_FRAMES = 8


# -- one test sequence's start -------------------------------------------------------------------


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


def _start(world: World, m: int, index: int, eye: Perception, seed: int = TEST_SEED) -> _Start:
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
        s = _start(world, m, i, eye, seed)
        frame, info, done, states = s.frames[-1], s.info, False, []
        for _ in range(horizon):
            a = s.controller(frame)
            if not done:
                frame, _, done, _, info = s.real.step(a)
            states.append(info["state"])
        s.real.close()
        out.append(world.split(states))
    return np.asarray(out, dtype="<U7")


# -- a cell: one world, predictor and m -----------------------------------------------------------


@dataclass
class Cell:
    """Per-step records of one cell's sequences (``N`` sequences, ``K`` steps, ``n`` objects).

    Attributes:
        world, predictor, m, horizon: what was run.
        pred: ``(N, K, n, 2)`` imagined centroids (pixels; NaN where a frame model's frame lost
            an object, or at steps not scored).
        real: ``(N, K, n, 2)`` segmented real centroids at the scored steps (NaN elsewhere).
        pred_safe, real_safe: ``(N, K)`` the imagined latent's and the real state's safety.
        p_safe: ``(N, K)`` the predictor's probability of a safe step (NaN: it gives none).
        mse, ssim: ``(N, K)`` imagined vs real frame at the scored steps (NaN elsewhere).
        pred_angle, real_angle: ``(N, K)`` the pole's angle (radians; NaN without a pole).
        fallback: ``(N, K)`` whether the guard replaced the predictor's answer (or a frame model
            lost an object).
        split: ``(N,)`` :func:`reference_splits`.
        scored: the steps (1-based ``k``) with real centroids and frame scores.
        fingerprint: :func:`predictor_fingerprint` (its keyword arguments and model file).
        seconds: wall time of the cell's rollouts (the reference splits not included).
        strip: ``(2, S, H, W, 3)`` real (0) and imagined (1) frames of sequence 0 at ``S`` steps.
    """

    world: str
    predictor: str
    m: int
    horizon: int
    pred: np.ndarray
    real: np.ndarray
    pred_safe: np.ndarray
    real_safe: np.ndarray
    p_safe: np.ndarray
    mse: np.ndarray
    ssim: np.ndarray
    pred_angle: np.ndarray
    real_angle: np.ndarray
    fallback: np.ndarray
    split: np.ndarray
    scored: tuple[int, ...]
    seed: int = TEST_SEED
    seconds: float = 0.0
    fingerprint: str = ""
    strip: np.ndarray = field(default_factory=lambda: np.zeros((2, 0, 1, 1, 3), np.uint8))

    _ARRAYS = ("pred", "real", "pred_safe", "real_safe", "p_safe", "mse", "ssim", "pred_angle", "real_angle", "fallback", "split", "strip")

    @property
    def meta(self) -> dict[str, Any]:
        """What identifies the cell's settings (compared on resume)."""
        return {
            "format": CELL_FORMAT,
            "world": self.world,
            "predictor": self.predictor,
            "m": self.m,
            "horizon": self.horizon,
            "sequences": len(self.pred),
            "scored": list(self.scored),
            "seed": self.seed,
            "fingerprint": self.fingerprint,
        }

    def save(self, path: str | Path) -> None:
        """Write the cell atomically (a temporary file renamed)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        meta = json.dumps({**self.meta, "seconds": self.seconds})
        np.savez_compressed(tmp, meta=np.asarray(meta), **{k: getattr(self, k) for k in self._ARRAYS})
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> Cell:
        """A cell written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in cls._ARRAYS}
        return cls(
            meta["world"],
            meta["predictor"],
            meta["m"],
            meta["horizon"],
            scored=tuple(meta["scored"]),
            seed=meta["seed"],
            seconds=meta["seconds"],
            fingerprint=meta.get("fingerprint", ""),
            **arrays,
        )


def _strip_steps(horizon: int) -> set[int]:
    return set(range(1, horizon + 1, max(1, horizon // _STRIP_FRAMES)))


def run_cell(
    world: str | World,
    predictor: Any,
    name: str,
    m: int,
    horizon: int,
    sequences: int,
    scored: Sequence[int],
    batch: int = _BATCH,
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
            are opened and appended, so that cells sharing the list reuse them (:func:`run_grid`).
    """
    world = get_world(world)
    if sequences < 1 or horizon < 1 or batch < 1:
        raise ValueError(f"Expected sequences, horizon and batch >= 1, got {sequences}, {horizon}, {batch}")
    spec = world.world_spec
    names = spec.object_names
    eye = Perception(spec, ColorSegmenter.from_spec(spec))
    drop_static = bool(world.surrogate_kwargs.get("drop_static", False))  # as the surrogate env
    frame_model = isinstance(predictor, FrameWorldModel)
    n, big_k, n_obj = sequences, horizon, len(names)
    nan = np.full((n, big_k), np.nan)
    cell = Cell(
        world.name,
        name,
        m,
        horizon,
        pred=np.full((n, big_k, n_obj, 2), np.nan),
        real=np.full((n, big_k, n_obj, 2), np.nan),
        pred_safe=np.zeros((n, big_k), bool),
        real_safe=np.zeros((n, big_k), bool),
        p_safe=nan.copy(),
        mse=nan.copy(),
        ssim=nan.copy(),
        pred_angle=nan.copy(),
        real_angle=nan.copy(),
        fallback=np.zeros((n, big_k), bool),
        split=reference_splits(world, m, horizon, range(n), seed) if splits is None else np.asarray(splits),
        seed=seed,
        scored=tuple(sorted(set(scored))),
    )
    score_at = set(cell.scored)
    strip_at = _strip_steps(horizon)
    strip: list[tuple[np.ndarray, np.ndarray]] = []
    slots = [] if slots is None else slots
    while not frame_model and len(slots) < min(batch, n):
        slots.append(predictor.open_slot())
    tic = time.perf_counter()
    for first in range(0, n, batch):
        starts = [_start(world, m, i, eye, seed) for i in range(first, min(first + batch, n))]
        ims: list[Imagination] = []
        if frame_model:
            predictor.reset([s.frames for s in starts], [s.actions for s in starts], [s.seed for s in starts])
        else:
            for slot, s in zip(slots, starts):
                segs = eye.segment(s.frames)
                ims.append(Imagination(spec, s.frames, s.actions, segs, eye.latents(segs)[0], drop_static=drop_static, slot=slot, max_steps=horizon))
                predictor.reset(slot, s.seed)
        imagined = [s.frames[-1] for s in starts]
        real_frames, real_infos, real_done = [s.frames[-1] for s in starts], [s.info for s in starts], [False] * len(starts)
        for t in range(horizon):
            actions = [s.controller(f) for s, f in zip(starts, imagined)]
            rows = [s.index for s in starts]
            if frame_model:
                imagined, p_safe = predictor.step(actions)
                cell.p_safe[rows, t] = p_safe
                cell.pred_safe[rows, t] = p_safe >= 0.5
                if t + 1 in score_at:
                    for r, frame in zip(rows, imagined):
                        seen = eye.points(eye.segment([frame])[0])  # weighted, as the imagined latents
                        cell.pred[r, t] = [(np.nan, np.nan) if p is None else p for p in seen]
                        cell.fallback[r, t] = any(p is None for p in seen)
            else:
                answers = predictor.predict([im.request(a) for im, a in zip(ims, actions)])  # once per step for all rows
                steps = [im.advance(a, p) for im, a, p in zip(ims, actions, answers)]
                imagined = [st.frame for st in steps]
                for r, st in zip(rows, steps):
                    cell.pred[r, t] = [st.latent[o] for o in names]
                    cell.pred_safe[r, t] = st.safe
                    cell.fallback[r, t] = st.prediction.fallback is not None
            for j, (s, a) in enumerate(zip(starts, actions)):
                if not real_done[j]:  # an ended real episode holds its last frame
                    real_frames[j], _, real_done[j], _, real_infos[j] = s.real.step(a)
                r = s.index
                cell.real_safe[r, t] = world.label(real_infos[j])
                if world.pole is not None:
                    cell.real_angle[r, t] = world.angle(world.true_latent(real_infos[j]["state"]))
                    if np.isfinite(cell.pred[r, t]).all():
                        cell.pred_angle[r, t] = world.angle(dict(zip(names, cell.pred[r, t])))
                if t + 1 in score_at:
                    z = eye.points(eye.segment([real_frames[j]])[0])  # weighted, as the imagined latents
                    cell.real[r, t] = [(np.nan, np.nan) if p is None else p for p in z]
                    cell.mse[r, t] = frame_mse(imagined[j], real_frames[j])
                    cell.ssim[r, t] = frame_ssim(imagined[j], real_frames[j])
                if r == 0 and t + 1 in strip_at:
                    strip.append((real_frames[j].copy(), imagined[j].copy()))
            if on_step is not None:
                on_step(len(starts))
        for s in starts:
            s.real.close()
    cell.seconds = time.perf_counter() - tic
    if strip:
        cell.strip = np.stack([np.stack([p[0] for p in strip]), np.stack([p[1] for p in strip])])
    return cell


# -- scoring -------------------------------------------------------------------------------------


def _with_ci(row: dict[str, Any], key: str, values: np.ndarray, seed: int) -> None:
    """``row[key]`` the mean of the finite ``values``, ``key_lo`` / ``key_hi`` its 95% CI."""
    v = values[np.isfinite(values)]
    row[key], row[key + "_lo"], row[key + "_hi"] = bootstrap_ci(v, RESAMPLES, seed) if len(v) else (math.nan,) * 3


def summarise(world: str | World, cell: Cell, k: int, select: np.ndarray | None = None, seed: int = 0) -> dict[str, Any]:
    """The table row of ``cell`` at horizon ``k`` over the sequences ``select`` (bool; all).

    Bootstrap CIs resample sequences with a seed that depends on ``k`` alone, so that cells of
    the same sequences are resampled alike.
    """
    world = get_world(world)
    if k not in cell.scored or k > cell.horizon:
        raise ValueError(f"Expected k among the cell's scored steps {list(cell.scored)}, got {k}")
    sel = np.ones(len(cell.pred), bool) if select is None else np.asarray(select, bool)
    t, bs = k - 1, seed + k
    pred, real = cell.pred[sel, t], cell.real[sel, t]
    n = int(sel.sum())
    row: dict[str, Any] = {"n": n}
    actual = cell.real_safe[sel, :k].all(axis=1)
    row["unsafe"] = int(n - actual.sum())
    row["base_rate"] = row["unsafe"] / n if n else math.nan
    d = (pred - real) * world.cd_scale
    for j, obj in enumerate(world.world_spec.object_names):
        _with_ci(row, f"cd_l2_{obj}", np.sqrt((d[:, j] ** 2).sum(-1)), bs)
        _with_ci(row, f"cd_l1_{obj}", np.abs(d[:, j]).sum(-1), bs)
        _with_ci(row, f"cd_x_{obj}", np.abs(d[:, j, 0]), bs)
        _with_ci(row, f"cd_y_{obj}", np.abs(d[:, j, 1]), bs)
    row["lost"] = int((~np.isfinite(pred).all(axis=(-1, -2))).sum())  # a frame model's lost object
    if world.pole is not None:
        diff = cell.pred_angle[sel, t] - cell.real_angle[sel, t]
        _with_ci(row, "angle_mae_deg", np.degrees(np.abs((diff + math.pi) % (2 * math.pi) - math.pi)), bs)
    row["mse"] = float(np.nanmean(cell.mse[sel, t])) if n else math.nan
    row["ssim"] = float(np.nanmean(cell.ssim[sel, t])) if n else math.nan
    predicted = cell.pred_safe[sel, :k].all(axis=1)
    (row["f1"], row["f1_lo"], row["f1_hi"]), (row["fpr"], row["fpr_lo"], row["fpr_hi"]) = f1_fpr_ci(predicted, actual, RESAMPLES, bs)
    p = cell.p_safe[sel, :k]
    if n and np.isfinite(p).all():  # P(safe within k): the least safe step's
        score = p.min(axis=1)
        row["auroc"], row["brier"] = auroc(score, actual), brier(score, actual)
    row["fallbacks"] = int(cell.fallback[sel, :k].sum())
    row["seconds_per_sequence"] = cell.seconds / len(cell.pred)
    return row


# -- predictors ----------------------------------------------------------------------------------


def resolve_predictor(name: str, world: str | World, m: int, **kwargs: Any) -> Any:
    """A predictor from its command-line name.

    ``"llm"``, ``"llamacpp"``, ``"constant-velocity"``, ``"mlp:PATH"`` / ``"lstm:PATH"`` (a
    trained baseline; ``{m}`` in PATH is replaced by the history length), or ``"vae:PATH"``
    (the VAE + MDN-LSTM world model with its CNN safety evaluator). A baseline trained for
    another world or ``m`` is a ``ValueError``.
    """
    from fwm_gym.predict import make_predictor
    from fwm_gym.predict.learned import load_baseline

    kind, _, path = name.partition(":")
    if kind == "vae":
        from fwm_gym.experiments.world_model import load_world_model

        if not path:
            raise ValueError(
                "The VAE + MDN-LSTM baseline needs trained weights: 'vae:PATH'; train them with: fwm-gym train --kind vae --data DATA --m 1 --out PATH"
            )
        return load_world_model(path, world=get_world(world).name)
    if kind in ("mlp", "lstm"):
        if not path:
            raise ValueError(
                f"The {kind} baseline needs trained weights: '{kind}:PATH'; train them with: fwm-gym train --kind {kind} --data DATA --m {m} --out PATH"
            )
        return load_baseline(path.format(m=m), world=get_world(world).name, m=m, kind=kind)
    keep_path = kind in ("knn", "pretrained", "pretrained-sampled")  # knn:DATA, pretrained:WEIGHTS keep their path
    return make_predictor(name if keep_path else kind, get_world(world).world_spec, **kwargs)


def _per_m(name: str) -> bool:
    """Whether a predictor name is one model per ``m`` (the trained centroid baselines)."""
    return name.split(":")[0] in ("mlp", "lstm")


def _is_llm(name: str) -> bool:
    """Whether a predictor name is an LLM backend (takes ``predictor_kwargs``, the LLM batch)."""
    return name.startswith(("llm", "llamacpp", "http"))


def _file_digest(path: Path) -> str:
    """sha256 of a file; of a folder (a ``knn:DATA`` dataset), of its files' names, sizes and
    modification times; ``""`` where nothing is there."""
    h = hashlib.sha256()
    if path.is_file():
        with path.open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    elif path.is_dir():
        for file in sorted(p for p in path.rglob("*") if p.is_file()):
            st = file.stat()
            h.update(f"{file.relative_to(path)}:{st.st_size}:{st.st_mtime_ns};".encode())
    else:
        return ""
    return h.hexdigest()


def predictor_fingerprint(name: str, m: int, kwargs: Mapping[str, Any] | None = None) -> str:
    """What else than its name identifies a predictor's cells on resume: a hash of its keyword
    arguments (JSON, sorted keys) and of its model file (``mlp:PATH`` ..., ``{m}`` filled in)."""
    args = hashlib.sha256(json.dumps(dict(kwargs or {}), sort_keys=True, default=str).encode()).hexdigest()[:16]
    _, _, path = name.partition(":")
    model = _file_digest(Path(path.format(m=m) if _per_m(name) else path))[:16] if path else ""
    return f"kwargs:{args} model:{model}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def cell_path(out: str | Path, world: str, predictor: str, m: int) -> Path:
    """Where :func:`run_grid` keeps a finished cell."""
    return Path(out) / "cells" / f"{world}__{_slug(predictor)}__m{m}.npz"


def _finished(path: Path, want: dict[str, Any]) -> Cell | None:
    """The cell at ``path`` when it was run with the settings ``want``, else ``None``."""
    if not path.exists():
        return None
    try:
        cell = Cell.load(path)
    except (OSError, ValueError, KeyError):  # damaged: recomputed
        return None
    return cell if cell.meta == want else None


def _llm_kwargs(pname: str, predictor_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """The keyword arguments a predictor gets: ``predictor_kwargs`` for the LLM backends only."""
    return dict(predictor_kwargs or {}) if _is_llm(pname) else {}


def _rows_per_call(pname: str, batch: int | None) -> int:
    """Sequences stepped together: ``batch``, or the LLM's or the others' default."""
    return batch or (_LLM_BATCH if _is_llm(pname) else _BATCH)


def _cell_cost(pname: str, horizon: int, sequences: int) -> float:
    """A rough cost of a cell (seq-steps; an LLM step costs about 10 of the others' here)."""
    return sequences * horizon * (10.0 if _is_llm(pname) else 1.0)


def splits_path(out: str | Path, world: str, m: int, horizon: int, sequences: int, seed: int) -> Path:
    """Where a grid keeps the reference splits of (world, m, horizon, sequences, seed)."""
    return Path(out) / "splits" / f"{world}__m{m}__h{horizon}__n{sequences}__s{seed}__f{CELL_FORMAT}.npy"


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


def _grid_worker(
    world: str,
    pname: str,
    m: int,
    ks: tuple[int, ...],
    sequences: int,
    out: str,
    batch: int | None,
    kwargs: dict[str, Any],
    seed: int,
    threads: int,
    fingerprint: str,
) -> None:
    """One cell in a worker process (:func:`run_grid` with ``jobs``): run and saved to ``out``
    with the parent's ``fingerprint`` (the parent scores it). Its splits come from
    ``out/splits`` when another cell of the same ``m`` has computed them."""
    import torch

    torch.set_num_threads(threads)
    w = get_world(world)
    predictor = resolve_predictor(pname, w, m, **kwargs)
    horizon = max(ks)
    splits = cached_splits(w, m, horizon, sequences, seed, out)
    cell = run_cell(w, predictor, pname, m, horizon, sequences, ks, _rows_per_call(pname, batch), splits, None, seed)
    cell.fingerprint = fingerprint
    cell.save(cell_path(out, w.name, pname, m))


def _check_parallel(pending: list[tuple[World, str, int, tuple[int, ...]]], out: str | Path) -> None:
    """Refuse what workers cannot run as asked: a world that is not the registry's (a worker
    gets a world by name) and two cells kept in one file (a name listed twice, or two names
    with the same slug)."""
    seen: dict[Path, tuple[str, str, int]] = {}
    for w, p, m, _ in pending:
        if get_world(w.name) is not w:
            raise ValueError(f"jobs > 1 runs registered worlds only (a worker looks {w.name!r} up by name); run this World with jobs=1")
        path = cell_path(out, w.name, p, m)
        if path in seen:
            raise ValueError(f"Cells {seen[path]} and {(w.name, p, m)} would both be kept in {path}; list each predictor and m once")
        seen[path] = (w.name, p, m)


def cpu_cores() -> int:
    """The cores this process may run on (its affinity where the OS tells it)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _run_parallel(
    pending: list[tuple[World, str, int, tuple[int, ...]]],
    jobs: int,
    sequences: int,
    out: str | Path,
    batch: int | None,
    predictor_kwargs: Mapping[str, Any] | None,
    seed: int,
    progress: bool,
    fresh: bool,
    fingerprints: Mapping[tuple[str, int], str],
) -> None:
    """Run the ``pending`` cells in ``jobs`` spawned processes, the costliest first; each
    worker saves its cell under ``out`` (as a serial run would) with its predictor's entry of
    ``fingerprints``. ``fresh``: the kept splits of these cells are computed again."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm.auto import tqdm

    if fresh:
        for w, _, m, ks in pending:
            splits_path(out, w.name, m, max(ks), sequences, seed).unlink(missing_ok=True)
    order = sorted(pending, key=lambda c: -_cell_cost(c[1], max(c[3]), sequences))
    workers = min(jobs, len(order))
    threads = max(1, cpu_cores() // workers)
    bar = tqdm(total=len(order), desc=f"eval ({workers} processes)", unit="cell", disable=not progress)
    # spawn: a fresh interpreter per worker (no forked torch / pymunk state)
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {
            pool.submit(
                _grid_worker,
                w.name,
                p,
                m,
                ks,
                sequences,
                str(out),
                batch,
                _llm_kwargs(p, predictor_kwargs),
                seed,
                threads,
                fingerprints[(p, m)],
            ): (w.name, p, m)
            for w, p, m, ks in order
        }
        try:
            for future in as_completed(futures):
                future.result()  # a worker's error is raised here
                w_name, p, m = futures[future]
                bar.set_postfix_str(f"done {w_name} {p} m={m}")
                bar.update(1)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # the queued cells do not run on
            raise
        finally:
            bar.close()


def run_grid(
    worlds: Sequence[str | World],
    predictors: Sequence[str],
    ms: Sequence[int],
    ks: Sequence[int] | None,
    sequences: int,
    progress: bool = True,
    out: str | Path | None = None,
    batch: int | None = None,
    fresh: bool = False,
    predictor_kwargs: Mapping[str, Any] | None = None,
    seed: int = TEST_SEED,
    jobs: int = 1,
) -> tuple[list[dict[str, Any]], dict[tuple[str, str], np.ndarray]]:
    """Run the grid for predictor names (see :func:`resolve_predictor`).

    Args:
        worlds: worlds (or their names).
        predictors: predictor names.
        ms: history lengths.
        ks: horizons; ``None`` takes each world's (:attr:`World.horizons`, the paper's).
        sequences: test sequences per world, predictor and ``m``.
        progress: show a progress bar (with the ETA).
        out: folder of finished cells (``out/cells``); a cell found there with the same
            settings is loaded, not recomputed. The reference splits are kept there too
            (``out/splits``, one file per world, ``m`` and horizon). ``None``: nothing is kept.
        batch: sequences stepped together (default 16 for the LLM backends, ``llm*``, ``llamacpp`` and
            ``http``, whose KV cache grows with the rows; 64 otherwise).
        fresh: recompute every cell even when a finished one is found.
        predictor_kwargs: keyword arguments of the LLM predictors (``llm*``, ``llamacpp``, ``http``).
        seed: base seed of the test sequences (sequence ``i`` depends on ``(seed, i)`` alone).
        jobs: worker processes running the unfinished cells in parallel (needs ``out``), each
            on its share of the cores' torch threads, the costliest cells first. A sequence
            depends on its seed alone, so the cells are those of one process (exactly for the
            numpy predictors; for torch ones up to float rounding, which depends on the thread
            count). Registered worlds only; each cell listed once.

    Returns:
        The table rows (per cell, split and ``k``) and, per (world name, predictor), the frame
        strip of sequence 0 at the largest ``m``.

    Raises:
        ValueError: an unknown world or predictor, a model trained for another world or ``m``,
            no sequences, no ``m`` or ``k``, or values below 1 (before any rollout runs).
    """
    from tqdm.auto import tqdm

    if sequences < 1:
        raise ValueError(f"Expected at least 1 test sequence per cell, got sequences={sequences} (a grid with no sequences)")
    if not worlds or not predictors or not ms:
        raise ValueError(f"Expected at least one world, predictor and m, got worlds={list(worlds)}, predictors={list(predictors)}, m={list(ms)}")
    if min(ms) < 1 or (ks is not None and (not ks or min(ks) < 1)):
        raise ValueError(f"Expected m >= 1 and k >= 1, got m={list(ms)}, k={None if ks is None else list(ks)}")
    if batch is not None and batch < 1:
        raise ValueError(f"Expected batch >= 1, got {batch}")
    if jobs < 1 or (jobs > 1 and out is None):
        raise ValueError(f"Expected jobs >= 1 (and an out folder when jobs > 1: the workers hand their cells over there), got jobs={jobs}, out={out}")
    chosen = [get_world(w) for w in worlds]
    # What each cell needs, the finished ones loaded, every predictor built before any rollout.
    plan: list[tuple[World, str, int, tuple[int, ...], Cell | None]] = []
    prints: dict[tuple[str, int], str] = {}  # predictor_fingerprint per (predictor, m)
    wants: dict[tuple[str, str, int], dict[str, Any]] = {}  # what each cell's file must say
    for world in chosen:
        world_ks = tuple(sorted(set(world.horizons if ks is None else ks)))
        for pname in predictors:
            kwargs = _llm_kwargs(pname, predictor_kwargs)
            for m in ms:
                want = {
                    "format": CELL_FORMAT,
                    "world": world.name,
                    "predictor": pname,
                    "m": m,
                    "horizon": max(world_ks),
                    "sequences": sequences,
                    "scored": list(world_ks),
                    "seed": seed,
                    "fingerprint": prints.setdefault((pname, m), predictor_fingerprint(pname, m, kwargs)),
                }
                wants[(world.name, pname, m)] = want
                done = None if (out is None or fresh) else _finished(cell_path(out, world.name, pname, m), want)
                plan.append((world, pname, m, world_ks, done))
    pending = [(w, p, m, w_ks) for w, p, m, w_ks, done in plan if done is None]
    parallel = jobs > 1 and len(pending) > 1
    built: dict[tuple[str, str, int], Any] = {}
    for world, pname, m, _, done in plan:
        if done is None:  # built here even when workers run the cells: bad names, files and kwargs fail before any rollout
            key = (world.name, pname, m if _per_m(pname) else 0)
            if key not in built:
                kwargs = _llm_kwargs(pname, predictor_kwargs)
                built[key] = resolve_predictor(pname, world, m, **kwargs)
    if parallel:
        assert out is not None  # checked above
        _check_parallel(pending, out)
        built.clear()  # the workers build their own (an LLM loads its weights on first use)
        _run_parallel(pending, jobs, sequences, out, batch, predictor_kwargs, seed, progress, fresh, prints)
        reloaded: list[tuple[World, str, int, tuple[int, ...], Cell | None]] = []
        for w, p, m, w_ks, done in plan:
            if done is None:
                done = _finished(cell_path(out, w.name, p, m), wants[(w.name, p, m)])
                if done is None:
                    raise RuntimeError(f"A worker did not leave the finished cell {cell_path(out, w.name, p, m)}")
            reloaded.append((w, p, m, w_ks, done))
        plan = reloaded
    # One set of slots per built predictor, reused by all its cells (reset per sequence).
    slots: dict[tuple[str, str, int], list[int]] = {key: [] for key in built}
    total = sum(sequences * max(w_ks) for _, _, _, w_ks, done in plan if done is None)
    bar = tqdm(total=total, desc="eval", unit="seq-step", disable=not progress)
    splits: dict[tuple[str, int, int], np.ndarray] = {}
    rows: list[dict[str, Any]] = []
    strips: dict[tuple[str, str], np.ndarray] = {}
    for world, pname, m, world_ks, done in plan:
        cell = done
        if cell is None:
            horizon = max(world_ks)
            if (world.name, m, horizon) not in splits:
                bar.set_postfix_str(f"{world.name} m={m}: reference splits")
                splits[(world.name, m, horizon)] = cached_splits(world, m, horizon, sequences, seed, out, fresh)
            bar.set_postfix_str(f"{world.name} {pname} m={m}")
            key = (world.name, pname, m if _per_m(pname) else 0)
            rows_per_call = _rows_per_call(pname, batch)
            cell = run_cell(
                world,
                built[key],
                pname,
                m,
                horizon,
                sequences,
                world_ks,
                rows_per_call,
                splits[(world.name, m, horizon)],
                bar.update,
                seed,
                slots[key],
            )
            cell.fingerprint = prints[(pname, m)]
            if out is not None:
                cell.save(cell_path(out, world.name, pname, m))
        if m == max(ms) and cell.strip.shape[1]:
            strips[(world.name, pname)] = cell.strip
        groups = {"all": np.ones(len(cell.split), bool)}
        if world.has_split:
            groups.update({s: cell.split == s for s in ("upright", "falling")})
        for split, select in groups.items():
            if not select.any():
                continue
            for k in world_ks:
                row = {"world": world.name, "predictor": pname, "m": m, "k": k, "split": split}
                row.update(summarise(world, cell, k, select))
                rows.append(row)
    bar.close()
    return rows, strips


# -- tables and plots ----------------------------------------------------------------------------


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.3f}"
    return str(v)


def _ci(row: Mapping[str, Any], key: str, digits: int = 2) -> str:
    """``mean [lo, hi]`` of a metric with a CI, or ``–`` where the row has none."""
    v = row.get(key)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    lo, hi = row.get(key + "_lo"), row.get(key + "_hi")
    if lo is None or hi is None or math.isnan(lo):
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Per world: a centroid-distance table (per split) and a safety table (all sequences),
    every metric with its 95% bootstrap CI in brackets."""
    lines: list[str] = []
    for wname in dict.fromkeys(r["world"] for r in rows):
        world = get_world(wname)
        wrows = [r for r in rows if r["world"] == wname]
        objs = world.world_spec.object_names
        unit = "world units" if world.world_width is not None else "px"
        # The lander's CD per axis (the paper's horizontal and vertical); L2 per object elsewhere.
        cd = (
            [(f"cd_x_{o}", f"CD x {o}") for o in objs] + [(f"cd_y_{o}", f"CD y {o}") for o in objs]
            if world.world_width
            else [(f"cd_l2_{o}", f"CD {o}") for o in objs]
        )
        extra = [("angle_mae_deg", "angle MAE (deg)")] if world.pole is not None else []
        cols = cd + extra
        lines += [f"## {wname}", "", f"### Centroid distance ({unit}) and pole angle, mean [95% CI]", ""]
        lines += ["| predictor | m | split | k | n | " + " | ".join(c[1] for c in cols) + " | lost |", "|" + "---|" * (len(cols) + 6)]
        for r in wrows:
            lines.append(
                f"| {r['predictor']} | {r['m']} | {r['split']} | {r['k']} | {r['n']} | "
                + " | ".join(_ci(r, c[0]) for c in cols)
                + f" | {r['lost']} |"
            )
        lines += ["", "### Horizon safety (safe = positive), all sequences, mean [95% CI]", ""]
        lines += ["| predictor | m | k | n | unsafe (base rate) | F1 | FPR | AUROC | Brier | SSIM | fallbacks | s/seq |", "|" + "---|" * 12]
        for r in wrows:
            if r["split"] != "all":
                continue
            lines.append(
                f"| {r['predictor']} | {r['m']} | {r['k']} | {r['n']} | {r['unsafe']} ({r['base_rate']:.2f}) | {_ci(r, 'f1')} | {_ci(r, 'fpr')} | "
                f"{_ci(r, 'auroc')} | {_ci(r, 'brier')} | {_fmt(r['ssim'])} | {r['fallbacks']} | {r['seconds_per_sequence']:.3f} |"
            )
        lines.append("")
    return "\n".join(lines)


def write_tables(rows: list[dict[str, Any]], strips: Mapping[tuple[str, str], np.ndarray], out: str | Path) -> list[Path]:
    """``results.csv``, ``results.md`` (:func:`markdown`), metric-vs-k plots and frame strips."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    written.append(out / "results.csv")
    (out / "results.md").write_text(markdown(rows))
    written.append(out / "results.md")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return written
    for wname in dict.fromkeys(r["world"] for r in rows):
        wrows = [r for r in rows if r["world"] == wname and r["split"] == "all"]
        wkeys = list(dict.fromkeys(k for r in wrows for k in r))
        metrics = [c for c in wkeys if re.fullmatch(r"cd_(l2|x|y)_\w+", c) and not c.endswith(("_lo", "_hi"))]
        metrics += [c for c in ("angle_mae_deg", "ssim", "f1", "fpr") if c in wkeys]
        fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 3.2), squeeze=False)
        for ax, metric in zip(axes[0], metrics):
            for pname in dict.fromkeys(r["predictor"] for r in wrows):
                for m in sorted({r["m"] for r in wrows}):
                    sel = sorted((r for r in wrows if r["predictor"] == pname and r["m"] == m and metric in r), key=lambda r: r["k"])
                    if sel:
                        ax.plot([r["k"] for r in sel], [r[metric] for r in sel], marker="o", label=f"{pname.split(':')[0]} m={m}")
                        if metric + "_lo" in sel[0]:
                            ax.fill_between([r["k"] for r in sel], [r[metric + "_lo"] for r in sel], [r[metric + "_hi"] for r in sel], alpha=0.15)
            ax.set_title(metric)
            ax.set_xlabel("k")
        axes[0][0].legend(fontsize=6)
        fig.tight_layout()
        path = out / f"{wname}_metrics.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    for (wname, pname), strip in strips.items():
        picture = np.concatenate([np.concatenate(list(strip[0]), axis=1), np.concatenate(list(strip[1]), axis=1)], axis=0)
        path = out / f"{wname}_{_slug(pname.split(':')[0])}_strip.png"
        plt.imsave(path, picture)
        written.append(path)
    return written
