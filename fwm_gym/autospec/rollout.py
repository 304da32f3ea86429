"""Frames of a real env for a spec proposal: a seeded rollout, shrunk to a working size.

:func:`roll` steps a Gymnasium env with random (seeded) or given actions and keeps every frame
(its image observation, else ``env.render()``), resetting when an episode ends. :func:`shrink`
picks the integer factor that brings the larger side of a big render to at most 160 pixels
(a 600x400 classic-control render becomes the 150x100 of the shipped cart poles; an Atari
frame of 210x160 stays as it is) and applies it with ``cv2.INTER_AREA``, the resize the
perception applies to real frames.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import gymnasium as gym
import numpy as np

from fwm_gym.pipeline.perception import Perception, is_image_space, to_rgb_frame

__all__ = ["Rollout", "roll", "shrink_factor", "shrink", "MAX_SIDE", "KEEP_SIDE"]

MAX_SIDE = 160  # px: the larger side of a shrunk render
KEEP_SIDE = 256  # px: renders up to this size are not shrunk (Atari's 210x160)


@dataclass
class Rollout:
    """What :func:`roll` saw: the rendered frames (uint8 RGB, native size), the actions between
    them (``actions[t]`` led from frame ``t`` to ``t + 1``) and the episode starts (frame
    indices at which the env was reset)."""

    frames: list[np.ndarray]
    actions: list[Any]
    starts: list[int]


def _frame(env: gym.Env, obs: Any) -> np.ndarray:
    raw = obs if is_image_space(env.observation_space) else env.render()
    return to_rgb_frame(raw)


def roll(env: gym.Env, steps: int, seed: int = 0, actions: Sequence[Any] | None = None) -> Rollout:
    """``steps`` frames of ``env`` (the first from ``reset(seed=seed)``), under ``actions`` (one per
    step after the first) or random actions from a copy of the action space seeded by ``seed``."""
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 2:
        raise ValueError(f"Expected at least 2 steps to propose a spec from, got {steps!r}")
    if actions is not None and len(actions) < steps - 1:
        raise ValueError(f"Expected {steps - 1} actions for {steps} frames, got {len(actions)}")
    Perception.check_pixels(env)
    space = env.action_space
    if actions is None:
        import copy

        space = copy.deepcopy(env.action_space)
        space.seed(seed)
    obs, _ = env.reset(seed=seed)
    frames, starts = [_frame(env, obs)], [0]
    taken: list[Any] = []
    while len(frames) < steps:
        action = space.sample() if actions is None else actions[len(taken)]
        obs, _, terminated, truncated, _ = env.step(action)
        taken.append(action)
        if terminated or truncated:
            obs, _ = env.reset()
            starts.append(len(frames))
        frames.append(_frame(env, obs))
    shapes = {f.shape for f in frames}
    if len(shapes) > 1:
        raise ValueError(f"Expected the env's frames to keep one size, got {sorted(shapes)}")
    return Rollout(frames, taken, starts)


def shrink_factor(shape: tuple[int, ...]) -> int:
    """The integer factor a render of ``shape`` ``(H, W, ...)`` is shrunk by (1: not at all)."""
    side = max(shape[:2])
    return 1 if side <= KEEP_SIDE else math.ceil(side / MAX_SIDE)


def shrink(frames: Sequence[np.ndarray], factor: int) -> np.ndarray:
    """``(T, H // factor, W // factor, 3)`` frames, each resized with ``cv2.INTER_AREA``."""
    if factor == 1:
        return np.asarray(frames)
    h, w = frames[0].shape[:2]
    size = (w // factor, h // factor)
    return np.asarray([cv2.resize(f[: size[1] * factor, : size[0] * factor], size, interpolation=cv2.INTER_AREA) for f in frames])


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, render_mode="rgb_array")``, Atari's ids registered when ``ale-py`` is
    installed; an unknown id (or one that cannot be made) is a one-line ``ValueError``."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"Expected a Gymnasium env id, got {env_id!r}")
    if env_id.startswith("ALE/"):
        try:
            import ale_py

            gym.register_envs(ale_py)
        except ImportError:
            raise ValueError(f"{env_id} needs ale-py: pip install ale-py") from None
    try:
        return gym.make(env_id, render_mode="rgb_array", **kwargs)
    except gym.error.Error as exc:
        raise ValueError(f"Cannot make the env {env_id!r}: {exc}") from None
