"""The surrogate dynamics P: a batched protocol, histories of centroids in, next centroids out.

A :class:`PredictionRequest` says everything a predictor needs and may do: the history, the
actions, which coordinates of which objects are predicted (the others are held), and the
largest plausible one-step displacement. Every predictor's raw answer goes through one guard
(:func:`fwm_gym.predict.guard.guarded`), so bounds, masking and the counted fallback are the
same for the LLM, the learned baselines and the kinematic ones.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fwm_gym.world.spec import WorldSpec

__all__ = ["PredictionRequest", "Prediction", "Predictor", "BasePredictor"]


@dataclass
class PredictionRequest:
    """One episode's history, asking for the next latent.

    Attributes:
        names: object names, the order of ``history``'s second axis.
        history: ``(T, n, 2)`` centroids ``(x, y)`` in pixels, oldest first.
        actions: ``T`` actions; ``actions[t]`` was applied at step ``t`` (the last one now).
        frame_size: ``(H, W)`` of the frames the centroids live in.
        predicted: ``(n, 2)`` bool, which coordinates are predicted; the others are held at
            their last value (default: all).
        max_step: the largest plausible one-step displacement of a predicted coordinate, in
            pixels; a larger answer is unusable (default: no bound).
        t0: the step index of ``history[0]`` (numbering of prompt lines).
        slot: which episode stream this is (from :meth:`Predictor.open_slot`); predictors may
            keep per-slot state such as a KV cache, and per-slot random streams.
        observed: how many leading rows of ``history`` are segmented real frames (noisy);
            the rows after them were imagined.
    """

    names: tuple[str, ...]
    history: np.ndarray
    actions: Sequence[Any]
    frame_size: tuple[int, int]
    predicted: np.ndarray | None = None
    max_step: float = float("inf")
    t0: int = 0
    slot: int = 0
    observed: int = 0

    def __post_init__(self) -> None:
        self.names = tuple(self.names)
        self.history = np.asarray(self.history, float)
        if self.history.ndim != 3 or self.history.shape[1:] != (len(self.names), 2):
            raise ValueError(f"Expected history of shape (T, {len(self.names)}, 2), got {self.history.shape}")
        if len(self.actions) != len(self.history) or len(self.history) == 0:
            raise ValueError(f"Expected one action per history step (T >= 1), got {len(self.history)} steps, {len(self.actions)} actions")
        mask = np.ones((len(self.names), 2), bool) if self.predicted is None else np.asarray(self.predicted, bool)
        if mask.shape != (len(self.names), 2):
            raise ValueError(f"Expected predicted of shape ({len(self.names)}, 2), got {mask.shape}")
        self.predicted = mask
        if not self.max_step > 0:
            raise ValueError(f"Expected max_step > 0, got {self.max_step!r}")

    @classmethod
    def for_world(cls, world_spec: WorldSpec, history: Any, actions: Sequence[Any], held: Collection[str] = (), **kwargs: Any) -> PredictionRequest:
        """The request of ``world_spec``: all its objects, the coordinates its objects declare
        (none of a ``held`` object), its frame size and step bound (``max_step_fraction``)."""
        predicted = [[c in o.coords and o.name not in held for c in ("x", "y")] for o in world_spec.objects]
        max_step = world_spec.max_step_fraction * max(world_spec.frame_size)
        return cls(world_spec.object_names, history, actions, world_spec.frame_size, predicted=np.array(predicted), max_step=max_step, **kwargs)

    @property
    def mask(self) -> np.ndarray:
        """``(n, 2)`` bool: the predicted coordinates."""
        assert self.predicted is not None  # set in __post_init__
        return self.predicted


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
    """Predicts the next latent for a batch of histories.

    Attributes:
        deterministic: whether a seed fixes the answers (``False`` for a remote server).
        batched: whether one :meth:`predict` call for many requests shares work (one forward
            pass for all rows): vector envs then ask once per step for all their envs.
    """

    deterministic: bool
    batched: bool

    def open_slot(self) -> int:
        """A new episode stream (one per env sharing this predictor)."""
        ...

    def reset(self, slot: int, seed: int | None) -> None:
        """A new episode starts on ``slot``; reseed its random stream when ``seed`` is given."""
        ...

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        """One prediction per request, in order."""
        ...


class BasePredictor:
    """Defaults for :class:`Predictor`: deterministic, unbatched, slots counted, nothing to reset."""

    deterministic = True
    batched = False

    def __init__(self) -> None:
        self._slots = 0

    def open_slot(self) -> int:
        slot = self._slots
        self._slots += 1
        return slot

    def reset(self, slot: int, seed: int | None) -> None:
        """Nothing to reseed."""

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        raise NotImplementedError
