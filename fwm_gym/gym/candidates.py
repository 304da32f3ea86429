"""The shield's candidate actions and the random continuations after them
(:class:`~fwm_gym.gym.shield.SafetyShield`).

* :func:`box_candidates`: around a proposed continuous action, the box's centre and each
  dimension's bounds.
* :func:`check_candidates`: the user's fixed candidates checked against the action space, or
  the default set (every discrete action; for a ``Box``, built around each proposed action).
* :func:`random_sequences`: ``count`` random action sequences of ``n`` steps, drawn from the
  discrete candidates or uniformly from a bounded ``Box``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["box_candidates", "check_candidates", "random_sequences"]


def box_candidates(space: gym.spaces.Box, proposed: Any) -> list[np.ndarray]:
    """The continuous candidate set: ``proposed``, the box's centre, and per dimension its low
    and high bound with the other dimensions at the centre (``2 d + 2`` actions).

    Example:
        >>> space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        >>> [c.tolist() for c in box_candidates(space, np.array([0.5, 0.5], np.float32))]
        [[0.5, 0.5], [0.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]]
    """
    low, high = np.asarray(space.low, float).ravel(), np.asarray(space.high, float).ravel()
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError(f"Expected a bounded Box action space for the default candidates, got {space}; pass candidates=[...]")
    centre = (low + high) / 2
    out = [np.asarray(proposed, space.dtype), centre.reshape(space.shape).astype(space.dtype)]
    for i in range(len(low)):
        for bound in (low[i], high[i]):
            c = centre.copy()
            c[i] = bound
            out.append(c.reshape(space.shape).astype(space.dtype))
    return out


def check_candidates(space: gym.Space, candidates: list[Any] | None) -> list[Any]:
    """The fixed candidates: the user's (each in ``space``, else ``ValueError``), or every
    discrete action, or none for a ``Box`` (built around each proposed action)."""
    if candidates is not None:
        if not candidates:
            raise ValueError("Expected a non-empty list of candidate actions")
        for c in candidates:
            if not space.contains(np.asarray(c, space.dtype) if isinstance(space, gym.spaces.Box) else c):
                raise ValueError(f"Expected candidate actions in {space}, got {c!r}")
        return list(candidates)
    if isinstance(space, gym.spaces.Discrete):
        return [int(space.start) + i for i in range(int(space.n))]
    if isinstance(space, gym.spaces.Box):
        return []
    raise ValueError(f"Expected a Discrete or Box action space, got {space}; pass candidates=[...]")


def random_sequences(space: gym.Space, fixed: list[Any], rng: np.random.Generator, count: int, n: int) -> list[list[Any]]:
    """``count`` random sequences of ``n`` actions: uniform over a ``Box`` (integers with its
    bounds for an integer one), else drawn from the ``fixed`` candidates."""
    out: list[list[Any]] = []
    for _ in range(count):
        if isinstance(space, gym.spaces.Box):
            low, high = np.broadcast_to(space.low, space.shape), np.broadcast_to(space.high, space.shape)
            if np.issubdtype(space.dtype, np.integer):
                out.append([rng.integers(low, high, endpoint=True).astype(space.dtype) for _ in range(n)])
            else:
                out.append([rng.uniform(low, high).astype(space.dtype) for _ in range(n)])
        else:
            out.append([fixed[int(rng.integers(len(fixed)))] for _ in range(n)])
    return out
