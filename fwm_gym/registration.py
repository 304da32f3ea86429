"""Factories behind the registered ``FWM-*`` ids (Gymnasium entry points point here)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from fwm_gym.wrapper import FoundationWorldEnv

__all__ = ["make_gymnasium_cartpole"]


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"Imagined worlds render only as 'rgb_array', got render_mode={render_mode!r}")


def make_gymnasium_cartpole(render_mode: str | None = "rgb_array", **kwargs: Any) -> FoundationWorldEnv:
    """The imagined world of Gymnasium's own ``CartPole-v1``, rendered as ``rgb_array``.

    The 600x400 frame is resized to 150x100 (the spec's ``frame_size``): a quarter of each side
    keeps the pole about 3 pixels wide and 31 long, enough for its centroid, and is well above
    the 36x36 minimum of SB3's ``CnnPolicy``, while keeping segmentation, rebuild and CNN
    training cheap. Keyword arguments go to :class:`FoundationWorldEnv`.
    """
    _check_render_mode(render_mode)
    real = gym.make("CartPole-v1", render_mode="rgb_array")
    return FoundationWorldEnv(real, kwargs.pop("spec", "cartpole"), **kwargs)


make_gymnasium_cartpole.metadata = FoundationWorldEnv.metadata  # read by gym.make's render-mode check
