"""What the LLM predictor needs from a model: the backend protocol, sampling, errors.

A backend knows a model, not a world. One that can constrain decoding
(``supports_constrained``) writes only digits into the template's gaps
(:meth:`LLMBackend.generate_numbers`), so its answer always parses; any backend can
:meth:`~LLMBackend.complete` free text. The batch methods are part of the protocol:
:class:`BackendBase` gives them as loops over the single calls, and backends that share work
across rows (one forward pass, concurrent requests) override them and set ``batched``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from fwm_gym.predict.llm.prompt import NumberGrammar

__all__ = ["BackendError", "SamplingConfig", "NumberJob", "LLMBackend", "BackendBase", "Answer"]


class BackendError(RuntimeError):
    """A backend could not give an answer (a model server down after its retries, say)."""


@dataclass(frozen=True)
class SamplingConfig:
    """Top-p sampling as in the paper.

    Attributes:
        temperature: softmax temperature; 0 means greedy decoding.
        top_p: nucleus threshold: sample among the most likely tokens whose probabilities add
            up to at least ``top_p``.
        max_new_tokens: budget of a free-form completion (the constrained decoder needs none).
    """

    temperature: float = 0.7
    top_p: float = 0.9
    max_new_tokens: int = 48

    def __post_init__(self) -> None:
        if self.temperature < 0:
            raise ValueError(f"Expected temperature >= 0, got {self.temperature!r}")
        if not 0 < self.top_p <= 1:
            raise ValueError(f"Expected 0 < top_p <= 1, got {self.top_p!r}")


@dataclass
class NumberJob:
    """One stream of a batched ``generate_numbers_batch`` call: what ``generate_numbers`` takes."""

    slot: int
    prompt: str
    pieces: Sequence[str]
    grammar: NumberGrammar
    draft: Sequence[str] | None = None


Answer = tuple[Any, dict[str, Any]]  # (numbers or text, the backend's figures)


class LLMBackend(Protocol):
    """A model as the LLM predictor uses it.

    Attributes:
        supports_constrained: whether :meth:`generate_numbers` is available.
        deterministic: whether a seed fixes the answers (not for a remote server).
        batched: whether the batch methods share work across rows.
    """

    supports_constrained: bool
    deterministic: bool
    batched: bool

    def reset(self, slot: int, seed: int | None) -> None: ...

    def generate_numbers(
        self, slot: int, prompt: str, pieces: Sequence[str], grammar: NumberGrammar, sampling: SamplingConfig, draft: Sequence[str] | None = None
    ) -> tuple[list[str], dict[str, Any]]:
        """Feed ``prompt``, then each piece followed by a number drawn under ``grammar``.

        ``draft`` is a guess of the numbers that a backend may verify to save forward passes;
        it must not change the answer.
        """
        ...

    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        """Free-form continuation of ``prompt``."""
        ...

    def generate_numbers_batch(self, jobs: Sequence[NumberJob], sampling: SamplingConfig) -> list[tuple[list[str], dict[str, Any]]]:
        """``generate_numbers`` for many slots; a failure raises :class:`BackendError`."""
        ...

    def complete_batch(self, jobs: Sequence[tuple[int, str]], sampling: SamplingConfig) -> list[tuple[str, dict[str, Any]] | BackendError]:
        """``complete`` for many ``(slot, prompt)``; a failed job yields its error."""
        ...


class BackendBase:
    """Defaults of :class:`LLMBackend`: deterministic, batch calls as loops."""

    supports_constrained = False
    deterministic = True
    batched = False

    def generate_numbers(
        self, slot: int, prompt: str, pieces: Sequence[str], grammar: NumberGrammar, sampling: SamplingConfig, draft: Sequence[str] | None = None
    ) -> tuple[list[str], dict[str, Any]]:
        raise BackendError(f"{type(self).__name__} cannot constrain decoding; use decoding='free'")

    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        raise NotImplementedError

    def generate_numbers_batch(self, jobs: Sequence[NumberJob], sampling: SamplingConfig) -> list[tuple[list[str], dict[str, Any]]]:
        return [self.generate_numbers(j.slot, j.prompt, j.pieces, j.grammar, sampling, j.draft) for j in jobs]

    def complete_batch(self, jobs: Sequence[tuple[int, str]], sampling: SamplingConfig) -> list[tuple[str, dict[str, Any]] | BackendError]:
        out: list[tuple[str, dict[str, Any]] | BackendError] = []
        for slot, prompt in jobs:
            try:
                out.append(self.complete(slot, prompt, sampling))
            except BackendError as exc:
                out.append(exc)
        return out
