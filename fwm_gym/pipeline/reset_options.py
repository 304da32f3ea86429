"""Frames and actions handed to an imagined env's ``reset`` through ``options``, checked.

``env.reset(options={"frames": frames, "actions": actions})`` starts an imagined episode from
real frames that the caller already has, instead of frames gathered from the wrapped env.
:func:`frames_from_options` checks them (their count against the history ``m``, each frame's
format, the actions between them against the action space) with one clear error each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["RESET_OPTIONS", "frames_from_options"]

RESET_OPTIONS = ("frames", "actions")


def frames_from_options(
    options: dict[str, Any], action_space: gym.Space, to_frame: Callable[[Any], np.ndarray], m: int | None = None
) -> tuple[list[np.ndarray], list[Any]]:
    """The frames and actions handed to ``reset`` through ``options``, checked.

    ``options["frames"]`` is a non-empty sequence of frames (or an array of them): at most
    ``m`` (the env's history; more is a ``ValueError``), and fewer give a shorter history
    (``info["real_frames"]`` says how many were used). ``options["actions"]`` is the
    ``len(frames) - 1`` actions between them, each in ``action_space`` (it may be left out
    with one frame).
    """
    if not isinstance(options, dict):
        raise ValueError(f"Expected reset options to be a dict, got {type(options).__name__}")
    unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
    if unknown:
        raise ValueError(f"Unknown reset options {unknown}; expected 'frames' and 'actions' (or no options)")
    if "frames" not in options:
        raise ValueError("Expected options['frames'] with options['actions']: the actions are those between the frames handed in")
    raw = options["frames"]
    if isinstance(raw, np.ndarray) and raw.ndim in (3, 4):
        raw = list(raw)
    if not isinstance(raw, (list, tuple)) or not raw:
        raise ValueError(f"Expected options['frames'] to be a non-empty sequence of frames, got {type(raw).__name__}")
    if m is not None and len(raw) > m:
        raise ValueError(
            f"Expected at most m={m} frames in options['frames'] (the env's history), got {len(raw)}; "
            f"pass the last {m}, or make the env with history={len(raw)}"
        )
    frames = []
    for i, f in enumerate(raw):
        try:
            frames.append(to_frame(f))
        except ValueError as exc:
            raise ValueError(f"options['frames'][{i}]: {exc}") from None
    if "actions" not in options and len(frames) > 1:
        raise ValueError(f"Expected options['actions']: the {len(frames) - 1} actions between the {len(frames)} frames, got none")
    given = options.get("actions", [])
    if given is None:
        raise ValueError(f"Expected options['actions'] to be the {len(frames) - 1} actions between the {len(frames)} frames, got None")
    if isinstance(given, (str, bytes)) or not hasattr(given, "__len__") or not hasattr(given, "__iter__"):
        raise ValueError(f"Expected options['actions'] to be a sequence of {len(frames) - 1} actions, got {type(given).__name__}")
    actions = list(given)
    if len(actions) != len(frames) - 1:
        raise ValueError(f"Expected {len(frames) - 1} actions between {len(frames)} frames in options['actions'], got {len(actions)}")
    for a in actions:
        if not action_space.contains(a):
            raise ValueError(f"Expected actions in {action_space}, got {a!r} in options['actions']")
    return frames, actions
