"""The LLM predictor: Algorithm 1's prompt to a language model, its answer back to centroids.

The predictor knows the world (the prompt fragments, the mode of the lines); each request says
which coordinates are predicted and what displacement is plausible; a *backend* knows a model.
A backend that can constrain decoding (``generate_numbers``) writes only digits into the
template's gaps, so its answer always parses; any backend can ``complete`` free text, which is
parsed with :func:`fwm_gym.predict.llm.prompt.parse_line`.

The *mode* (:mod:`fwm_gym.predict.llm.modes`) decides what the lines hold: the centroids (the
paper's), their per-frame motion, or its change. With ``samples=n`` each request is answered
``n`` times in the same batched call (rows of their own); the coordinate-wise median is the
prediction, and the samples' spread and the fraction of them that is unsafe are in its stats.

When an answer is unusable (does not parse, or fails the guard's checks: a displacement past the
request's ``max_step``, say) the predictor resamples up to ``max_resamples`` times; if none is
usable, the guard (:func:`fwm_gym.predict.guard.guarded`) puts constant velocity in its place,
counted.

With an *experience bank* (``experience=``, :class:`fwm_gym.data.experience.ExperienceBank`), the
prompt starts with worked examples: the real transitions nearest to the episode's state (its
latent, motion and the action being taken), each as a short stretch of lines in the mode's own
format ending in that transition, before the episode's lines. They are retrieved at the
episode's first imagined step and kept (``refresh=0``, the default: the prompt only grows, so
the backend's prefix cache still feeds one line a step), or retrieved again every ``refresh``
steps (each refresh re-reads the whole prompt).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.data.experience import ExperienceBank
from fwm_gym.predict.base import BasePredictor, Prediction, PredictionRequest
from fwm_gym.predict.guard import guarded, unusable
from fwm_gym.predict.llm.backend import BackendError, LLMBackend, NumberJob, SamplingConfig
from fwm_gym.predict.llm.modes import DEFAULT_MODE, Mode, get_mode
from fwm_gym.predict.llm.prompt import Field, ParseError, PromptFormat, format_number
from fwm_gym.predict.llm.sampling import default_sampling, resolve_sampling
from fwm_gym.world.safety import is_safe
from fwm_gym.world.spec import WorldSpec

__all__ = ["LLMPredictor", "EXAMPLE_ORDERS", "default_sampling", "resolve_sampling"]

EXAMPLE_ORDERS = ("nearest-last", "nearest-first")
_PROBLEM_CHARS = 300  # of a problem's message kept in the stats (it may quote a long answer)


def _short(text: str) -> str:
    return text if len(text) <= _PROBLEM_CHARS else text[:_PROBLEM_CHARS] + f"... ({len(text)} characters)"


Ask = tuple[PromptFormat, str, list[str]]  # format, prompt, draft


class LLMPredictor(BasePredictor):
    """Predicts the next centroids with a language model.

    Args:
        spec: the world (its prompt fragments and safety predicate; what is predicted comes
            with each request).
        backend: the model, e.g. :class:`fwm_gym.predict.llm.transformers_backend.TransformersBackend`.
        sampling: temperature / top-p: a :class:`SamplingConfig`, or a dict of some of its
            fields, the others the mode's defaults (:func:`default_sampling`: greedy in the
            difference modes, where a sampled digit of a motion is integrated into every later
            position; the paper's top-p sampling, temperature 0.7 and top-p 0.9, in
            ``"absolute"``); ``None``: the mode's defaults.
        mode: ``"smooth-velocity"`` (default), ``"absolute"`` (the paper's lines), ``"velocity"``
            or ``"acceleration"`` (see :mod:`fwm_gym.predict.llm.modes` and ``docs/lab/fidelity.md``).
        samples: answers per request (``> 1`` with a temperature above 0: the median is used).
        decoding: ``"constrained"`` (numbers only, the default where the backend supports it)
            or ``"free"`` (free-form completion, parsed afterwards; the paper's setting).
        max_resamples: new samples drawn for an unusable answer before falling back.
        max_context_steps: history lines kept in the prompt; when exceeded, the oldest half is
            dropped at once, so that a prefix-caching backend re-reads the prompt rarely.
        on_backend_error: ``"raise"`` (default: a dead server stops the rollout with a clear
            :class:`BackendError`) or ``"fallback"`` (the failed attempt counts as unusable:
            resample, then constant velocity, counted in the prediction's stats).
        experience: an experience bank (or a ``fwm-gym collect`` folder) whose nearest real
            transitions are written before the history as worked examples (default: none).
        examples: how many worked examples.
        example_lines: lines per example (the last one is the retrieved transition).
        example_order: ``"nearest-last"`` (the most similar next to the history) or
            ``"nearest-first"``.
        refresh: retrieve the examples again every ``refresh`` imagined steps (0: once per
            episode, at its first step).
        step_deadline_s: the longest one ``predict`` call (one step of every env it answers)
            may take, resamples included (default: the backend's ``deadline_s``, that of a
            remote backend, which then ends every request of the step by then; ``None`` on a
            local backend: unbounded). Past it no new attempt is made: with
            ``on_backend_error="fallback"`` the guard's constant velocity answers, counted in
            ``stats["deadline_passed"]``. A local backend's forward pass is not interrupted.
    """

    def __init__(
        self,
        spec: WorldSpec,
        backend: LLMBackend,
        sampling: SamplingConfig | Mapping[str, Any] | None = None,
        mode: str = DEFAULT_MODE,
        samples: int = 1,
        decoding: str = "constrained",
        max_resamples: int = 2,
        max_context_steps: int = 256,
        on_backend_error: str = "raise",
        experience: ExperienceBank | str | Path | None = None,
        examples: int = 4,
        example_lines: int = 3,
        example_order: str = "nearest-last",
        refresh: int = 0,
        step_deadline_s: float | None = None,
    ):
        if decoding not in ("constrained", "free"):
            raise ValueError(f"Expected decoding 'constrained' or 'free', got {decoding!r}")
        if decoding == "constrained" and not backend.supports_constrained:
            raise ValueError(f"Backend {type(backend).__name__} cannot constrain decoding; use decoding='free'")
        if on_backend_error not in ("raise", "fallback"):
            raise ValueError(f"Expected on_backend_error 'raise' or 'fallback', got {on_backend_error!r}")
        if max_resamples < 0 or max_context_steps < 1:
            raise ValueError(f"Expected max_resamples >= 0 and max_context_steps >= 1, got {max_resamples}, {max_context_steps}")
        if int(samples) < 1:
            raise ValueError(f"Expected samples >= 1, got {samples!r}")
        if example_order not in EXAMPLE_ORDERS:
            raise ValueError(f"Expected example_order among {list(EXAMPLE_ORDERS)}, got {example_order!r}")
        if int(examples) < 1 or int(example_lines) < 1 or int(refresh) < 0:
            raise ValueError(f"Expected examples >= 1, example_lines >= 1 and refresh >= 0, got {examples}, {example_lines}, {refresh}")
        if step_deadline_s is not None and (
            isinstance(step_deadline_s, bool) or not isinstance(step_deadline_s, (int, float)) or not step_deadline_s > 0
        ):
            raise ValueError(f"Expected step_deadline_s a number of seconds > 0 (or None), got {step_deadline_s!r}")
        super().__init__()
        if isinstance(experience, (str, Path)):
            experience = ExperienceBank.from_dataset(experience, spec)
        self.experience = experience
        self.examples, self.example_lines, self.example_order, self.refresh = int(examples), int(example_lines), example_order, int(refresh)
        self.retrievals = 0  # example blocks built (one per episode with refresh=0)
        self._examples: dict[int, tuple[int, str]] = {}  # slot -> (step retrieved at, prompt text)
        self.spec = spec
        self.backend = backend
        self.mode: Mode = get_mode(mode)
        self.samples = int(samples)
        self.deterministic = backend.deterministic
        self.batched = backend.batched
        self.sampling = resolve_sampling(sampling, self.mode)
        own = getattr(backend, "deadline_s", None)  # a remote backend's deadline of a call
        own = float(own) if isinstance(own, (int, float)) and not isinstance(own, bool) else None
        self.step_deadline_s: float | None = float(step_deadline_s) if step_deadline_s is not None else own
        self.decoding = decoding
        self.on_backend_error = on_backend_error
        self.max_resamples = max_resamples
        self.max_context_steps = max_context_steps
        self._window_start: dict[int, int] = {}
        self._lines: dict[int, tuple] = {}  # slot -> (key, values, actions, formatted lines)

    def _rows(self, slot: int) -> list[int]:
        """The backend slots (KV caches, random streams) of ``slot``'s samples."""
        return [slot * self.samples + j for j in range(self.samples)]

    def reset(self, slot: int, seed: int | None) -> None:
        self._window_start[slot] = 0
        self._lines.pop(slot, None)
        self._examples.pop(slot, None)
        for j, row in enumerate(self._rows(slot)):  # one stream per sample, none shared with other seeds
            self.backend.reset(row, seed if seed is None or self.samples == 1 else int(np.random.default_rng([seed, j]).integers(2**31)))

    def _prompt(self, req: PredictionRequest, fmt: PromptFormat) -> str:
        start = self._window_start.get(req.slot, 0)
        if len(req.history) - start > self.max_context_steps:
            start = len(req.history) - self.max_context_steps // 2 - 1
            self._window_start[req.slot] = start
            logging.getLogger(__name__).info("slot %d: prompt over max_context_steps=%d lines; oldest dropped", req.slot, self.max_context_steps)
        order = self.mode.order
        values, actions = self.mode.values(req.history[start:], max(0, req.observed - start)), list(req.actions[start:])
        # The line of frame t holds the action taken there (absolute) or the one that led to it.
        line_actions = actions[order - 1 : len(actions) - 1] if fmt.action_first else actions
        t0 = req.t0 + start + order
        # Where the objects were at each line's previous frame, for a mode that writes it (such
        # a mode writes differences: order >= 1).
        at = np.array(req.history[start:], float)[order - 1 : -1] if self.mode.positions else None
        # The history only grows by a line a step: the lines written for this slot's previous
        # prompt are reused as far as their values, actions and positions are unchanged
        # (formatting every line of a long episode for 16 envs took 15% of a batched step).
        key = (t0, req.names, fmt.spec, self.mode)
        old = self._lines.get(req.slot)
        n = 0
        if old is not None and old[0] == key:
            k = min(len(old[1]), len(values))
            same = (old[1][:k] == values[:k]).all(axis=(1, 2)) & np.array(
                [a is b or np.array_equal(a, b) for a, b in zip(old[2], line_actions)], bool
            )
            if at is not None:
                same &= (old[4][:k] == at[:k]).all(axis=(1, 2))
            n = k if same.all() else int(np.argmin(same))
        lines: list[str] = (list(old[3][:n]) if old is not None and n else []) + [
            fmt.format_line(t0 + i, dict(zip(req.names, values[i] + self.mode.offset)), line_actions[i], self._at(req.names, at, i))
            for i in range(n, len(values))
        ]
        self._lines[req.slot] = (key, values.copy(), line_actions, lines, at)
        header = fmt.spec.r1 + (self.mode.note + "\n" if self.mode.note else "") + self._worked_examples(req, fmt)
        return header + "".join(line + "\n" for line in lines) + fmt.open_line(t0 + len(lines), actions[-1], self._at(req.names, req.history[-1:], 0))

    def _at(self, names: Sequence[str], positions: np.ndarray | None, i: int) -> dict[str, Any] | None:
        """Frame ``i`` of ``positions`` by object name, for a line of a mode with positions (else
        ``None``, and ``positions`` is not read)."""
        return dict(zip(names, np.asarray(positions[i], float))) if self.mode.positions and positions is not None else None

    def _worked_examples(self, req: PredictionRequest, fmt: PromptFormat) -> str:
        """The slot's block of worked examples (empty without a bank): retrieved at the
        episode's first imagined step, and again every ``refresh`` steps."""
        bank = self.experience
        if bank is None:
            return ""
        step = len(req.history) - req.observed  # imagined steps so far
        old = self._examples.get(req.slot)
        if old is not None and (not self.refresh or step - old[0] < self.refresh):
            return old[1]
        try:
            idx = [bank.names.index(n) for n in req.names]  # bank -> request order
            back = [req.names.index(n) for n in bank.names]  # request -> bank order
        except ValueError:
            raise ValueError(f"The experience bank's objects {list(bank.names)} are not the request's {list(req.names)}") from None
        order = self.mode.order
        nb = bank.neighbours(req.history[:, back], req.actions, k=self.examples)
        blocks = []
        for i, t in zip(nb.sequence, nb.t):
            z, a = bank.window(int(i), int(t), self.example_lines, order)
            values = self.mode.values(z[:, idx])
            acts = list(a)
            line_actions = acts[order - 1 : len(acts) - 1] if fmt.action_first else acts
            t0 = int(t) + 2 - len(z) + order
            at = z[:, idx][order - 1 : -1] if self.mode.positions else None
            blocks.append(
                [
                    fmt.format_line(t0 + j, dict(zip(req.names, values[j] + self.mode.offset)), line_actions[j], self._at(req.names, at, j))
                    for j in range(len(values))
                ]
            )
        if self.example_order == "nearest-last":
            blocks.reverse()
        text = fmt.examples(blocks)
        self._examples[req.slot] = (step, text)
        self.retrievals += 1
        return text

    def predict(self, requests: Sequence[PredictionRequest]) -> list[Prediction]:
        """Predictions for many envs. The first attempts of all their samples go to the backend
        together (one forward pass for all rows, or one concurrent round of requests, where it
        batches); resamples go one by one; all of it within ``step_deadline_s``."""
        seconds = self.step_deadline_s
        until = None if seconds is None else time.monotonic() + seconds
        bound = getattr(self.backend, "deadline", None)  # a remote backend ends its requests by then
        with bound(seconds) if callable(bound) and seconds is not None else contextlib.nullcontext():
            return self._predict(requests, until)

    def _predict(self, requests: Sequence[PredictionRequest], until: float | None) -> list[Prediction]:
        asks = [self._prepare(r) for r in requests]
        jobs = [(row, r, ask) for r, ask in zip(requests, asks) for row in self._rows(r.slot)]
        first: list[Any] = [None] * len(jobs)
        if len(jobs) > 1 and self.decoding == "free":
            first = self.backend.complete_batch([(row, prompt.rstrip(" ")) for row, _, (_, prompt, _) in jobs], self.sampling)
        elif len(jobs) > 1:
            number_jobs = [NumberJob(row, prompt, fmt.pieces(), fmt.grammar, draft) for row, _, (fmt, prompt, draft) in jobs]
            try:
                answers = self.backend.generate_numbers_batch(number_jobs, self.sampling)
            except BackendError:
                if self.on_backend_error == "raise":
                    raise
                answers = None  # each request asks again alone, and its failure is counted there
            if answers is not None:
                first = [(self._joined(ask[0], texts), st) for (_, _, ask), (texts, st) in zip(jobs, answers)]
        answered = [self._predict_one(row, r, ask, f, until) for (row, r, ask), f in zip(jobs, first)]
        return [self._combine(r, answered[i * self.samples : (i + 1) * self.samples]) for i, r in enumerate(requests)]

    def _combine(self, req: PredictionRequest, samples: list[Prediction]) -> Prediction:
        """One prediction from a request's samples: the coordinate-wise median of the usable ones."""
        if len(samples) == 1:
            return samples[0]
        good = [p for p in samples if p.fallback != "constant_velocity"]
        pool = np.stack([p.xy for p in good or samples])
        stats: dict[str, Any] = {
            k: sum(p.stats.get(k, 0) for p in samples) for k in ("tokens_generated", "tokens_prefilled", "forward_passes", "tokens_shared")
        }
        stats["latency_s"] = max(p.stats.get("latency_s", 0.0) for p in samples)  # decoded together
        stats["answers"] = [a for p in samples for a in p.stats.get("answers", [])]
        stats.update(samples=len(samples), usable_samples=len(good), sample_xy=[p.xy.tolist() for p in samples], spread=np.std(pool, axis=0).tolist())
        stats["p_unsafe"] = float(np.mean([not is_safe(self.spec, dict(zip(req.names, map(tuple, p.xy)))) for p in samples]))
        return Prediction(np.median(pool, axis=0), None if good else "constant_velocity", stats)

    def _prepare(self, req: PredictionRequest) -> Ask:
        """The request's prompt format, prompt and draft."""
        fields = [Field(n, c) for n, row in zip(req.names, req.mask) for c, on in zip(("x", "y"), row) if on]
        decimals = self.spec.prompt.decimals + (1 if self.mode.order else 0)  # motions are a few tenths of a pixel
        fmt = PromptFormat(self.spec.prompt, fields, self.mode.prefix, self.mode.action_first, decimals, self.mode.positions)
        return fmt, self._prompt(req, fmt), self._draft(req, fmt)

    @staticmethod
    def _joined(fmt: PromptFormat, texts: Sequence[str]) -> str:
        """The answer line of constrained decoding: the template's pieces and the numbers."""
        return "".join(p + v for p, v in zip(fmt.pieces(), texts))

    def _draft(self, req: PredictionRequest, fmt: PromptFormat) -> list[str]:
        """A draft for a backend that verifies drafts (it never changes the answer): what the
        mode's copying model would write (:meth:`Mode.draft`)."""
        guess = self.mode.draft(req.history, req.observed)
        guess = guess + self.mode.offset
        return [format_number(float(guess[req.names.index(f.obj), f.index]), fmt.decimals) for f in fmt.fields]

    def _ask(self, row: int, fmt: PromptFormat, prompt: str, draft: list[str]) -> tuple[str, dict[str, Any]]:
        if self.decoding == "constrained":
            texts, s = self.backend.generate_numbers(row, prompt, fmt.pieces(), fmt.grammar, self.sampling, draft)
            return self._joined(fmt, texts), s
        # A completion prompt must not end in a space: the tokenizer would split it off the
        # next word (" cart"), and the model then writes something else.
        return self.backend.complete(row, prompt.rstrip(" "), self.sampling)

    def _predict_one(self, row: int, req: PredictionRequest, ask: Ask, prefetched: Any = None, until: float | None = None) -> Prediction:
        fmt, prompt, draft = ask
        last = req.history[-1]
        stats: dict[str, Any] = {"tokens_generated": 0, "tokens_prefilled": 0, "latency_s": 0.0, "answers": []}
        problems = []
        attempts = 0
        for attempt in range(self.max_resamples + 1):
            if until is not None and time.monotonic() >= until and not (attempt == 0 and prefetched is not None):
                stats["deadline_passed"] = 1
                problems.append(f"the step's deadline of {self.step_deadline_s:g} s passed after {attempt} attempts")
                break
            attempts += 1
            t = time.perf_counter()
            try:
                if attempt == 0 and prefetched is not None:
                    if isinstance(prefetched, BackendError):
                        raise prefetched
                    answer, s = prefetched
                else:
                    answer, s = self._ask(row, fmt, prompt, draft)
            except BackendError as exc:
                if self.on_backend_error == "raise":
                    raise
                stats["backend_errors"] = stats.get("backend_errors", 0) + 1
                problems.append(_short(str(exc)))
                if getattr(exc, "circuit_open", False):  # the server is not being asked: no resample
                    stats["circuit_open"] = stats.get("circuit_open", 0) + 1
                    break
                if getattr(exc, "deadline_passed", False):
                    stats["deadline_passed"] = 1
                    break
                continue
            finally:
                stats["latency_s"] += time.perf_counter() - t
            stats["tokens_generated"] += s.get("tokens_generated", 0)
            stats["tokens_prefilled"] += s.get("tokens_prefilled", 0)
            for key in ("forward_passes", "draft_accepted", "tokens_shared", "malformed_usage"):
                if key in s:
                    stats[key] = stats.get(key, 0) + s[key]
            stats["answers"].append(answer)
            try:
                parsed = fmt.parse(answer)
            except ParseError as exc:
                problems.append(_short(str(exc)))
                continue
            values = np.zeros_like(last)
            for f, v in zip(fmt.fields, parsed):
                values[req.names.index(f.obj), f.index] = v
            values -= self.mode.offset
            bounded = self.mode.bound(req.history, values, req.observed)
            clipped = int(np.count_nonzero((bounded != values) & req.mask))
            values = bounded
            if clipped:
                stats["motion_clipped"] = stats.get("motion_clipped", 0) + clipped
            xy = np.where(req.mask, self.mode.decode(req.history, values), last)
            problem = unusable(req, xy)
            if problem is not None:
                problems.append(problem)
                continue
            stats["attempts"] = attempt + 1
            return Prediction(xy, None if attempt == 0 else "resample", stats)
        stats["attempts"] = attempts
        stats["problems"] = problems
        return guarded(req, Prediction(np.full_like(last, np.nan), None, stats))  # the guard's counted fallback
