"""Constant velocity: the zero-shot, LLM-free baseline (and the LLM predictor's last fallback)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fwm_gym.predict.base import Prediction, PredictionRequest

__all__ = ["ConstantVelocityPredictor", "constant_velocity"]


def constant_velocity(history: np.ndarray) -> np.ndarray:
    """``z_T + (z_T - z_{T-1})``; with one step of history, ``z_T`` (no motion seen yet)."""
    history = np.asarray(history, float)
    if len(history) < 2:
        return history[-1].copy()
    return 2 * history[-1] - history[-2]


class ConstantVelocityPredictor:
    """Each object keeps moving by its last displacement.

    Example:
        >>> import numpy as np
        >>> req = PredictionRequest(("a",), np.array([[[1.0, 2.0]], [[2.0, 2.5]]]), [0, 1], (10, 10))
        >>> ConstantVelocityPredictor().predict([req])[0].xy.tolist()
        [[3.0, 3.0]]
    """

    def reset(self, slot: int, seed: int | None) -> None:
        """Deterministic: nothing to reseed."""

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        return [Prediction(constant_velocity(r.history), None, {"tokens_generated": 0}) for r in requests]
