"""A Hugging Face ``transformers`` causal LM as an :class:`~fwm_gym.predict.llm.backend.LLMBackend`.

Constrained decoding (``generate_numbers``) runs its own token loop instead of ``generate``:

* **numbers only** — the template's text is fed, never generated; at each number position only
  the characters the :class:`~fwm_gym.predict.llm.prompt.NumberGrammar` allows are candidates;
* **restricted head** — the logits are computed only for those few tokens (a 12-row slice of
  the output embedding) instead of the whole vocabulary (262k rows for Gemma 3, most of a
  small model's per-token work); the softmax over that slice is exactly the full distribution
  renormalised to the allowed tokens;
* **prefix cache** — each slot keeps the KV cache of the tokens it has seen; the next prompt
  feeds only what follows the longest prefix it shares with them (the imagined history
  grows, and its last line may differ from what the model wrote: a clipped motion, an
  object moved by a constraint);
* **draft verification** — a small model mostly repeats the motion it has seen, so the caller
  may pass a draft of the numbers (a constant-velocity guess, say); its tokens are fed in the
  same forward pass, each number position is still drawn from the model's own distribution,
  and the tokens after the first position where the draw differs are dropped; the next pass
  feeds the drawn character and the rest of the draft again;
* **batching** — :meth:`TransformersBackend.generate_numbers_batch` decodes many slots in
  shared forward passes; their caches are rows of one :class:`~fwm_gym.predict.llm.row_cache.RowCache`,
  where rows of different lengths and rejected drafts are masked holes.

None of these change the answer: greedy decoding gives what a full-vocabulary, cache-free
masked decoder gives (``tests/test_llm_slow.py``), and a batched row what the slot gives alone
(``tests/test_batching.py``; exactly in float32, up to bf16 rounding of differently shaped
passes in bf16).

The backend takes any causal LM (:func:`load_model`: the embedded Gemma 3 270M, a GGUF file, a
Hugging Face model id or local folder) on any device, and loads it on first use, not at
construction: building an env is cheap, and a process that forks workers (Gymnasium's
``AsyncVectorEnv``) has not started torch's thread pool before the fork. At load, the fast path
is checked on the model itself: its number logits through the batched cache must equal the
model's own forward pass. Gemma 2/3, Llama, Qwen 2/3 and Mistral-style decoders pass; a model
that does not (another decoder layout, attention soft-capping, a biased or scaled head) or a
tokenizer whose number characters are not single tokens decodes with plain forward passes
instead (:func:`~fwm_gym.predict.llm.decoding.plain_numbers`), with a logged warning.
"""

from __future__ import annotations

import functools
import logging
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from fwm_gym.predict.llm.backend import BackendBase, BackendError, NumberJob, SamplingConfig
from fwm_gym.predict.llm.decoding import Group, Row, Slot, generated_numbers, plain_numbers, sample_token, twin_rows
from fwm_gym.predict.llm.fast_path import NUMBER_CHARS, FastPath
from fwm_gym.predict.llm.model_loading import check_device, load_model, model_source, resolve_device
from fwm_gym.predict.llm.prompt import NumberGrammar
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["TransformersBackend", "NumberJob", "sample_token", "load_model", "resolve_device", "check_device"]

logger = logging.getLogger(__name__)


