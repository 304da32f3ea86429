"""The LLM predictor's sampling settings: each prompt mode's default, and a partial dict resolved against it.

Example:
    >>> default_sampling("absolute").temperature, default_sampling("velocity").temperature
    (0.7, 0.0)
    >>> resolve_sampling({"top_p": 0.5}, "absolute").top_p
    0.5
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from fwm_gym.predict.llm.backend import SamplingConfig
from fwm_gym.predict.llm.modes import DEFAULT_MODE, Mode, get_mode

__all__ = ["default_sampling", "resolve_sampling"]


def default_sampling(mode: str | Mode = DEFAULT_MODE) -> SamplingConfig:
    """The sampling of a mode when none is given, whichever the backend: greedy in the
    difference modes (a sampled digit of a motion is integrated into every later position),
    the paper's top-p sampling (temperature 0.7, top-p 0.9) in ``"absolute"``."""
    mode = get_mode(mode) if isinstance(mode, str) else mode
    return SamplingConfig() if mode.order == 0 else SamplingConfig(temperature=0.0)


def resolve_sampling(sampling: SamplingConfig | Mapping[str, Any] | None, mode: str | Mode = DEFAULT_MODE) -> SamplingConfig:
    """``sampling`` as given, or the mode's default (:func:`default_sampling`) with the fields a
    dict gives changed."""
    if isinstance(sampling, SamplingConfig):
        return sampling
    base = default_sampling(mode)
    if sampling is None:
        return base
    if not isinstance(sampling, Mapping):
        raise ValueError(f"Expected sampling a SamplingConfig or a dict of its fields, got {sampling!r}")
    unknown = sorted(set(sampling) - {f.name for f in dataclasses.fields(SamplingConfig)})
    if unknown:
        raise ValueError(f"Unknown sampling fields {unknown}; expected some of temperature, top_p, max_new_tokens")
    return dataclasses.replace(base, **sampling)
