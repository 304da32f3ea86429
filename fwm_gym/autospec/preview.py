"""Writing a proposal: the spec JSON, a preview PNG with each object's mask labelled, the report.

The preview is the rollout's last frames segmented with the proposed spec (the colour
segmenter the imagined env resets with, same-colour instances tracked over those frames):
the last frame, enlarged, with every object's mask tinted and its name at its centroid, and
every static object's box outlined in gray. It is what to look at before editing names.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fwm_gym.pipeline.segment import ColorSegmenter
from fwm_gym.world.spec import WorldSpec

__all__ = ["preview", "write_proposal", "TINTS"]

TINTS = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60)]


def preview(spec: WorldSpec, frames: np.ndarray, scale: int | None = None) -> np.ndarray:
    """The labelled preview (RGB uint8) of the last of ``frames`` (frames of the spec's size)."""
    frames = np.asarray(frames)
    seg = ColorSegmenter.from_spec(spec).segment_sequence(list(frames[-10:]))[-1]
    h, w = spec.frame_size
    scale = scale or max(1, int(np.ceil(480 / w)))
    out = frames[-1].astype(np.float32)
    for i, mask in enumerate(seg.masks):
        tint = np.asarray(TINTS[i % len(TINTS)], np.float32)
        out[mask] = 0.35 * out[mask] + 0.65 * tint
    big = cv2.resize(out.astype(np.uint8), (w * scale, h * scale), interpolation=cv2.INTER_NEAREST)
    for s in spec.static:
        x0, y0, x1, y1 = s.box
        cv2.rectangle(big, (x0 * scale, y0 * scale), (x1 * scale - 1, y1 * scale - 1), (128, 128, 128), 1)
    for i, (name, mask) in enumerate(zip(seg.labels, seg.masks)):
        ys, xs = np.nonzero(mask)
        if not len(xs):
            continue
        at = (int(xs.mean() * scale) + 6, int(ys.mean() * scale))
        for color, width in (((0, 0, 0), 3), (TINTS[i % len(TINTS)], 1)):
            cv2.putText(big, name, at, cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, width, cv2.LINE_AA)
    return big


def write_proposal(spec: dict[str, Any], report: dict[str, Any], out: str | Path) -> dict[str, Path]:
    """Write ``spec.json``, ``preview.png`` and ``report.json`` to folder ``out``; their paths.

    ``report["frames"]`` (from :func:`~fwm_gym.autospec.propose.propose_spec`) makes the
    preview and is not written into the report.
    """
    folder = Path(out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"Cannot create the output folder {str(folder)!r}: {exc.strerror or exc}") from None
    world = WorldSpec.from_dict(spec)
    paths = {"spec": folder / "spec.json", "preview": folder / "preview.png", "report": folder / "report.json"}
    paths["spec"].write_text(json.dumps(spec, indent=2) + "\n")
    frames = report.get("frames")
    if frames is not None and len(frames):
        cv2.imwrite(str(paths["preview"]), preview(world, frames)[..., ::-1])
    else:
        del paths["preview"]
    paths["report"].write_text(json.dumps({k: v for k, v in report.items() if k != "frames"}, indent=2, default=str) + "\n")
    return paths
