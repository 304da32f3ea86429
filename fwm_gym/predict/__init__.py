"""Surrogate dynamics P: the LLM predictor and its backends, and the kinematic baseline."""

from __future__ import annotations

from typing import Any

from fwm_gym.predict.base import Prediction, PredictionRequest, Predictor
from fwm_gym.predict.kinematic import ConstantVelocityPredictor, constant_velocity
from fwm_gym.predict.llm import LLMBackend, LLMPredictor, SamplingConfig
from fwm_gym.spec import WorldSpec

__all__ = [
    "Prediction",
    "PredictionRequest",
    "Predictor",
    "ConstantVelocityPredictor",
    "constant_velocity",
    "LLMBackend",
    "LLMPredictor",
    "SamplingConfig",
    "PREDICTORS",
    "make_predictor",
]

PREDICTORS = ("llm", "constant-velocity")


def make_predictor(name: str, spec: WorldSpec, **kwargs: Any) -> Predictor:
    """A predictor by name, with JSON-safe keyword arguments.

    * ``"llm"`` — the embedded Gemma 3 270M on ``transformers``. Keywords: ``dtype``
      (``"bfloat16"``), ``sampling`` (dict of :class:`SamplingConfig` fields), ``decoding``
      (``"constrained"`` or ``"free"``), ``max_resamples``, ``max_context_steps``,
      ``prefix_cache``, ``restricted_head``, ``speculate``.
    * ``"constant-velocity"`` — no keywords.
    """
    if name == "constant-velocity":
        if kwargs:
            raise ValueError(f"The constant-velocity predictor takes no arguments, got {sorted(kwargs)}")
        return ConstantVelocityPredictor()
    if name == "llm":
        from fwm_gym.predict.embedded import load_embedded
        from fwm_gym.predict.transformers_backend import TransformersBackend

        kwargs = dict(kwargs)
        backend_kwargs = {k: kwargs.pop(k) for k in ("prefix_cache", "restricted_head", "speculate") if k in kwargs}
        model, tokenizer = load_embedded(kwargs.pop("dtype", "bfloat16"))
        sampling = SamplingConfig(**kwargs.pop("sampling", {}))
        return LLMPredictor(spec, TransformersBackend(model, tokenizer, **backend_kwargs), sampling=sampling, **kwargs)
    raise ValueError(f"Unknown predictor {name!r}; known: {list(PREDICTORS)} (or pass a Predictor instance)")
