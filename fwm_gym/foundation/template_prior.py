"""Which kind of scene a history comes from, read from how its objects are laid out: the
experts' prior (:class:`~fwm_gym.predict.experts.ExpertsPredictor`).

The experts' likelihoods score how the objects *move*; one step's motion differs between the
scene templates by less than the segmentation's noise, so from a few frames they barely tell
the templates apart (``docs/lab/pretrained.md``). What they do not score is the layout the
history starts from (a pole above its cart, a body near the top of the frame, boxes that do
not move) and the shape of the world (how many objects, which kind of action).
:class:`TemplatePrior` is a small classifier of the template from those alone, trained on
universe scenes (:func:`fwm_gym.foundation.prior_training.train_prior`): its log-probabilities
are added to the experts' log-likelihoods, so the choice is the posterior's mode
``p(template | layout) * p(motion | template)``.

Its input (:func:`layout_features`) reads the first ``rows`` rows of the history: the objects
sorted from the top of the frame down (the universe numbers them at random), each one's
position in the frame, whether it was seen, and, for ``rows > 1``, its motion; every pair's
offset; the frame's aspect and size; the object count and the kind of action (discrete, or
how many continuous dimensions).

Example:
    >>> import numpy as np
    >>> prior = TemplatePrior(("a", "b"), rows=1)
    >>> f = layout_features([np.array([[[10.0, 20.0]]])], [0], [(64, 64)], rows=1)
    >>> prior.log_prob(f).shape
    (1, 2)
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["TemplatePrior", "layout_features", "load_prior", "FEATURES_PER_ROW"]

_K = 4  # object slots, as the dynamics model's
_ACTIONS = 1 + 3  # discrete (the count of indices is not in a history), continuous dimensions 1..3
FEATURES_PER_ROW = _K * 5 + _K * (_K - 1) // 2 * 2  # per object: seen, x, y, dx, dy; per pair: offset


def layout_features(histories: Sequence[np.ndarray], action_dims: Sequence[int], frame_sizes: Sequence[tuple[int, int]], rows: int) -> np.ndarray:
    """``(B, F)`` float32 inputs of :class:`TemplatePrior` for ``B`` histories ``(T_i, n_i, 2)``
    pixels (NaN: not seen), each one's continuous action dimensions (0: discrete actions) and
    frame size ``(H, W)``; the first ``rows`` rows are read (fewer: zeros)."""
    out = np.zeros((len(histories), 4 + _ACTIONS + 3 + rows * FEATURES_PER_ROW), np.float32)
    for b, (hist, dims, (h, w)) in enumerate(zip(histories, action_dims, frame_sizes)):
        hist = np.asarray(hist, float)[:rows]
        n = hist.shape[1]
        scale = np.array([w, h], float)
        out[b, n - 1] = 1.0
        out[b, 4 + min(int(dims), 3)] = 1.0
        at = 4 + _ACTIONS + 3  # where the rows start
        out[b, at - 3 : at] = (w / max(h, 1), h / 256.0, w / 256.0)
        found = np.isfinite(hist).all(-1)  # (rows, n)
        first_y = [hist[found[:, j], j, 1][0] if found[:, j].any() else np.inf for j in range(n)]
        order = np.argsort(first_y, kind="stable")  # top of the frame first, never-seen objects last
        for t in range(len(hist)):
            xy = hist[t][order] / scale - 0.5
            seen = np.isfinite(xy).all(-1)
            row = np.zeros(FEATURES_PER_ROW, np.float32)
            row[:n] = seen
            row[_K : _K + n] = np.where(seen, xy[:, 0], 0.0)
            row[2 * _K : 2 * _K + n] = np.where(seen, xy[:, 1], 0.0)
            if t > 0:
                prev = hist[t - 1][order] / scale - 0.5
                move = np.where((seen & np.isfinite(prev).all(-1))[:, None], (xy - np.nan_to_num(prev)) * 10.0, 0.0)
                row[3 * _K : 3 * _K + n], row[4 * _K : 4 * _K + n] = move[:, 0], move[:, 1]
            p = 5 * _K
            for i in range(_K):
                for j in range(i + 1, _K):
                    if j < n and seen[i] and seen[j]:
                        row[p : p + 2] = xy[j] - xy[i]
                    p += 2
            out[b, at + t * FEATURES_PER_ROW : at + (t + 1) * FEATURES_PER_ROW] = row
    return out


class TemplatePrior(nn.Module):
    """A two-layer classifier of the scene template from :func:`layout_features`.

    Args:
        templates: the class names, in the order of the logits (the experts' names).
        rows: how many history rows it reads.
        width: the hidden width.
    """

    def __init__(self, templates: Sequence[str], rows: int = 1, width: int = 128):
        super().__init__()
        self.templates, self.rows, self.width = tuple(templates), int(rows), int(width)
        inputs = 4 + _ACTIONS + 3 + self.rows * FEATURES_PER_ROW
        self.net = nn.Sequential(nn.Linear(inputs, width), nn.GELU(), nn.Linear(width, width), nn.GELU(), nn.Linear(width, len(self.templates)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)

    def log_prob(self, features: np.ndarray) -> np.ndarray:
        """``(B, templates)`` log-probabilities of each template."""
        with torch.inference_mode():
            return torch.log_softmax(self(torch.from_numpy(features)), -1).double().numpy()

    def save(self, path: str | Path, meta: dict[str, Any]) -> None:
        torch.save(
            {"format": 1, "templates": list(self.templates), "rows": self.rows, "width": self.width, "state_dict": self.state_dict(), "meta": meta},
            path,
        )


def load_prior(path: str | Path) -> TemplatePrior:
    """The prior saved at ``path`` (:meth:`TemplatePrior.save`), in eval mode."""
    blob = torch.load(Path(path), map_location="cpu", weights_only=True)
    if blob.get("format") != 1 or "templates" not in blob:
        raise ValueError(f"{path} is not a fwm-gym template prior file")
    prior = TemplatePrior(blob["templates"], blob["rows"], blob["width"])
    prior.load_state_dict(blob["state_dict"])
    return prior.eval()
