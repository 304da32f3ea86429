"""Teacher-forced training batches of the universe and their losses.

:func:`training_batch` takes windows of ``context`` steps from scenes at random offsets and cuts
each at a random step: the rows before the cut are the noisy observed centroids (flagged real),
the rows from the cut on are the exact ones (flagged imagined), as in an imagined rollout, where
the model reads its own smooth predictions after the reset's segmented frames. The target of
every token is the object's exact next position; :func:`teacher_forced_losses` is the Gaussian
negative log-likelihood of the predicted displacement (with the squared errors of the mean and
of constant velocity beside it). Pretraining (:mod:`fwm_gym.foundation.pretrain`) and adaptation
(:mod:`fwm_gym.foundation.adapt`) both train on them.

:func:`branch_batch` and :func:`branch_losses` train on a universe's counterfactual branches
(``generate(..., branches=B)``): one history, then the next step under every action. The
differences between the branches' targets are an action's effect from one state, exact and free
of the history's noise and of any policy's habits; the loss is the model's error on them
relative to their size (1: the model ignores the action, 0: it predicts every effect).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fwm_gym.foundation.config import ModelConfig
from fwm_gym.foundation.model import MOTION_SCALE, DynamicsTransformer, object_features

__all__ = ["action_codes", "branch_batch", "branch_effects", "branch_losses", "training_batch", "teacher_forced_losses"]

BRANCH_EPS = 0.02
"""px: an effect this small counts as none in :func:`branch_losses`'s relative error."""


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


