"""Kinematic predictors: the zero-data baselines every table sits beside.

* ``frozen``: the last latent held (what a model that only copies gives);
* ``constant-velocity``: ``z_T + (z_T - z_{T-1})`` (also the guard's fallback);
* ``constant-acceleration``: ``z_T + v_T + (v_T - v_{T-1})`` with ``v_t = z_t - z_{t-1}``;
* ``linear-fit``: the least-squares line through the last :data:`FIT_WINDOW` latents, one step
  on (:func:`fwm_gym.pipeline.latent.fit_line`): constant velocity with the noise of the segmented
  centroids averaged over the window instead of doubled by one difference;
* ``quadratic-fit``: the least-squares parabola through the last :data:`FIT_WINDOW` latents,
  one step on (constant acceleration, its noise averaged likewise).

With too short a history each falls back to the next simpler one (no motion seen yet).

Example:
    >>> import numpy as np
    >>> req = PredictionRequest(("a",), np.array([[[0.0, 2.0]], [[1.0, 2.0]], [[3.0, 2.0]]]), [0, 1, 1], (10, 10))
    >>> [KinematicPredictor(kind).predict([req])[0].xy.round(2).tolist() for kind in KINDS]
    [[[3.0, 2.0]], [[5.0, 2.0]], [[6.0, 2.0]], [[4.33, 2.0]], [[6.0, 2.0]]]
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from fwm_gym.pipeline.latent import fit_line
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest

__all__ = ["KINDS", "FIT_WINDOW", "KinematicPredictor", "frozen", "constant_velocity", "constant_acceleration", "linear_fit", "quadratic_fit"]

FIT_WINDOW = 4
"""Latents the fits take: the shipped specs' reset history ``m`` (older frames, or the
predictions that replace them, would let a change of velocity at reset linger)."""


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


def linear_fit(history: np.ndarray) -> np.ndarray:
    """The least-squares line through the last :data:`FIT_WINDOW` latents at ``T + 1``."""
    z, v = fit_line(np.asarray(history, float), FIT_WINDOW)
    return z + v


def quadratic_fit(history: np.ndarray) -> np.ndarray:
    """The least-squares parabola through the last :data:`FIT_WINDOW` latents at ``T + 1``;
    with fewer than three latents, :func:`linear_fit`."""
    h = np.asarray(history, float)[-FIT_WINDOW:]
    if len(h) < 3:
        return linear_fit(h)
    t = np.arange(len(h), dtype=float) - (len(h) - 1)  # the last latent at t = 0
    basis = np.stack([np.ones_like(t), t, t**2], 1)
    coef = np.linalg.lstsq(basis, h.reshape(len(h), -1), rcond=None)[0]
    return np.asarray((np.array([1.0, 1.0, 1.0]) @ coef).reshape(h.shape[1:]))


KINDS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "frozen": frozen,
    "constant-velocity": constant_velocity,
    "constant-acceleration": constant_acceleration,
    "linear-fit": linear_fit,
    "quadratic-fit": quadratic_fit,
}


class KinematicPredictor(BasePredictor):
    """One of :data:`KINDS` as a :class:`~fwm_gym.predict.base.Predictor`.

    Args:
        kind: one of :data:`KINDS` (``"frozen"``, ``"constant-velocity"``,
            ``"constant-acceleration"``, ``"linear-fit"``, ``"quadratic-fit"``).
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
