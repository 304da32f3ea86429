"""One guard for every predictor: shape, finiteness, held coordinates, step bound, fallback.

Whatever a predictor answers (the LLM, a learned baseline, a kinematic rule, a user's own), the
imagined world only ever sees :func:`guarded`'s result: the predicted coordinates of a usable
answer, the held ones at their last value, and for an unusable answer the constant-velocity
guess with ``fallback="constant_velocity"`` and the reason in ``stats["problems"]``.

Example:
    >>> import numpy as np
    >>> req = PredictionRequest(("a",), [[[1.0, 5.0]], [[2.0, 5.0]]], [0, 0], (10, 10), predicted=[[True, False]], max_step=2.0)
    >>> guarded(req, Prediction(np.array([[2.5, 9.0]]))).xy.tolist()  # y is held
    [[2.5, 5.0]]
    >>> p = guarded(req, Prediction(np.array([[9.0, 5.0]])))  # 7 px in one step: unusable
    >>> p.xy.tolist(), p.fallback, p.stats["problems"]
    ([[3.0, 5.0]], 'constant_velocity', ['displacement of 7.0 px exceeds the 2.0 px bound'])
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from fwm_gym.predict.base import Prediction, PredictionRequest
from fwm_gym.predict.kinematic import constant_velocity

__all__ = ["guarded", "unusable", "hold"]

log = logging.getLogger(__name__)


def hold(request: PredictionRequest, xy: np.ndarray) -> np.ndarray:
    """``xy`` with the coordinates that are not predicted reset to their last value."""
    out = np.where(request.mask, xy, request.history[-1])
    return np.asarray(out, float)


def unusable(request: PredictionRequest, xy: Any) -> str | None:
    """Why ``xy`` cannot be the next latent of ``request`` (``None``: it can)."""
    arr = np.asarray(xy, float)
    n = len(request.names)
    if arr.shape != (n, 2):
        return f"expected ({n}, 2) centroids, got shape {arr.shape}"
    values = arr[request.mask]
    if not np.isfinite(values).all():
        return "non-finite predicted coordinate"
    step = float(np.abs(values - request.history[-1][request.mask]).max(initial=0.0))
    if step > request.max_step:
        return f"displacement of {step:.1f} px exceeds the {request.max_step:.1f} px bound"
    return None


def guarded(request: PredictionRequest, prediction: Prediction) -> Prediction:
    """The prediction the imagined world uses (see the module docstring)."""
    problem = unusable(request, prediction.xy)
    if problem is None:
        return Prediction(hold(request, np.asarray(prediction.xy, float)), prediction.fallback, prediction.stats)
    log.debug("answer replaced by constant velocity: %s", "; ".join([*prediction.stats.get("problems", []), problem]))  # counted
    stats = dict(prediction.stats)
    stats["problems"] = [*stats.get("problems", []), problem]
    return Prediction(hold(request, constant_velocity(request.history)), "constant_velocity", stats)
