"""The pretrained dynamics model's weights file: where the shipped one lies and how one is read.

A file is one ``torch.save`` dict ``{"format": 1, "config": ModelConfig fields, "state_dict":
..., "meta": training record}``, written by ``fwm-gym pretrain``
(:func:`fwm_gym.foundation.pretrain.pretrain`) or ``fwm-gym finetune --predictor pretrained``
(:func:`fwm_gym.foundation.adapt.adapt`). Reading it needs only the model's code, so the
predictor (:mod:`fwm_gym.predict.pretrained`) loads weights without importing the training.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fwm_gym.foundation.model import DynamicsTransformer, ModelConfig

__all__ = ["SHIPPED", "WeightsError", "load_model"]

SHIPPED = Path(__file__).with_name("weights") / "dynamics.pt"
"""The weights the package ships (``fwm-gym pretrain`` with its defaults)."""


class WeightsError(FileNotFoundError, ValueError):
    """No weights file where one was named (a ``ValueError`` too: one line on the command line)."""


def load_model(path: str | Path | None = None) -> tuple[DynamicsTransformer, dict[str, Any]]:
    """The model saved at ``path`` (default: the shipped weights) in eval mode, and its record.

    Raises:
        WeightsError: no file at ``path``.
    """
    path = Path(path) if path is not None else SHIPPED
    if not path.is_file():
        hint = "reinstall fwm-gym (the package ships them)" if path == SHIPPED else "train them with: fwm-gym pretrain --out DIR"
        raise WeightsError(f"No pretrained dynamics weights at {path}; {hint}")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if blob.get("format") != 1:
        raise ValueError(f"{path} is not a fwm-gym pretrained dynamics file (format {blob.get('format')!r})")
    # files from before the action head and the fit lack their keys
    model = DynamicsTransformer(ModelConfig(**{"action_head": False, "action_fit": False, **blob["config"]}))
    model.load_state_dict(blob["state_dict"])
    return model.eval(), blob.get("meta", {})