def _cut_rows(universe: Any, idx: np.ndarray, t: np.ndarray, rng: np.random.Generator, imagined_fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``t`` (``(B, L)`` steps) of the scenes ``idx``: noisy before a random cut (in a share
    ``imagined_fraction`` of the windows), exact from it on; and the observed flags."""
    length = t.shape[1]
    noisy = universe.xy[idx[:, None], t].astype(float)
    clean = universe.clean[idx[:, None], t].astype(float)
    cut = np.where(rng.random(len(idx)) < imagined_fraction, rng.integers(1, length, size=len(idx)) if length > 1 else 1, length)
    observed = np.arange(length)[None] < cut[:, None]
    return np.where(observed[..., None, None], noisy, clean), observed


def branch_batch(
    universe: Any, idx: np.ndarray, rng: np.random.Generator, config: ModelConfig, imagined_fraction: float, length: int
) -> dict[str, torch.Tensor] | None:
    """Histories of ``length`` rows ending at a branch step of each scene ``idx`` (one drawn per
    scene among those late enough; scenes without one are left out), each repeated once per
    alternative action with that action as the last; None when no scene has a branch."""
    times = universe.branch_t[idx]
    ok = times >= length - 1
    keep = ok.any(1)
    if not keep.any():
        return None
    idx, ok, times = idx[keep], ok[keep], times[keep]
    pick = np.array([rng.choice(np.flatnonzero(row)) for row in ok])
    end = times[np.arange(len(idx)), pick]
    t = end[:, None] - length + 1 + np.arange(length)[None]
    xy, observed = _cut_rows(universe, idx, t, rng, imagined_fraction)
    feats, ref, _ = object_features(xy, observed, universe.frame_size[idx])
    codes = action_codes(universe, idx, t[:, 0], length, config)
    nxt = universe.branch_next[idx, pick].astype(float)  # (B, 8, K, 2)
    disc, cont = universe.branch_discrete[idx, pick], universe.branch_continuous[idx, pick]
    is_disc = universe.is_discrete[idx]
    alive = np.where(is_disc[:, None], disc >= 0, np.isfinite(nxt).any((-1, -2)))
    rows, alt = np.nonzero(alive)
    last = np.zeros((len(rows), config.action_features), np.float32)
    d = rows[is_disc[rows]], alt[is_disc[rows]]
    last[np.flatnonzero(is_disc[rows]), disc[d]] = 1.0
    last[is_disc[rows], -1] = 1.0
    dims = min(cont.shape[-1], config.max_action_dims)
    last[~is_disc[rows], config.max_actions : config.max_actions + dims] = cont[rows, alt][~is_disc[rows], :dims]
    actions = codes[rows].copy()
    actions[:, -1] = last
    target = nxt[rows, alt] - ref[rows, -1]
    slots = np.arange(config.max_objects)[None] < universe.n_objects[idx][rows][:, None]
    return {
        "features": torch.from_numpy(feats[rows]),
        "actions": torch.from_numpy(actions),
        "slots": torch.from_numpy(slots),
        "times": torch.ones(len(rows), length, dtype=torch.bool),
        "target": torch.from_numpy(np.nan_to_num(target).astype(np.float32)),
        "mask": torch.from_numpy(np.isfinite(target).all(-1) & slots),
        "group": torch.from_numpy(rows.astype(np.int64)),
    }


def branch_effects(mean: torch.Tensor, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """The predicted and exact action effects of a :func:`branch_batch`: the next displacements
    ``mean`` ``(R, K, 2)`` and the targets, each centred on its history's mean over the
    alternatives (zero where masked)."""
    y, m, g = batch["target"], batch["mask"][..., None].to(mean.dtype), batch["group"]
    groups = int(g.max()) + 1
    count = torch.zeros(groups, device=y.device, dtype=y.dtype).index_add_(0, g, torch.ones_like(g, dtype=y.dtype))[:, None, None]

    def centred(x: torch.Tensor) -> torch.Tensor:
        total = torch.zeros(groups, *x.shape[1:], device=x.device, dtype=x.dtype).index_add_(0, g, x * m)
        return (x - (total / count)[g]) * m

    return centred(mean), centred(y)


def branch_losses(model: DynamicsTransformer, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Gaussian NLL of every branch's next displacement, the error of the predicted effects
    relative to the exact ones, that error for an action-blind model): per history, the
    predictions and targets are centred on their mean over the alternatives, and
    ``sum |pred - target|^2 / (sum |target|^2 + n eps^2)`` (:data:`BRANCH_EPS`) is averaged over
    the histories (a blind model's error is below 1 where the effects are near ``eps``)."""
    mean, std = model(batch["features"], batch["actions"], batch["slots"], batch["times"])
    mean, std = mean[:, -1], std[:, -1]
    y, m = batch["target"], batch["mask"][..., None].float()
    nll = ((0.5 * ((y - mean) / std) ** 2 + torch.log(std)) * m).sum() / (m.sum() * 2).clamp(min=1)
    dp, dt = branch_effects(mean, batch)
    g = batch["group"]
    groups = int(g.max()) + 1
    num = torch.zeros(groups, device=y.device).index_add_(0, g, ((dp - dt) ** 2).sum((1, 2)))
    den = torch.zeros(groups, device=y.device).index_add_(0, g, (dt**2).sum((1, 2)) + m.sum((1, 2)) * BRANCH_EPS**2)
    den = den.clamp(min=1e-12)
    blind = torch.zeros(groups, device=y.device).index_add_(0, g, (dt**2).sum((1, 2)))
    return nll, (num / den).mean(), (blind / den).mean().detach()


def training_batch(
    universe: Any, idx: np.ndarray, rng: np.random.Generator, config: ModelConfig, imagined_fraction: float
) -> dict[str, torch.Tensor]:
    """Windows of ``config.context`` steps of the scenes ``idx`` as model inputs and targets."""
    length = min(config.context, universe.xy.shape[1])
    offsets = rng.integers(0, universe.xy.shape[1] - length + 1, size=len(idx))
    t = offsets[:, None] + np.arange(length)[None]
    clean = universe.clean[idx[:, None], t].astype(float)
    xy, observed = _cut_rows(universe, idx, t, rng, imagined_fraction)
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


def teacher_forced_losses(
    model: DynamicsTransformer, batch: dict[str, torch.Tensor], z_cap: float | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(Gaussian NLL, squared error of the mean, squared error of constant velocity) per
    coordinate; with ``z_cap``, a coordinate's error counts as at most that many standard
    deviations in the NLL (:data:`~fwm_gym.foundation.model.EVIDENCE_Z_CAP`)."""
    mean, std = model(batch["features"], batch["actions"], batch["slots"], batch["times"])
    mean, std = mean[:, :-1], std[:, :-1]
    y, m = batch["target"], batch["mask"][..., None].expand_as(batch["target"]).float()
    n = m.sum().clamp(min=1)
    z = (y - mean) / std
    if z_cap is not None:
        z = z.clamp(-z_cap, z_cap)
    nll = ((0.5 * z**2 + torch.log(std)) * m).sum() / n
    mse = (((y - mean) ** 2) * m).sum() / n
    cv = batch["features"][:, :-1, :, 5:7] * MOTION_SCALE  # the last motion, px
    cv_mse = (((y - cv) ** 2) * m).sum() / n
    return nll, mse, cv_mse
