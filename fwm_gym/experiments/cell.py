"""One cell of the closed-loop grid (world, predictor, ``m``): its per-step records, and where
a grid keeps finished cells and reference splits so that it resumes.

A cell's file is ``out/cells/{world}__{predictor}__m{m}.npz``: its arrays and a JSON ``meta``
of the settings that made it (:attr:`Cell.meta`); a file whose settings differ from what is
asked is run again, never reused.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CELL_FORMAT", "TEST_SEED", "Cell", "cell_path", "finished_cell", "slug", "splits_path"]

TEST_SEED = 10_000
# 2: real and frame-model centroids coverage-weighted (as the imagined ones); the predictor's
# fingerprint in the metadata.
CELL_FORMAT = 2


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


def slug(text: str) -> str:
    """``text`` with every run of characters other than letters, digits, ``_.-`` made one ``_``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_")


def cell_path(out: str | Path, world: str, predictor: str, m: int) -> Path:
    """Where :func:`run_grid` keeps a finished cell."""
    return Path(out) / "cells" / f"{world}__{slug(predictor)}__m{m}.npz"


def finished_cell(path: Path, want: dict[str, Any]) -> Cell | None:
    """The cell at ``path`` when it was run with the settings ``want``, else ``None``."""
    if not path.exists():
        return None
    try:
        cell = Cell.load(path)
    except (OSError, ValueError, KeyError):  # damaged: recomputed
        return None
    return cell if cell.meta == want else None


def splits_path(out: str | Path, world: str, m: int, horizon: int, sequences: int, seed: int) -> Path:
    """Where a grid keeps the reference splits of (world, m, horizon, sequences, seed)."""
    return Path(out) / "splits" / f"{world}__m{m}__h{horizon}__n{sequences}__s{seed}__f{CELL_FORMAT}.npy"
