"""The LLM predictor: Algorithm 1's prompt to a language model, its answer back to centroids.

The predictor knows the world (which coordinates are predicted, the prompt fragments, what
displacement is plausible); a *backend* knows a model. A backend that can constrain decoding
(``generate_numbers``) writes only digits into the template's gaps, so its answer always
parses; any backend can ``complete`` free text, which is parsed with
:func:`fwm_gym.prompt.parse_line`.

When an answer is unusable (does not parse, or moves an object further in one step than the
spec's ``max_step_fraction`` allows) the predictor resamples up to ``max_resamples`` times,
then falls back to constant velocity. Each fallback is reported in :class:`Prediction`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from fwm_gym.predict.base import Prediction, PredictionRequest
from fwm_gym.predict.kinematic import constant_velocity
from fwm_gym.prompt import NumberGrammar, ParseError, PromptFormat, format_number
from fwm_gym.spec import WorldSpec

__all__ = ["SamplingConfig", "LLMBackend", "LLMPredictor", "BackendError", "NumberJob"]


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


class LLMBackend(Protocol):
    """What :class:`LLMPredictor` needs from a model."""

    supports_constrained: bool

    def reset(self, slot: int, seed: int | None) -> None: ...

    def generate_numbers(
        self,
        slot: int,
        prompt: str,
        pieces: Sequence[str],
        grammar: NumberGrammar,
        sampling: SamplingConfig,
        draft: Sequence[str] | None = None,
    ) -> tuple[list[str], dict[str, Any]]:
        """Feed ``prompt``, then each piece followed by a number drawn under ``grammar``.

        ``draft`` is a guess of the numbers that a backend may verify to save forward passes;
        it must not change the answer.
        """
        ...

    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        """Free-form continuation of ``prompt``."""
        ...

    # Optional: ``generate_numbers_batch(jobs: Sequence[NumberJob], sampling)`` (many slots in
    # shared forward passes) and ``complete_batch(jobs, sampling)`` (concurrent requests); the
    # predictor uses them for the first attempts of a batch of requests when present.


class LLMPredictor:
    """Predicts the next centroids with a language model.

    Args:
        spec: the world (prompt fragments, predicted coordinates, plausibility bound).
        backend: the model, e.g. :class:`fwm_gym.predict.transformers_backend.TransformersBackend`.
        sampling: temperature / top-p.
        decoding: ``"constrained"`` (numbers only, the default where the backend supports it)
            or ``"free"`` (free-form completion, parsed afterwards; the paper's setting).
        max_resamples: new samples drawn for an unusable answer before falling back.
        max_context_steps: history lines kept in the prompt; when exceeded, the oldest half is
            dropped at once, so that a prefix-caching backend re-reads the prompt rarely.
        on_backend_error: ``"raise"`` (default: a dead server stops the rollout with a clear
            :class:`BackendError`) or ``"fallback"`` (the failed attempt counts as unusable:
            resample, then constant velocity, counted in the prediction's stats).
    """

    def __init__(
        self,
        spec: WorldSpec,
        backend: LLMBackend,
        sampling: SamplingConfig | None = None,
        decoding: str = "constrained",
        max_resamples: int = 2,
        max_context_steps: int = 256,
        on_backend_error: str = "raise",
    ):
        if decoding not in ("constrained", "free"):
            raise ValueError(f"Expected decoding 'constrained' or 'free', got {decoding!r}")
        if decoding == "constrained" and not backend.supports_constrained:
            raise ValueError(f"Backend {type(backend).__name__} cannot constrain decoding; use decoding='free'")
        if on_backend_error not in ("raise", "fallback"):
            raise ValueError(f"Expected on_backend_error 'raise' or 'fallback', got {on_backend_error!r}")
        self.on_backend_error = on_backend_error
        if max_resamples < 0 or max_context_steps < 1:
            raise ValueError(f"Expected max_resamples >= 0 and max_context_steps >= 1, got {max_resamples}, {max_context_steps}")
        self.spec = spec
        self.backend = backend
        self.sampling = sampling or SamplingConfig()
        self.decoding = decoding
        self.max_resamples = max_resamples
        self.max_context_steps = max_context_steps
        self._window_start: dict[int, int] = {}
        self._lines: dict[int, tuple] = {}  # slot -> (key, latents, actions, formatted lines)

    def __deepcopy__(self, memo: dict) -> LLMPredictor:
        # Gymnasium deep-copies env specs (in gym.make, in Wrapper.spec), and an env made with
        # predictor=<this instance> carries it in its spec's kwargs: a copy would duplicate the
        # model (3.6 GiB per copy measured). A predictor is a handle on a model and its
        # per-slot caches, so its deep copy is itself.
        return self

    @property
    def deterministic(self) -> bool:
        """Whether a seed fixes the answers (not for a remote server)."""
        return getattr(self.backend, "deterministic", True)

    def reset(self, slot: int, seed: int | None) -> None:
        self._window_start[slot] = 0
        self._lines.pop(slot, None)
        self.backend.reset(slot, seed)

    def _prompt(self, req: PredictionRequest, fmt: PromptFormat) -> str:
        start = self._window_start.get(req.slot, 0)
        if len(req.history) - start > self.max_context_steps:
            start = len(req.history) - self.max_context_steps // 2 - 1
            self._window_start[req.slot] = start
        rows, actions, t0 = req.history[start:], list(req.actions[start:]), req.t0 + start
        # The history only grows by a line a step: the lines written for this slot's previous
        # prompt are reused as far as their latents and actions are unchanged (formatting
        # every line of a long episode for 16 envs took 15% of a batched step).
        key = (t0, req.names, fmt.spec)
        old = self._lines.get(req.slot)
        n = 0
        if old is not None and old[0] == key:
            k = min(len(old[1]), len(rows))
            same = (old[1][:k] == rows[:k]).all(axis=(1, 2)) & np.array([a is b or np.array_equal(a, b) for a, b in zip(old[2], actions)], bool)
            n = k if same.all() else int(np.argmin(same))
        lines = (old[3][:n] if n else []) + [
            fmt.format_line(t0 + i, dict(zip(req.names, rows[i])), actions[i]) for i in range(n, len(rows))
        ]
        self._lines[req.slot] = (key, rows.copy(), actions, lines)
        return fmt.spec.r1 + "".join(line + "\n" for line in lines) + fmt.spec.r3.format(t=t0 + len(lines))

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        """Predictions for many envs. Their first attempts go to the backend together when it
        batches (one forward pass for all rows, or one concurrent round of requests);
        resamples go one by one."""
        asks = [self._prepare(r) for r in requests]
        first: list[Any] = [None] * len(requests)
        if len(requests) > 1 and self.decoding == "free" and hasattr(self.backend, "complete_batch"):
            first = self.backend.complete_batch([(r.slot, prompt.rstrip(" ")) for r, (_, prompt, _) in zip(requests, asks)], self.sampling)
        elif len(requests) > 1 and self.decoding == "constrained" and hasattr(self.backend, "generate_numbers_batch"):
            jobs = [NumberJob(r.slot, prompt, fmt.pieces(), fmt.grammar, draft) for r, (fmt, prompt, draft) in zip(requests, asks)]
            try:
                answers = self.backend.generate_numbers_batch(jobs, self.sampling)
            except BackendError:
                if self.on_backend_error == "raise":
                    raise
                answers = None  # each request asks again alone, and its failure is counted there
            if answers is not None:
                first = [(self._joined(fmt, texts), st) for (fmt, _, _), (texts, st) in zip(asks, answers)]
        return [self._predict_one(r, a, f) for r, a, f in zip(requests, asks, first)]

    def _prepare(self, req: PredictionRequest) -> tuple[PromptFormat, str, list[str]]:
        """The request's prompt format, prompt and draft."""
        fmt = PromptFormat.from_spec(self.spec, req.names)
        return fmt, self._prompt(req, fmt), self._draft(req, fmt)

    @staticmethod
    def _joined(fmt: PromptFormat, texts: Sequence[str]) -> str:
        """The answer line of constrained decoding: the template's pieces and the numbers."""
        return "".join(p + v for p, v in zip(fmt.pieces(), texts))

    def _draft(self, req: PredictionRequest, fmt: PromptFormat) -> list[str]:
        """A draft for a backend that verifies drafts (it never changes the answer): the
        constant-velocity guess, which is the last line itself where the model has been
        repeating it (the embedded model mostly does) and its extrapolation where the model has
        been moving the object."""
        guess = constant_velocity(req.history)
        return [format_number(float(guess[req.names.index(f.obj), f.index]), fmt.spec.decimals) for f in fmt.fields]

    def _ask(self, req: PredictionRequest, fmt: PromptFormat, prompt: str, draft: list[str]) -> tuple[str, dict[str, Any]]:
        if self.decoding == "constrained":
            texts, s = self.backend.generate_numbers(req.slot, prompt, fmt.pieces(), fmt.grammar, self.sampling, draft)
            return self._joined(fmt, texts), s
        # A completion prompt must not end in a space: the tokenizer would split it off the
        # next word (" cart"), and the model then writes something else.
        return self.backend.complete(req.slot, prompt.rstrip(" "), self.sampling)

    def _predict_one(self, req: PredictionRequest, ask: tuple[PromptFormat, str, list[str]], prefetched: Any = None) -> Prediction:
        fmt, prompt, draft = ask
        last = req.history[-1]
        max_step = self.spec.max_step_fraction * max(req.frame_size)
        stats: dict[str, Any] = {"tokens_generated": 0, "tokens_prefilled": 0, "latency_s": 0.0, "answers": []}
        problems = []
        for attempt in range(self.max_resamples + 1):
            t = time.perf_counter()
            try:
                if attempt == 0 and prefetched is not None:
                    if isinstance(prefetched, BackendError):
                        raise prefetched
                    answer, s = prefetched
                else:
                    answer, s = self._ask(req, fmt, prompt, draft)
            except BackendError as exc:
                if self.on_backend_error == "raise":
                    raise
                stats["backend_errors"] = stats.get("backend_errors", 0) + 1
                problems.append(str(exc))
                continue
            finally:
                stats["latency_s"] += time.perf_counter() - t
            stats["tokens_generated"] += s.get("tokens_generated", 0)
            stats["tokens_prefilled"] += s.get("tokens_prefilled", 0)
            for key in ("forward_passes", "draft_accepted"):
                if key in s:
                    stats[key] = stats.get(key, 0) + s[key]
            stats["answers"].append(answer)
            try:
                values = fmt.parse(answer)
            except ParseError as exc:
                problems.append(str(exc))
                continue
            xy = last.copy()
            for f, v in zip(fmt.fields, values):
                xy[req.names.index(f.obj), f.index] = v
            step = np.abs(xy - last).max()
            if step > max_step:
                problems.append(f"displacement of {step:.1f} px exceeds the {max_step:.1f} px bound")
                continue
            stats["attempts"] = attempt + 1
            return Prediction(xy, None if attempt == 0 else "resample", stats)
        stats["attempts"] = self.max_resamples + 1
        stats["problems"] = problems
        return Prediction(constant_velocity(req.history), "constant_velocity", stats)
