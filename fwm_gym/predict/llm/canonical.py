"""The LLM predictor's prompts written without a model: for training text and fingerprints.

:func:`prompt_writer` is an :class:`~fwm_gym.predict.llm.predictor.LLMPredictor` over a backend
that is never asked, so that the text a LoRA adapter trains on (:mod:`fwm_gym.training.finetune`) and
the prompt an adapter's manifest fingerprints (:mod:`fwm_gym.predict.llm.adapter`) come from the
predictor's own code path, not a copy of it. :func:`canonical_prompt` is that prompt for a fixed
synthetic history.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> text = canonical_prompt(load_spec("cartpole"), "absolute")
    >>> text.endswith("#")
    True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from fwm_gym.predict.base import PredictionRequest
from fwm_gym.predict.llm.predictor import LLMPredictor
from fwm_gym.predict.llm.prompt import PromptFormat
from fwm_gym.world.spec import WorldSpec

__all__ = ["NoModel", "ask", "canonical_prompt", "prompt_writer"]


class NoModel:
    """A backend that is never asked: the predictor over it only writes prompts."""

    supports_constrained = True
    deterministic = True
    batched = False

    def reset(self, slot: int, seed: int | None) -> None:
        return None


def prompt_writer(spec: WorldSpec, mode: str) -> LLMPredictor:
    """An LLM predictor of ``spec`` in ``mode`` that writes prompts and never decodes."""
    return LLMPredictor(spec, NoModel(), mode=mode)  # type: ignore[arg-type]


def ask(writer: LLMPredictor, spec: WorldSpec, history: np.ndarray, actions: Sequence[Any], m: int) -> tuple[PromptFormat, str]:
    """The predictor's prompt format and prompt for one imagined step after ``history``
    (``(T, n, 2)`` centroids, the first ``m`` of them observed) and its ``T`` actions."""
    req = PredictionRequest.for_world(spec, history, list(actions), observed=m)
    fmt, prompt, _draft = writer._prepare(req)
    return fmt, prompt


def canonical_prompt(spec: WorldSpec, mode: str) -> str:
    """The predictor's prompt in ``mode`` for a fixed synthetic history (every object moving
    half a pixel a frame from the frame's centre, actions alternating), with the answer
    template: its checksum identifies the prompt format an adapter was trained on."""
    h, w = spec.frame_size
    m = max(3, spec.history)
    n = len(spec.object_names)
    history = np.array([[[w / 2 + 0.5 * t + i, h / 2 - 0.25 * t] for i in range(n)] for t in range(m)])
    fmt, prompt = ask(prompt_writer(spec, mode), spec, history, [t % 2 for t in range(m)], m)
    return prompt + "#".join(fmt.pieces()) + "#"
