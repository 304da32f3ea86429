"""A cell's table row at a horizon ``k``: centroid distances, the pole's angle, frame scores and
horizon safety, each with a 95% bootstrap CI over sequences (:mod:`fwm_gym.experiments.stats`).

Centroid distance per object is L2, L1 and per axis (``x`` horizontal, ``y`` vertical), in world
units where the world has a ``world_width`` and pixels otherwise. Horizon safety ("safe"
positive) is F1 / FPR of the verdict "every step up to ``k`` safe" against the ground-truth
labels, with AUROC and Brier score where the predictor gives a probability of safety; the base
rate is the fraction of sequences unsafe within ``k``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fwm_gym.experiments.cell import Cell
from fwm_gym.experiments.stats import RESAMPLES, auroc, bootstrap_ci, brier, f1_fpr_ci
from fwm_gym.world.worlds import World, get_world

__all__ = ["summarise"]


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
