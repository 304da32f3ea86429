"""The segmentation model Omega: colour segmentation (default, training-free) and SAM."""

from __future__ import annotations

from typing import Any

from fwm_gym.pipeline.segment.base import Segmentation, Segmenter
from fwm_gym.pipeline.segment.color import ColorSegmenter, ColorSegmenterConfig, check_frame
from fwm_gym.world.spec import WorldSpec

__all__ = ["Segmentation", "Segmenter", "ColorSegmenter", "ColorSegmenterConfig", "check_frame", "make_segmenter", "SEGMENTERS"]

SEGMENTERS = ("color", "sam")


def make_segmenter(name: str, spec: WorldSpec, **kwargs: Any) -> Segmenter:
    """A segmenter by name, with JSON-safe keyword arguments.

    * ``"color"`` — :class:`ColorSegmenter` on the spec's palette; keywords are
      :class:`ColorSegmenterConfig` fields.
    * ``"sam"`` — :class:`fwm_gym.pipeline.segment.sam.SamSegmenter`; keywords ``checkpoint``,
      ``model_type``, ``device`` and the automatic mask generator's settings.
    """
    if name == "color":
        return ColorSegmenter.from_spec(spec, ColorSegmenterConfig(**kwargs))
    if name == "sam":
        from fwm_gym.pipeline.segment.sam import SamSegmenter

        return SamSegmenter(**kwargs)
    raise ValueError(f"Unknown segmenter {name!r}; known: {list(SEGMENTERS)} (or pass a Segmenter instance)")
