"""Open-loop training of the dynamics model: the error of its own imagined rollouts.

Teacher-forced one-step training (:func:`fwm_gym.foundation.pretrain.training_batch`) shows the
model the exact history at every step, so an action's effect on the next displacement (about
0.1 px a step in a cart pole) is a sliver of its loss, and the model learns to ignore actions.
An imagined world runs open loop: after a reset of a few segmented frames the model reads its
own predictions, and an action's effect accumulates (a push held for ten steps moves a cart
about 12 px). This phase rolls the model out from ``m`` noisy observed rows for ``horizon``
steps on the scene's own actions, feeding its mean predictions back as imagined rows (with
gradients through them), and penalises the distance of every imagined position from the exact
one, in units of the scene's typical motion (so that fast scenes do not outweigh slow ones).

Example:
    >>> from fwm_gym.foundation.universe import generate
    >>> from fwm_gym.foundation.model import DynamicsTransformer, ModelConfig
    >>> model = DynamicsTransformer(ModelConfig(d_model=32, heads=2, layers=1))
    >>> batch = rollout_batch(generate(4, steps=20, seed=0), np.arange(4), np.random.default_rng(0), model.config, 4, 6)
    >>> losses = rollout_losses(model, batch)
    >>> bool(losses["model"] > 0), sorted(losses)
    (True, ['constant_velocity', 'model', 'positions'])
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.batches import action_codes
from fwm_gym.foundation.config import ModelConfig
from fwm_gym.foundation.model import _SIZE_SCALE, MOTION_SCALE, OBJECT_FEATURES, DynamicsTransformer, object_features

__all__ = ["rollout_batch", "rollout_losses"]

_MIN_SCALE = 0.1  # px a step: the smallest typical motion a window's errors are measured in


def rollout_batch(
    universe: Any, idx: np.ndarray, rng: np.random.Generator, config: ModelConfig, observed: int, horizon: int
) -> dict[str, torch.Tensor]:
    """Windows of ``observed + horizon`` steps of the scenes ``idx``: the first ``observed`` rows
    noisy (as segmented), the exact positions of the next ``horizon`` as targets."""
    length = observed + horizon
    if length > min(config.context, universe.xy.shape[1]):
        raise ValueError(f"observed + horizon = {length} exceeds the context ({config.context}) or the scenes' {universe.xy.shape[1]} steps")
    offsets = rng.integers(0, universe.xy.shape[1] - length + 1, size=len(idx))
    t = offsets[:, None] + np.arange(length)[None]
    noisy = universe.xy[idx[:, None], t[:, :observed]].astype(float)
    clean = universe.clean[idx[:, None], t].astype(float)
    feats, ref, _ = object_features(noisy, np.ones((len(idx), observed), bool), universe.frame_size[idx])
    last = ref[:, -1]  # (B, K, 2) where each object was last seen
    slots = np.arange(config.max_objects)[None] < universe.n_objects[idx][:, None]
    future = clean[:, observed:]
    valid = slots & np.isfinite(last).all(-1) & np.isfinite(future).all((-1, -3))
    steps = np.linalg.norm(np.diff(clean, axis=1), axis=-1)  # (B, length - 1, K)
    counted = np.broadcast_to(valid[:, None], steps.shape)
    typical = np.where(counted, np.nan_to_num(steps), 0.0).sum((1, 2)) / np.maximum(counted.sum((1, 2)), 1)
    scale = np.maximum(typical, _MIN_SCALE)
    wh = universe.frame_size[idx][:, ::-1].astype(np.float32)
    return {
        "features": torch.from_numpy(feats),
        "actions": torch.from_numpy(action_codes(universe, idx, offsets, length - 1, config)),
        "last": torch.from_numpy(np.nan_to_num(last).astype(np.float32)),
        "last_motion": torch.from_numpy(feats[:, -1, :, 5:7] * MOTION_SCALE),
        "future": torch.from_numpy(np.nan_to_num(future).astype(np.float32)),
        "slots": torch.from_numpy(slots),
        "valid": torch.from_numpy(valid),
        "scale": torch.from_numpy(scale.astype(np.float32)),
        "wh": torch.from_numpy(wh),
    }


def _row(pos: torch.Tensor, prev: torch.Tensor, wh: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``(B, K, F)`` features of an imagined row at ``pos`` (the object at ``prev`` the step before),
    as :func:`~fwm_gym.foundation.model.object_features` writes them, differentiably."""
    v = valid[..., None].float()
    size = wh[:, None, :].expand_as(pos)
    motion = ((pos - prev) / MOTION_SCALE).clamp(-10.0, 10.0)
    row = torch.cat([v, torch.zeros_like(v), v, (pos / size - 0.5) * v, motion * v, size / _SIZE_SCALE], dim=-1)
    assert row.shape[-1] == OBJECT_FEATURES
    return row


def rollout_losses(model: DynamicsTransformer, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The mean distance of the imagined positions from the exact ones over the horizon, in
    units of each window's typical motion: the model's (``"model"``, differentiable) and
    constant velocity's (``"constant_velocity"``, the reference); and the model's imagined
    positions ``(B, horizon, K, 2)`` (``"positions"``)."""
    features, actions, valid = batch["features"], batch["actions"], batch["valid"]
    b, m = features.shape[:2]
    horizon = batch["future"].shape[1]
    times = torch.ones(b, m + horizon - 1, dtype=torch.bool, device=features.device)
    rows = [features]
    prev = batch["last"]
    errors, cv_errors, positions = [], [], []
    cv = batch["last"]
    for h in range(horizon):
        x = torch.cat(rows, dim=1)
        mean, _ = model(x, actions[:, : m + h], batch["slots"], times[:, : m + h])
        pos = prev + mean[:, -1]
        cv = cv + batch["last_motion"]
        target = batch["future"][:, h]
        positions.append(pos)
        errors.append((((pos - target) ** 2).sum(-1) + 1e-6).sqrt())
        cv_errors.append(((cv - target) ** 2).sum(-1).sqrt())
        rows.append(_row(pos, prev, batch["wh"], valid)[:, None])
        prev = pos
    w = valid.float()[:, None] / batch["scale"][:, None, None]  # (B, 1, K)
    n = (valid.float().sum() * horizon).clamp(min=1)
    return {
        "model": (torch.stack(errors, 1) * w).sum() / n,
        "constant_velocity": (torch.stack(cv_errors, 1) * w).sum() / n,
        "positions": torch.stack(positions, 1),
    }
