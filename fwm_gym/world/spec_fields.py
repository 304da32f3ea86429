"""Field checks that the world spec and its regions share: the size limits, an object's name
and its colours (a static object obeys the same rules as a moving one)."""

from __future__ import annotations

import re
from typing import Any

from fwm_gym.world.json_values import FieldError, brief

__all__ = ["LIMITS", "NAME", "named_colors", "rgb"]

NAME = re.compile(r"[a-z_][a-z0-9_]*")
"""An object's name: a lower-case identifier."""

LIMITS: dict[str, int] = {
    "frame_side": 4096,  # px per side of frame_size (a frame of 4096x4096 is 48 MiB)
    "objects": 64,
    "colors": 64,  # per object
    "name": 64,  # characters of an object's name
    "text": 100_000,  # characters of a prompt fragment
    "history": 10_000,  # m
    "horizon": 100_000,  # k
    "max_episode_steps": 1_000_000_000,
}
"""The largest values a world spec may hold (see :class:`WorldSpec`)."""


def rgb(value: Any, what: str, field: str) -> tuple[int, int, int]:
    try:
        rgb = tuple(int(v) for v in value)
    except (TypeError, ValueError, OverflowError):
        raise FieldError(field, f"expected {what} to be an RGB triple, got {brief(value)}") from None
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise FieldError(field, f"expected {what} to be an RGB triple in [0, 255], got {brief(value)}")
    return rgb


def named_colors(name: Any, colors: Any, required: bool = True) -> tuple[tuple[int, int, int], ...]:
    """``colors`` as RGB triples, after checking ``name`` and the colours' count and range
    (a ``FieldError`` at ``name`` or ``colors[i]``); none is an error where ``required``."""
    if not isinstance(name, str) or len(name) > LIMITS["name"] or not NAME.fullmatch(name):
        raise FieldError("name", f"expected a lower-case identifier [a-z_][a-z0-9_]* of at most {LIMITS['name']} characters, got {brief(name)}")
    raw = tuple(colors)
    if len(raw) > LIMITS["colors"]:
        raise FieldError("colors", f"expected at most {LIMITS['colors']} colours for object {name!r}, got {len(raw)}")
    checked = tuple(rgb(c, f"colour of object {name!r}", f"colors[{i}]") for i, c in enumerate(raw))
    if not checked and required:
        raise FieldError("colors", f"expected at least one colour for object {name!r}, got none")
    return checked
