"""Teacher-forced training batches of the universe and their losses.

:func:`training_batch` takes windows of ``context`` steps from scenes at random offsets and cuts
each at a random step: the rows before the cut are the noisy observed centroids (flagged real),
the rows from the cut on are the exact ones (flagged imagined), as in an imagined rollout, where
the model reads its own smooth predictions after the reset's segmented frames. The target of
every token is the object's exact next position; :func:`teacher_forced_losses` is the Gaussian
negative log-likelihood of the predicted displacement (with the squared errors of the mean and
of constant velocity beside it). Pretraining (:mod:`fwm_gym.foundation.pretrain`) and adaptation
(:mod:`fwm_gym.foundation.adapt`) both train on them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.config import ModelConfig
from fwm_gym.foundation.model import MOTION_SCALE, DynamicsTransformer, object_features

__all__ = ["action_codes", "training_batch", "teacher_forced_losses"]


def action_codes(universe: Any, idx: np.ndarray, offsets: np.ndarray, length: int, config: ModelConfig) -> np.ndarray:
    """``(B, length, A)`` action encodings of windows (see :func:`fwm_gym.foundation.model.action_features`)."""
    t = offsets[:, None] + np.arange(length)[None]
    disc = universe.discrete[idx[:, None], t]
    cont = universe.continuous[idx[:, None], t]
    is_disc = universe.is_discrete[idx][:, None]
    out = np.zeros((len(idx), length, config.action_features), np.float32)
    b, s = np.nonzero(is_disc & (disc >= 0))
    out[b, s, disc[b, s]] = 1.0
    out[b, s, -1] = 1.0
    dims = min(cont.shape[-1], config.max_action_dims)
    out[..., config.max_actions : config.max_actions + dims] = np.where(is_disc[..., None], 0.0, cont[..., :dims])
    return out


def training_batch(
    universe: Any, idx: np.ndarray, rng: np.random.Generator, config: ModelConfig, imagined_fraction: float
) -> dict[str, torch.Tensor]:
    """Windows of ``config.context`` steps of the scenes ``idx`` as model inputs and targets."""
    length = min(config.context, universe.xy.shape[1])
    offsets = rng.integers(0, universe.xy.shape[1] - length + 1, size=len(idx))
    t = offsets[:, None] + np.arange(length)[None]
    noisy = universe.xy[idx[:, None], t].astype(float)
    clean = universe.clean[idx[:, None], t].astype(float)
    cut = np.where(rng.random(len(idx)) < imagined_fraction, rng.integers(1, length, size=len(idx)), length)
    observed = np.arange(length)[None] < cut[:, None]
    xy = np.where(observed[..., None, None], noisy, clean)
    feats, ref, _ = object_features(xy, observed, universe.frame_size[idx])
    target = clean[:, 1:] - ref[:, :-1]
    slots = np.arange(config.max_objects)[None] < universe.n_objects[idx][:, None]
    mask = np.isfinite(target).all(-1) & slots[:, None]
    return {
        "features": torch.from_numpy(feats),
        "actions": torch.from_numpy(action_codes(universe, idx, offsets, length, config)),
        "slots": torch.from_numpy(slots),
        "times": torch.ones(len(idx), length, dtype=torch.bool),
        "target": torch.from_numpy(np.nan_to_num(target).astype(np.float32)),
        "mask": torch.from_numpy(mask),
    }


def teacher_forced_losses(model: DynamicsTransformer, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Gaussian NLL, squared error of the mean, squared error of constant velocity) per coordinate."""
    mean, std = model(batch["features"], batch["actions"], batch["slots"], batch["times"])
    mean, std = mean[:, :-1], std[:, :-1]
    y, m = batch["target"], batch["mask"][..., None].expand_as(batch["target"]).float()
    n = m.sum().clamp(min=1)
    nll = ((0.5 * ((y - mean) / std) ** 2 + torch.log(std)) * m).sum() / n
    mse = (((y - mean) ** 2) * m).sum() / n
    cv = batch["features"][:, :-1, :, 5:7] * MOTION_SCALE  # the last motion, px
    cv_mse = (((y - cv) ** 2) * m).sum() / n
    return nll, mse, cv_mse
