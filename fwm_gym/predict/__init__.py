"""Surrogate dynamics P: the protocol, the guard, the kinematic and learned predictors, the LLM.

``base`` (the protocol), ``guard`` (bounds, masking, counted fallback for every predictor),
``kinematic`` (frozen, constant velocity / acceleration), ``learned`` (MLP / LSTM baselines),
``llm/`` (the LLM world model and its backends). :func:`make_predictor` builds one by name.
"""

from __future__ import annotations

from typing import Any

from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest, Predictor
from fwm_gym.predict.guard import guarded
from fwm_gym.predict.kinematic import KINDS, KinematicPredictor, constant_acceleration, constant_velocity, frozen
from fwm_gym.predict.llm import BackendError, LLMBackend, LLMPredictor, SamplingConfig
from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES, get_mode
from fwm_gym.spec import WorldSpec

__all__ = [
    "Prediction",
    "PredictionRequest",
    "Predictor",
    "BasePredictor",
    "guarded",
    "KinematicPredictor",
    "frozen",
    "constant_velocity",
    "constant_acceleration",
    "LLMBackend",
    "BackendError",
    "LLMPredictor",
    "SamplingConfig",
    "PREDICTORS",
    "make_predictor",
]

PREDICTORS = ("llm", *(f"llm-{mode}" for mode in MODES), "llamacpp", "http", *KINDS)


def make_predictor(name: str, spec: WorldSpec, **kwargs: Any) -> Predictor:
    """A predictor by name, with JSON-safe keyword arguments.

    * ``"llm"`` — the embedded Gemma 3 270M on ``transformers``. Keywords: ``dtype``
      (``"auto"``: bf16 where the CPU has native bf16, else ``"float32"``), ``sampling`` (dict of :class:`SamplingConfig` fields), ``decoding``
      (``"constrained"`` or ``"free"``), ``max_resamples``, ``max_context_steps``,
      ``prefix_cache``, ``restricted_head``, ``speculate``, ``mode`` (``"absolute"``, the paper's
      lines; ``"velocity"``; ``"acceleration"``: see :mod:`fwm_gym.predict.llm.modes`) and
      ``samples`` (answers per step, the median used). ``"llm-<mode>"`` names a mode directly.
    * ``"llamacpp"`` — the embedded GGUF on llama.cpp (optional extra ``llamacpp``). Keywords:
      ``model_path``, ``n_ctx``, ``threads``, and the predictor's ``sampling``, ``decoding``,
      ``max_resamples``, ``max_context_steps``, ``on_backend_error``.
    * ``"http"`` — an OpenAI-compatible completions server (free decoding, parsed). Keywords:
      ``base_url`` (required), ``model``, ``api_key_env``, ``timeout_s``, ``retries``,
      ``backoff_s``, ``max_concurrency``, and the predictor's ``sampling``, ``max_resamples``,
      ``max_context_steps``, ``on_backend_error``.
    * ``"frozen"``, ``"constant-velocity"``, ``"constant-acceleration"``, ``"linear-fit"``,
      ``"quadratic-fit"`` (least-squares fits over the last frames) — no keywords.
    """
    if name.startswith("llm-"):  # llm-velocity: the embedded LLM in that prompt mode
        return make_predictor("llm", spec, **{"mode": name[len("llm-") :], **kwargs})
    if name in KINDS:
        if kwargs:
            raise ValueError(f"The {name} predictor takes no arguments, got {sorted(kwargs)}")
        return KinematicPredictor(name)
    if name == "llm":
        from fwm_gym.predict.llm.embedded import load_embedded
        from fwm_gym.predict.llm.transformers_backend import TransformersBackend

        kwargs = dict(kwargs)
        get_mode(kwargs.get("mode", DEFAULT_MODE))  # a bad mode is refused before the model loads
        backend_kwargs = {k: kwargs.pop(k) for k in ("prefix_cache", "restricted_head", "speculate") if k in kwargs}
        model, tokenizer = load_embedded(kwargs.pop("dtype", "auto"))
        sampling = SamplingConfig(**kwargs.pop("sampling", {}))
        return LLMPredictor(spec, TransformersBackend(model, tokenizer, **backend_kwargs), sampling=sampling, **kwargs)
    if name == "llamacpp":
        from fwm_gym.predict.llm.llamacpp_backend import LlamaCppBackend

        kwargs = dict(kwargs)
        backend = LlamaCppBackend(**{k: kwargs.pop(k) for k in ("model_path", "n_ctx", "threads") if k in kwargs})
        sampling = SamplingConfig(**kwargs.pop("sampling", {}))
        return LLMPredictor(spec, backend, sampling=sampling, **kwargs)
    if name == "http":
        from fwm_gym.predict.llm.http_backend import HTTPBackend

        kwargs = dict(kwargs)
        if "base_url" not in kwargs:
            raise ValueError("The http predictor needs base_url, e.g. 'http://127.0.0.1:8000/v1'")
        keys = ("base_url", "model", "api_key_env", "timeout_s", "retries", "backoff_s", "max_concurrency")
        http = HTTPBackend(**{k: kwargs.pop(k) for k in keys if k in kwargs})
        sampling = SamplingConfig(**kwargs.pop("sampling", {}))
        return LLMPredictor(spec, http, sampling=sampling, decoding="free", **kwargs)
    raise ValueError(f"Unknown predictor {name!r}; known: {list(PREDICTORS)} (or pass a Predictor instance)")
