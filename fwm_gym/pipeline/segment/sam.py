"""Segment Anything (``segment-anything``) as the segmentation model Omega, as in the paper.

The first frame of a sequence is segmented by ``SamAutomaticMaskGenerator``; each later frame
is segmented by ``SamPredictor`` prompted with every object's previous mask (its box and its
centroid as a positive point), so that an object keeps its label across the sequence.

SAM's weights are not part of any package: pass ``checkpoint=`` (a ``sam_vit_*.pth`` file) and
``model_type=`` (``vit_b``, ``vit_l``, ``vit_h``), or set ``FWM_SAM_CHECKPOINT`` and
``FWM_SAM_MODEL_TYPE``. Install with ``pip install "fwm-gym[sam]"`` (segment-anything imports
torchvision).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fwm_gym.pipeline.latent import centroid
from fwm_gym.pipeline.segment.base import Segmentation
from fwm_gym.pipeline.segment.color import check_frame

__all__ = ["SamSegmenter"]


def _require_sam():
    try:
        import segment_anything
    except ImportError as exc:
        raise ImportError('The SAM segmenter needs segment-anything and torchvision: pip install "fwm-gym[sam]"') from exc
    return segment_anything


class SamSegmenter:
    """SAM segmentation with identity kept by prompting each frame with the previous masks.

    Args:
        checkpoint: path of the SAM weights (default: ``$FWM_SAM_CHECKPOINT``).
        model_type: ``vit_b`` / ``vit_l`` / ``vit_h`` (default: ``$FWM_SAM_MODEL_TYPE`` or ``vit_b``).
        device: torch device.
        model: an already built ``segment_anything.modeling.Sam`` (then no checkpoint is read).
        max_area_fraction: masks covering more of the frame than this are background, dropped.
        min_pixels: masks smaller than this are dropped.
        max_objects: keep at most this many masks (largest first).
        edge_px: extent = mask dilated by this many pixels (moved with the object on rebuild).
        generator_kwargs: settings of ``SamAutomaticMaskGenerator`` (``points_per_side``, ...).
    """

    def __init__(
        self,
        checkpoint: str | os.PathLike | None = None,
        model_type: str | None = None,
        device: str = "cpu",
        model: Any = None,
        max_area_fraction: float = 0.5,
        min_pixels: int = 2,
        max_objects: int = 16,
        edge_px: int = 1,
        generator_kwargs: dict[str, Any] | None = None,
    ):
        sam = _require_sam()
        if model is None:
            checkpoint = checkpoint or os.environ.get("FWM_SAM_CHECKPOINT")
            model_type = model_type or os.environ.get("FWM_SAM_MODEL_TYPE", "vit_b")
            if not checkpoint:
                raise ValueError(
                    "The SAM segmenter needs a checkpoint: pass checkpoint='sam_vit_b_01ec64.pth' "
                    "(and model_type) or set FWM_SAM_CHECKPOINT; no SAM weights ship with any package"
                )
            if not Path(checkpoint).is_file():
                raise FileNotFoundError(f"SAM checkpoint not found: {checkpoint}")
            if model_type not in sam.sam_model_registry:
                raise ValueError(f"Unknown SAM model type {model_type!r}; known: {sorted(sam.sam_model_registry)}")
            model = sam.sam_model_registry[model_type](checkpoint=str(checkpoint))
        self.model = model.to(device).eval()
        self.max_area_fraction = max_area_fraction
        self.min_pixels = min_pixels
        self.max_objects = max_objects
        self.edge_px = edge_px
        self.generator_kwargs = dict(generator_kwargs or {})

    def _extent(self, mask: np.ndarray) -> np.ndarray:
        k = 2 * self.edge_px + 1
        return cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)

    def _first(self, frame: np.ndarray) -> list[np.ndarray]:
        sam = _require_sam()
        generator = sam.SamAutomaticMaskGenerator(self.model, **self.generator_kwargs)
        found = generator.generate(frame)
        limit = self.max_area_fraction * frame.shape[0] * frame.shape[1]
        masks = [r["segmentation"].astype(bool) for r in sorted(found, key=lambda r: -r["area"])]
        masks = [m for m in masks if self.min_pixels <= m.sum() <= limit]
        return masks[: self.max_objects]

    def _track(self, predictor, frame: np.ndarray, previous: list[np.ndarray]) -> list[np.ndarray]:
        predictor.set_image(frame)
        h, w = frame.shape[:2]
        out = []
        for mask in previous:
            c = centroid(mask)
            if c is None:  # lost earlier: stays lost, its label is kept
                out.append(np.zeros((h, w), bool))
                continue
            ys, xs = np.nonzero(mask)
            box = np.array([max(xs.min() - 2, 0), max(ys.min() - 2, 0), min(xs.max() + 2, w - 1), min(ys.max() + 2, h - 1)], float)
            pred, _, _ = predictor.predict(point_coords=np.array([c]), point_labels=np.array([1]), box=box, multimask_output=False)
            m = pred[0].astype(bool)
            out.append(m if m.sum() >= self.min_pixels else np.zeros((h, w), bool))
        return out

    def segment_sequence(self, frames: Sequence[np.ndarray]) -> list[Segmentation]:
        import torch

        sam = _require_sam()
        frames = [check_frame(f) for f in frames]
        with torch.inference_mode():
            masks = self._first(frames[0])
            if not masks:
                raise ValueError("SAM found no object in the first frame")
            labels = [f"sam_{i}" for i in range(len(masks))]
            per_frame = [masks]
            predictor = sam.SamPredictor(self.model)
            for frame in frames[1:]:
                per_frame.append(self._track(predictor, frame, per_frame[-1]))
        return [Segmentation(list(labels), np.asarray(ms, bool), np.asarray([self._extent(m) for m in ms], bool)) for ms in per_frame]
