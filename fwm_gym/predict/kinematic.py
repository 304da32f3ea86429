"""Kinematic predictors: the zero-data baselines every table sits beside.

* ``frozen``: the last latent held (what a model that only copies gives);
* ``constant-velocity``: ``z_T + (z_T - z_{T-1})`` (also the guard's fallback);
* ``constant-acceleration``: ``z_T + v_T + (v_T - v_{T-1})`` with ``v_t = z_t - z_{t-1}``.

With too short a history each falls back to the next simpler one (no motion seen yet).

Example:
    >>> import numpy as np
    >>> req = PredictionRequest(("a",), np.array([[[0.0, 2.0]], [[1.0, 2.0]], [[3.0, 2.0]]]), [0, 1, 1], (10, 10))
    >>> [KinematicPredictor(kind).predict([req])[0].xy.tolist() for kind in KINDS]
    [[[3.0, 2.0]], [[5.0, 2.0]], [[6.0, 2.0]]]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest

__all__ = ["KINDS", "KinematicPredictor", "frozen", "constant_velocity", "constant_acceleration"]


def frozen(history: np.ndarray) -> np.ndarray:
    """``z_T``: nothing moves."""
    return np.array(history[-1], float)


def constant_velocity(history: np.ndarray) -> np.ndarray:
    """``z_T + (z_T - z_{T-1})``; with one step of history, ``z_T``."""
    history = np.asarray(history, float)
    if len(history) < 2:
        return frozen(history)
    return 2 * history[-1] - history[-2]


def constant_acceleration(history: np.ndarray) -> np.ndarray:
    """``z_T + v_T + (v_T - v_{T-1})``; with two steps of history, constant velocity."""
    history = np.asarray(history, float)
    if len(history) < 3:
        return constant_velocity(history)
    return 3 * history[-1] - 3 * history[-2] + history[-3]


KINDS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "frozen": frozen,
    "constant-velocity": constant_velocity,
    "constant-acceleration": constant_acceleration,
}


class KinematicPredictor(BasePredictor):
    """One of :data:`KINDS` as a :class:`~fwm_gym.predict.base.Predictor`.

    Args:
        kind: ``"frozen"``, ``"constant-velocity"`` or ``"constant-acceleration"``.
    """

    batched = True  # numpy on every row: a batch costs what its rows cost

    def __init__(self, kind: str = "constant-velocity"):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"Expected a kinematic predictor among {list(KINDS)}, got {kind!r}")
        self.kind = kind
        self._rule = KINDS[kind]

    def __repr__(self) -> str:
        return f"KinematicPredictor({self.kind!r})"

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        return [Prediction(self._rule(r.history), None, {"tokens_generated": 0}) for r in requests]
