"""The surrogate dynamics P: a batched protocol, histories of centroids in, next centroids out."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["PredictionRequest", "Prediction", "Predictor"]


@dataclass
class PredictionRequest:
    """One episode's history, asking for the next latent.

    Attributes:
        names: object names, the order of ``history``'s second axis.
        history: ``(T, n, 2)`` centroids ``(x, y)`` in pixels, oldest first.
        actions: ``T`` actions; ``actions[t]`` was applied at step ``t`` (the last one now).
        frame_size: ``(H, W)`` of the frames the centroids live in.
        t0: the step index of ``history[0]`` (numbering of prompt lines).
        slot: which episode stream this is (a vector env's index); backends may keep per-slot
            state such as a KV cache, and per-slot random streams.
    """

    names: tuple[str, ...]
    history: np.ndarray
    actions: Sequence[Any]
    frame_size: tuple[int, int]
    t0: int = 0
    slot: int = 0

    def __post_init__(self) -> None:
        self.history = np.asarray(self.history, float)
        if self.history.ndim != 3 or self.history.shape[1:] != (len(self.names), 2):
            raise ValueError(f"Expected history of shape (T, {len(self.names)}, 2), got {self.history.shape}")
        if len(self.actions) != len(self.history) or len(self.history) == 0:
            raise ValueError(f"Expected one action per history step (T >= 1), got {len(self.history)} steps, {len(self.actions)} actions")


@dataclass
class Prediction:
    """The next latent and how it was obtained.

    Attributes:
        xy: ``(n, 2)`` predicted centroids.
        fallback: ``None`` when the predictor's first answer was used; otherwise what replaced
            it (``"resample"``: a later sample; ``"constant_velocity"``: the kinematic guess).
        stats: the predictor's own figures (tokens, latency, attempts, raw answers).
    """

    xy: np.ndarray
    fallback: str | None = None
    stats: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Predictor(Protocol):
    """Predicts the next latent for a batch of histories."""

    def reset(self, slot: int, seed: int | None) -> None:
        """A new episode starts on ``slot``; reseed its random stream when ``seed`` is given."""
        ...

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        ...
