"""The segmentation model Omega: frames in, one boolean mask per object with a stable label."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["Segmentation", "Segmenter"]


@dataclass
class Segmentation:
    """The objects found in one frame.

    Attributes:
        labels: one stable label per object (the same object has the same label in every frame
            of a sequence).
        masks: ``(n, H, W)`` bool, the object's own pixels (centroids are computed from these).
        extents: ``(n, H, W)`` bool, the pixels that move with the object when a frame is
            rebuilt: its mask plus anti-aliased edge pixels that blend it with the background.
        weights: ``(n, H, W)`` float or ``None``: the fraction of each pixel the object covers
            (zero outside its extent); given, centroids are taken from these (sub-pixel
            precise), else from the masks.
    """

    labels: list[str]
    masks: np.ndarray
    extents: np.ndarray
    weights: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.masks.ndim != 3 or self.masks.dtype != bool:
            raise ValueError(f"Expected (n, H, W) bool masks, got {self.masks.dtype} {self.masks.shape}")
        if self.extents.shape != self.masks.shape:
            raise ValueError(f"Expected extents of shape {self.masks.shape}, got {self.extents.shape}")
        if self.weights is not None and self.weights.shape != self.masks.shape:
            raise ValueError(f"Expected weights of shape {self.masks.shape}, got {self.weights.shape}")
        if len(self.labels) != len(self.masks):
            raise ValueError(f"Expected one label per mask, got {len(self.labels)} labels and {len(self.masks)} masks")

    def mask(self, label: str) -> np.ndarray:
        return self.masks[self.labels.index(label)]

    def select(self, labels: list[str], order: list[int]) -> Segmentation:
        """The objects at ``order`` (indices into :attr:`labels`), renamed to ``labels``."""
        weights = None if self.weights is None else self.weights[order]
        return Segmentation(list(labels), self.masks[order], self.extents[order], weights)


@runtime_checkable
class Segmenter(Protocol):
    """Segments a sequence of frames with object identity kept across the sequence."""

    def segment_sequence(self, frames: Sequence[np.ndarray]) -> list[Segmentation]:
        """One :class:`Segmentation` per ``(H, W, 3)`` uint8 frame, labels stable across them."""
        ...
