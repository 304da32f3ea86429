"""The LLM world model: Algorithm 1's prompt to a language model, its answer back to centroids.

``predictor`` (the world side: prompt, resampling), ``prompt`` (Algorithm 1 and the number
grammar), ``backend`` (the protocol a model implements) and the backends: ``transformers_backend``
(the embedded Gemma, fast path; ``row_cache`` batches its KV caches), ``llamacpp_backend`` and
``http_backend`` (any OpenAI-compatible server). ``embedded`` loads the packaged model.
"""

from __future__ import annotations

from fwm_gym.predict.llm.backend import BackendBase, BackendError, LLMBackend, NumberJob, SamplingConfig
from fwm_gym.predict.llm.predictor import LLMPredictor
from fwm_gym.predict.llm.prompt import NumberGrammar, ParseError, PromptFormat

__all__ = ["LLMPredictor", "LLMBackend", "BackendBase", "BackendError", "NumberJob", "SamplingConfig", "PromptFormat", "NumberGrammar", "ParseError"]