class TransformersBackend(FastPath, BackendBase):
    """Constrained and free decoding on a ``transformers`` causal LM.

    Args:
        model: a causal LM in eval mode, or ``None``: load the embedded model on first use
            (:meth:`from_pretrained` loads any other model lazily).
        tokenizer: its tokenizer (with ``model``).
        prefix_cache: keep each slot's KV cache between calls.
        restricted_head: compute logits only over the number tokens.
        speculate: verify a caller's draft of the numbers in the same forward pass.
        threads: torch intra-op threads (``None``: leave torch's setting); set at load.
        solo_prefill: in a batched call, a row with more than this many tokens to feed (a new
            episode's prompt) is prefilled alone first, so that the other rows are not padded
            to its length.
        adapter: a LoRA adapter folder (``fwm-gym finetune``), merged into a copy of the model
            at load (:func:`fwm_gym.predict.llm.adapter.apply_adapter`); ``adapter_expect``:
            the manifest fields it must have (checked now; the base model's at load).

    Attributes:
        fast: whether the fast path runs (``None`` until the model is loaded).
        fast_problem: why it does not, if it does not.
        adapter_info: the adapter's manifest and merge check (``None`` until loaded, or without).
    """

    supports_constrained = True
    batched = True  # rows share forward passes

    def __init__(
        self,
        model=None,
        tokenizer=None,
        *,
        prefix_cache: bool = True,
        restricted_head: bool = True,
        speculate: bool = True,
        threads: int | None = None,
        solo_prefill: int = 48,
        adapter: str | os.PathLike | None = None,
        adapter_expect: dict[str, Any] | None = None,
    ):
        if adapter is not None:  # a mismatched adapter is refused before anything loads
            from fwm_gym.predict.llm.adapter import check_manifest, read_manifest

            check_manifest(read_manifest(adapter), adapter_expect or {}, f"adapter {adapter}")
        self.adapter, self.adapter_expect = adapter, adapter_expect
        self.adapter_info: dict[str, Any] | None = None
        if (model is None) != (tokenizer is None):
            raise ValueError("Expected both a model and its tokenizer, or neither (the embedded model, loaded on first use)")
        self.prefix_cache = prefix_cache
        self.restricted_head = restricted_head
        self.speculate = speculate
        self.solo_prefill = solo_prefill
        self.threads = threads
        self.fast: bool | None = None
        self.fast_problem: str | None = None
        self._given = (model, tokenizer) if model is not None else None
        self._loader: Callable[[], tuple[Any, Any]] = functools.partial(load_model, None, "auto", "auto")
        self._model: Any = None
        self._tokenizer: Any = None
        self._slots: dict[int, Slot] = {}
        self._groups: dict[tuple[int, ...], Group] = {}
        self._piece_ids: dict[str, list[int]] = {}

    @classmethod
    def from_pretrained(
        cls, model: str | os.PathLike | None = None, *, device: str = "auto", dtype: str = "auto", **options: Any
    ) -> TransformersBackend:
        """A backend whose model (see :func:`load_model`) loads on first use; the arguments are
        checked now, without loading anything or touching the GPU."""
        from fwm_gym.predict.llm.embedded import resolve_dtype

        check_device(device)
        if dtype not in ("auto", "bfloat16", "float16", "float32"):
            raise ValueError(f"Expected dtype 'auto', 'bfloat16', 'float16' or 'float32', got {dtype!r}")
        if device == "cpu" or (device == "auto" and dtype == "float16" and resolve_device("auto") == "cpu"):
            resolve_dtype(dtype, "cpu")  # float16 only on GPUs (torch.cuda.is_available() starts no CUDA context)
        if model is not None:
            model_source(model)  # a missing GGUF file is an error now
        backend = cls(**options)
        backend._loader = functools.partial(load_model, model, device, dtype)
        return backend

    # -- the model, loaded on first use ------------------------------------------------------
    @property
    def model(self):
        self._ready()
        return self._model

    @property
    def tokenizer(self):
        self._ready()
        return self._tokenizer

    @property
    def loaded(self) -> bool:
        return self._model is not None

    def _ready(self) -> None:
        if self._model is None:
            # Loaded in normal mode even when the first call runs under inference mode: the
            # process-wide shared weights must not become inference tensors.
            with torch.inference_mode(False):
                model, tokenizer = self._given if self._given is not None else self._loader()
                if self.adapter is not None:
                    from fwm_gym.predict.llm.adapter import apply_adapter

                    model, self.adapter_info = apply_adapter(model, tokenizer, self.adapter, self.adapter_expect)
            self._setup(model, tokenizer)

    def _setup(self, model, tokenizer) -> None:
        if self.threads is not None:
            torch.set_num_threads(self.threads)
        model.eval()
        config = model.config
        self.device = next(model.parameters()).device
        self.context = getattr(config, "max_position_embeddings", None)  # positions the model has
        self._pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
        self.char_ids: dict[str, int] = {}
        for ch in NUMBER_CHARS:
            ids = tokenizer(ch, add_special_tokens=False).input_ids
            if len(ids) == 1:
                self.char_ids[ch] = ids[0]
        self._model, self._tokenizer = model, tokenizer
        missing = [c for c in NUMBER_CHARS if c not in self.char_ids]
        problem = f"the characters {''.join(missing)!r} are not single tokens of its tokenizer" if missing else self._layout_problem(model)
        if problem is None:
            problem = self._probe()
        self.fast, self.fast_problem = problem is None, problem
        if problem is not None:
            how = "plain generate, parsed" if missing else "plain forward passes with its own cache, one per character"
            logger.warning("The fast path cannot run %s: %s; numbers are decoded by %s (slower)", type(model).__name__, problem, how)

    # -- slots and groups ------------------------------------------------------------------
    @torch.inference_mode()  # the cache's tensors are inference tensors
    def reset(self, slot: int, seed: int | None) -> None:
        state = self._slot(slot)
        self._forget(state)
        if seed is not None:
            state.generator.manual_seed(int(seed))

    def _slot(self, slot: int) -> Slot:
        return self._slots.setdefault(slot, Slot())

    def _forget(self, state: Slot) -> None:
        """Drop a slot's cached tokens (its row's columns become holes)."""
        if state.group is not None and state.group in self._groups:
            self._groups[state.group].cache.keep(state.row, 0)
        state.ids = []

    def _group_for(self, slots: list[int]) -> Group:
        """The batched cache that holds all of ``slots`` (other rows sit the call out), or a new
        one for exactly them; slots moved out of an old group lose their cache."""
        states = [self._slot(s) for s in slots]
        keys = {s.group for s in states}
        if len(keys) == 1 and None not in keys and all(k in self._groups for k in keys):
            (only,) = keys
            assert only is not None
            return self._groups[only]
        key = tuple(slots)
        group = Group(len(key), self.window, self.layer_types, self.device)
        for row, state in enumerate(states):
            state.ids, state.group, state.row = [], key, row
        self._groups[key] = group
        live = {s.group for s in self._slots.values()}
        for k in list(self._groups):
            if k not in live:
                del self._groups[k]
        return group

    def _check_context(self, n_prompt: int, n_more: int) -> None:
        """A clear error, not silently wrong positions, when the text outgrows the model."""
        if self.context is not None and n_prompt + n_more > self.context:
            raise BackendError(
                f"The prompt ({n_prompt} tokens, {n_more} more to generate) does not fit the model's context of "
                f"{self.context} positions; lower the predictor's max_context_steps"
            )

    def _encode_piece(self, text: str) -> list[int]:
        if text not in self._piece_ids:
            self._piece_ids[text] = self.tokenizer(text, add_special_tokens=False).input_ids
        return self._piece_ids[text]

    @torch.inference_mode()
    def generate_numbers_batch(self, jobs: Sequence[NumberJob], sampling: SamplingConfig) -> list[tuple[list[str], dict[str, Any]]]:
        """:meth:`generate_numbers` for many slots at once, in shared forward passes.

        Each row decodes exactly as it would alone (its own positions, cache and random
        stream); a row that needs more passes than the others pads the rest. ``latency_s`` in
        the stats is the whole batch's.
        """
        t0 = time.perf_counter()
        slots = [j.slot for j in jobs]
        if len(set(slots)) != len(slots):
            raise ValueError(f"Expected distinct slots in one batch, got {slots}")
        self._ready()
        if not self.fast:
            return [self._plain(job, sampling) for job in jobs]
        # The first piece is tokenised with the prompt: the open line ends in a space that
        # merges with the next word (" cart"), exactly as it will in the next step's prompt.
        encoded = [self.tokenizer(job.prompt + job.pieces[0]).input_ids for job in jobs]
        for job, ids in zip(jobs, encoded):  # before any cache is touched
            more = sum(len(self._encode_piece(p)) for p in job.pieces[1:]) + job.grammar.max_length * len(job.pieces)
            self._check_context(len(ids), more)
        cache = self._group_for(slots).cache
        rows = [self._row(job, ids, cache) for job, ids in zip(jobs, encoded)]
        twins = twin_rows(rows, jobs)
        if len(rows) > 1 or cache.rows > 1:
            for row in rows:
                if len(row.pending) > self.solo_prefill and row not in twins:
                    self._prefill_alone(row, cache)
        while True:
            cache.trim()  # alone, a rejected draft's columns are simply dropped
            active = [r for r in rows if not r.done and r not in twins]
            if not active:
                break
            plans = {r.state.row: r.plan(self.char_ids, self.speculate) for r in active}
            hidden = self._forward(cache, {k: seq for k, (seq, _) in plans.items()})
            if twins:  # the first pass only: each twin takes its leader's tokens, keys and values
                cache.copy_rows([lead.state.row for lead in twins.values()], [t.state.row for t in twins])
                for twin, lead in twins.items():
                    twin.state.ids, twin.pending = list(lead.state.ids), list(lead.pending)
                    twin.passes += 1
                    self._verify(twin, hidden[lead.state.row], *plans[lead.state.row], sampling, cache)
                    twin.shared = len(twin.state.ids) - twin.fed0  # all it holds now is the leader's
                twins = {}
            for r in active:
                seq, decisions = plans[r.state.row]
                r.passes += 1
                self._verify(r, hidden[r.state.row], seq, decisions, sampling, cache)
        cache.trim()
        cache.compact()
        latency = time.perf_counter() - t0
        return [(row.texts, self._row_stats(row, latency)) for row in rows]

    def _row(self, job: NumberJob, ids: list[int], cache: RowCache) -> Row:
        """The decoding row of ``job`` (prompt tokens ``ids``) in ``cache``; its draft is kept
        only when speculation is on and it guesses every gap with a complete number."""
        state = self._slots[job.slot]
        row = Row(self, state, job, self._pending(state, cache, ids))
        usable = self.speculate and row.draft is not None and len(row.draft) == len(row.pieces)
        if not (usable and row.draft is not None and all(job.grammar.is_complete(d) for d in row.draft)):
            row.draft = None
        return row

    def _row_stats(self, row: Row, latency: float) -> dict[str, Any]:
        """A finished row's counts (and its slot forgotten without the prefix cache)."""
        generated = sum(len(x) for x in row.texts)
        fed = len(row.state.ids) - row.fed0
        if not self.prefix_cache:
            self._forget(row.state)
        # A character drawn last may not be in the cache yet: the next prompt feeds it first.
        return {
            "tokens_generated": generated,
            "tokens_prefilled": fed - generated + len(row.pending),
            "tokens_shared": row.shared,  # of those fed and generated: taken from a twin's pass
            "forward_passes": row.passes,
            "draft_accepted": row.accepted,
            "latency_s": latency,
        }

    def _plain(self, job: NumberJob, sampling: SamplingConfig) -> tuple[list[str], dict[str, Any]]:
        """One job without the fast path (see :attr:`fast_problem`)."""
        state = self._slot(job.slot)
        n = len(self._tokenizer(job.prompt + job.pieces[0]).input_ids)
        self._check_context(n, sum(len(self._encode_piece(p)) for p in job.pieces[1:]) + job.grammar.max_length * len(job.pieces))
        if len(self.char_ids) == len(NUMBER_CHARS):
            return plain_numbers(self._model, self._tokenizer, self.char_ids, job, sampling, state.generator)
        return generated_numbers(self._model, self._tokenizer, job, sampling, state.generator)

    def generate_numbers(
        self,
        slot: int,
        prompt: str,
        pieces: Sequence[str],
        grammar: NumberGrammar,
        sampling: SamplingConfig,
        draft: Sequence[str] | None = None,
    ) -> tuple[list[str], dict[str, Any]]:
        """Numbers for the template's gaps; ``draft`` (one guess per gap) is verified on the way.

        A draft never changes the answer, only how many forward passes it takes.
        """
        return self.generate_numbers_batch([NumberJob(slot, prompt, pieces, grammar, draft)], sampling)[0]

    @torch.inference_mode()
    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        """Plain ``model.generate`` on the whole prompt (no cache reuse): the baseline path."""
        t = time.perf_counter()
        state = self._slot(slot)
        enc = self.tokenizer(prompt, return_tensors="pt").to(self.device)
        self._check_context(enc.input_ids.shape[1], sampling.max_new_tokens)
        kwargs: dict[str, Any] = {"max_new_tokens": sampling.max_new_tokens, "pad_token_id": self.tokenizer.pad_token_id}
        if sampling.temperature == 0:
            kwargs.update(do_sample=False)
        else:
            # generate() draws from torch's global generator: seed it from the slot's stream.
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=state.generator)))
            kwargs.update(do_sample=True, temperature=sampling.temperature, top_p=sampling.top_p, top_k=0)
        out = self._model.generate(**enc, **kwargs)
        new = out[0, enc.input_ids.shape[1] :]
        text = self.tokenizer.decode(new, skip_special_tokens=True)
        return text, {"tokens_generated": int(len(new)), "tokens_prefilled": int(enc.input_ids.shape[1]), "latency_s": time.perf_counter() - t}
