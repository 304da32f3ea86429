"""Adapting the pretrained dynamics model to one world's recorded sequences (``fwm-gym finetune
--predictor pretrained``).

The real sequences (segmented centroids and actions, from ``fwm-gym collect``) become windows
as the universe's scenes do (:func:`fwm_gym.foundation.batches.training_batch`), with one
difference: a real sequence has no exact centroids, so the target is the next segmented
centroid and the rows after a window's cut are the segmented ones, flagged imagined. Training
starts from the given weights with a small learning rate, holds out a share of the sequences,
and keeps the weights of the best validation loss.

Of the pretrained experts (:class:`~fwm_gym.predict.experts.ExpertsPredictor`), the one adapted
is the one under which the recorded sequences are likeliest (:func:`likeliest_expert`): the
experts' choice from four rows reads the layout, a world's recorded sequences score how the
objects move (on 20 sequences of each shipped world it named the right kind of expert, by a
few hundredths of a nat on the landers).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.batches import teacher_forced_losses, training_batch
from fwm_gym.foundation.checkpoint import load_model
from fwm_gym.foundation.model import EVIDENCE_Z_CAP, DynamicsTransformer
from fwm_gym.predict.experts import expert_files

__all__ = ["AdaptConfig", "RealSequences", "adapt", "likeliest_expert", "sequences_nll"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AdaptConfig:
    """How the model is adapted.

    Attributes:
        steps: optimiser steps (at most; the best validation loss is kept).
        batch: windows per step.
        lr: AdamW's learning rate (constant).
        val_frac: the share of sequences held out.
        eval_every: steps between validations.
        imagined_fraction: the share of windows cut into observed and imagined rows.
        seed: split, batches.
    """

    steps: int = 300
    batch: int = 32
    lr: float = 3e-4
    val_frac: float = 0.1
    eval_every: int = 50
    imagined_fraction: float = 0.7
    seed: int = 0


@dataclass
class RealSequences:
    """One world's sequences in the layout :func:`~fwm_gym.foundation.batches.training_batch`
    reads (``clean`` is the segmented ``xy`` itself: there are no exact centroids)."""

    xy: np.ndarray
    clean: np.ndarray
    n_objects: np.ndarray
    discrete: np.ndarray
    continuous: np.ndarray
    is_discrete: np.ndarray
    frame_size: np.ndarray

    @classmethod
    def from_arrays(cls, latents: np.ndarray, actions: np.ndarray, frame_size: tuple[int, int], max_objects: int) -> RealSequences:
        """``latents`` ``(N, T, n, 2)`` pixels and discrete ``actions`` ``(N, T)``.

        Raises:
            ValueError: more objects than ``max_objects``, or actions that are not integers.
        """
        latents = np.asarray(latents, float)
        n, t, k, _ = latents.shape
        if k > max_objects:
            raise ValueError(f"The pretrained model was trained for at most {max_objects} objects, the sequences have {k}")
        actions = np.asarray(actions)
        if not np.issubdtype(actions.dtype, np.integer) or actions.shape != (n, t):
            raise ValueError(f"Expected integer actions of shape ({n}, {t}), got {actions.dtype} {actions.shape}")
        xy = np.full((n, t, max_objects, 2), np.nan, np.float32)
        xy[:, :, :k] = latents
        return cls(
            xy=xy,
            clean=xy,
            n_objects=np.full(n, k, np.int64),
            discrete=actions.astype(np.int64),
            continuous=np.zeros((n, t, 3), np.float32),
            is_discrete=np.ones(n, bool),
            frame_size=np.tile(np.asarray(frame_size, np.int64), (n, 1)),
        )

    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[tuple[np.ndarray, Sequence[Any]]],
        length: int,
        frame_size: tuple[int, int],
        max_objects: int,
        stride: int | None = None,
    ) -> RealSequences:
        """Windows of ``length`` frames cut from whole episodes of any length (e.g. a shield's,
        :meth:`~fwm_gym.gym.episode.EpisodeRecord.recorded`): each episode ``(xy (T, n, 2),
        the T - 1 discrete actions between its frames)`` gives a window every ``stride``
        frames (default: ``length // 2``) and one more that ends at its last frame. A window
        with an object not seen (NaN) is left out, and so is an episode shorter than ``length``.

        Raises:
            ValueError: no window at all, actions that do not fit their frames or are not
                indices, or what :meth:`from_arrays` refuses.
        """
        if length < 2:
            raise ValueError(f"Expected windows of at least 2 frames, got {length}")
        stride = max(1, length // 2) if stride is None else int(stride)
        if stride < 1:
            raise ValueError(f"Expected a stride >= 1, got {stride}")
        windows, acts = [], []
        for xy, taken in episodes:
            xy = np.asarray(xy, float)
            if len(taken) != len(xy) - 1:
                raise ValueError(f"An episode of {len(xy)} frames has {len(taken)} actions; expected {len(xy) - 1}")
            if not all(np.ndim(a) == 0 and float(a) == int(a) for a in taken):
                raise ValueError("Only episodes of discrete actions can be adapted on (the real sequences' actions are indices)")
            actions = np.array([*(int(a) for a in taken), 0])  # the last frame's action is never read
            starts = list(range(0, len(xy) - length + 1, stride))
            if starts and starts[-1] != len(xy) - length:
                starts.append(len(xy) - length)
            for a in starts:
                if np.isfinite(xy[a : a + length]).all():
                    windows.append(xy[a : a + length])
                    acts.append(actions[a : a + length])
        if not windows:
            raise ValueError(f"No window of {length} frames with every object seen in {len(episodes)} episode(s)")
        return cls.from_arrays(np.stack(windows), np.stack(acts), frame_size, max_objects)

    def subset(self, idx: np.ndarray) -> RealSequences:
        return RealSequences(**{k: v[idx] for k, v in vars(self).items()})

    def __len__(self) -> int:
        return len(self.xy)


def _val_loss(model: DynamicsTransformer, val: RealSequences, config: AdaptConfig, z_cap: float | None = None) -> float:
    rng = np.random.default_rng(config.seed + 1)  # the same windows at every validation
    model.eval()
    with torch.inference_mode():
        batch = training_batch(val, np.arange(len(val)), rng, model.config, config.imagined_fraction)
        loss = float(teacher_forced_losses(model, batch, z_cap=z_cap)[0])
    model.train()
    return loss


def sequences_nll(sequences: RealSequences, weights: str | Path | None = None, seed: int = 0) -> float:
    """The mean one-step Gaussian NLL per coordinate of ``sequences`` under the model at
    ``weights`` (default: the shipped one), teacher-forced on the real rows alone (no row flagged
    imagined), each error counted as at most :data:`~fwm_gym.foundation.model.EVIDENCE_Z_CAP`
    standard deviations: the evidence for a model, which experts are told apart by on a world's
    data. One window of ``context`` frames of each sequence (drawn from ``seed``), the same
    windows for every model."""
    model, _ = load_model(weights)
    return _val_loss(model, sequences, AdaptConfig(imagined_fraction=0.0, seed=seed), z_cap=EVIDENCE_Z_CAP)


def likeliest_expert(sequences: RealSequences, weights: str | Path | Sequence[str | Path] | None = None) -> tuple[Path, dict[str, float]]:
    """The expert (of a folder, or the files given; default: the shipped ones) under which a
    world's recorded ``sequences`` are likeliest, and every expert's mean one-step NLL of them
    (:func:`sequences_nll`; by name): the expert to adapt (``fwm-gym finetune --predictor
    pretrained-experts``)."""
    files = expert_files(weights)
    if not files:
        raise ValueError(f"No expert weights in {weights!r}")
    nll = {f.stem: sequences_nll(sequences, f) for f in files}
    best = min(range(len(files)), key=lambda i: nll[files[i].stem])  # the first of equal ones
    return files[best], nll


def adapt(
    sequences: RealSequences,
    out: str | Path,
    weights: str | Path | None = None,
    config: AdaptConfig | None = None,
    world: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Fine-tune the model at ``weights`` (default: the shipped ones) on ``sequences``; writes
    ``out`` (a ``.pt`` file loadable as ``pretrained:OUT``) and returns its record."""
    config = config or AdaptConfig()
    model, meta = load_model(weights)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(sequences))
    n_val = int(round(config.val_frac * len(sequences)))
    if len(sequences) - n_val < 1:
        raise ValueError(f"Expected at least one training sequence, got {len(sequences)} sequences with val_frac={config.val_frac}")
    train, val = sequences.subset(order[n_val:]), sequences.subset(order[:n_val]) if n_val else None
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=0.0)
    base = best = _val_loss(model, val, config) if val is not None else None
    best_state = {k: v.clone() for k, v in model.state_dict().items()}
    from tqdm.auto import trange

    t0 = time.perf_counter()
    for step in trange(config.steps, desc="finetune pretrained", disable=not progress):
        idx = rng.integers(0, len(train), size=config.batch)
        nll = teacher_forced_losses(model, training_batch(train, idx, rng, model.config, config.imagined_fraction))[0]
        opt.zero_grad(set_to_none=True)
        nll.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if val is not None and ((step + 1) % config.eval_every == 0 or step + 1 == config.steps):
            loss = _val_loss(model, val, config)
            if best is None or loss < best:
                best, best_state = loss, {k: v.clone() for k, v in model.state_dict().items()}
    if val is None:
        best_state = model.state_dict()
    record = {
        "adapted_from": str(weights) if weights is not None else "shipped",
        "world": world,
        "sequences": {"train": len(train), "val": n_val},
        "config": asdict(config),
        "base_val_nll": base,
        "best_val_nll": best,
        "train_seconds": time.perf_counter() - t0,
        "pretrain": meta.get("recipe"),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    record = json.loads(json.dumps(record, default=float))
    torch.save({"format": 1, "config": model.config.to_dict(), "state_dict": best_state, "meta": record}, out)
    return record
