"""The LLM predictor: Algorithm 1's prompt to a language model, its answer back to centroids.

The predictor knows the world (which coordinates are predicted, the prompt fragments, what
displacement is plausible); a *backend* knows a model. A backend that can constrain decoding
(``generate_numbers``) writes only digits into the template's gaps, so its answer always
parses; any backend can ``complete`` free text, which is parsed with
:func:`fwm_gym.predict.llm.prompt.parse_line`.

When an answer is unusable (does not parse, or fails the guard's checks: a displacement past the
request's ``max_step``, say) the predictor resamples up to ``max_resamples`` times; if none is
usable it answers NaN with the problems in its stats, and the guard
(:func:`fwm_gym.predict.guard.guarded`) puts constant velocity in its place, counted.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.predict.guard import guarded, unusable
from fwm_gym.predict.kinematic import constant_velocity
from fwm_gym.predict.llm.backend import BackendError, LLMBackend, NumberJob, SamplingConfig
from fwm_gym.predict.llm.prompt import Field, ParseError, PromptFormat, format_number
from fwm_gym.spec import WorldSpec

__all__ = ["LLMPredictor"]


class LLMPredictor(BasePredictor):
    """Predicts the next centroids with a language model.

    Args:
        spec: the world (its prompt fragments; what is predicted comes with each request).
        backend: the model, e.g. :class:`fwm_gym.predict.llm.transformers_backend.TransformersBackend`.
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
        super().__init__()
        self.spec = spec
        self.backend = backend
        self.deterministic = backend.deterministic
        self.batched = backend.batched
        self.sampling = sampling or SamplingConfig()
        self.decoding = decoding
        self.max_resamples = max_resamples
        self.max_context_steps = max_context_steps
        self._window_start: dict[int, int] = {}
        self._lines: dict[int, tuple] = {}  # slot -> (key, latents, actions, formatted lines)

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
        lines: list[str] = (list(old[3][:n]) if old is not None and n else []) + [
            fmt.format_line(t0 + i, dict(zip(req.names, rows[i])), actions[i]) for i in range(n, len(rows))
        ]
        self._lines[req.slot] = (key, rows.copy(), actions, lines)
        return fmt.spec.r1 + "".join(line + "\n" for line in lines) + fmt.spec.r3.format(t=t0 + len(lines))

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        """Predictions for many envs. Their first attempts go to the backend together (one
        forward pass for all rows, or one concurrent round of requests, where it batches);
        resamples go one by one."""
        asks = [self._prepare(r) for r in requests]
        first: list[Any] = [None] * len(requests)
        if len(requests) > 1 and self.decoding == "free":
            first = self.backend.complete_batch([(r.slot, prompt.rstrip(" ")) for r, (_, prompt, _) in zip(requests, asks)], self.sampling)
        elif len(requests) > 1:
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
        fields = [Field(n, c) for n, row in zip(req.names, req.mask) for c, on in zip(("x", "y"), row) if on]
        fmt = PromptFormat(self.spec.prompt, fields)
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
            problem = unusable(req, xy)
            if problem is not None:
                problems.append(problem)
                continue
            stats["attempts"] = attempt + 1
            return Prediction(xy, None if attempt == 0 else "resample", stats)
        stats["attempts"] = self.max_resamples + 1
        stats["problems"] = problems
        return guarded(req, Prediction(np.full_like(last, np.nan), None, stats))  # the guard's counted fallback
