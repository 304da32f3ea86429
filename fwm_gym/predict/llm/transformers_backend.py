"""A Hugging Face ``transformers`` causal LM as an :class:`~fwm_gym.predict.llm.backend.LLMBackend`.

Constrained decoding (``generate_numbers``) runs its own token loop instead of ``generate``:

* **numbers only** — the template's text is fed, never generated; at each number position only
  the characters the :class:`~fwm_gym.predict.llm.prompt.NumberGrammar` allows are candidates;
* **restricted head** — the logits are computed only for those few tokens (a 12-row slice of
  the output embedding) instead of the whole vocabulary (262k rows for Gemma 3, most of a
  small model's per-token work); the softmax over that slice is exactly the full distribution
  renormalised to the allowed tokens;
* **prefix cache** — each slot keeps the KV cache of the tokens it has seen; when the next
  prompt extends them (the imagined history only grows), only the new tokens are fed;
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
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Sequence
from typing import Any

import torch

from fwm_gym.predict.llm.backend import BackendBase, BackendError, NumberJob, SamplingConfig
from fwm_gym.predict.llm.decoding import ATTENTION, Group, Row, Slot, sample_token
from fwm_gym.predict.llm.prompt import NumberGrammar
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["TransformersBackend", "NumberJob", "sample_token"]

_NUMBER_CHARS = "0123456789.-"


class TransformersBackend(BackendBase):
    """Constrained and free decoding on a ``transformers`` causal LM.

    Args:
        model: a causal LM (e.g. ``Gemma3ForCausalLM``) in eval mode.
        tokenizer: its tokenizer; every character of ``0123456789.-`` must be one token.
        prefix_cache: keep each slot's KV cache between calls.
        restricted_head: compute logits only over the number tokens.
        speculate: verify a caller's draft of the numbers in the same forward pass.
        threads: torch intra-op threads (``None``: leave torch's setting).
        solo_prefill: in a batched call, a row with more than this many tokens to feed (a new
            episode's prompt) is prefilled alone first, so that the other rows are not padded
            to its length.
    """

    supports_constrained = True
    batched = True  # rows share forward passes

    def __init__(
        self,
        model,
        tokenizer,
        *,
        prefix_cache: bool = True,
        restricted_head: bool = True,
        speculate: bool = True,
        threads: int | None = None,
        solo_prefill: int = 48,
    ):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.prefix_cache = prefix_cache
        self.restricted_head = restricted_head
        self.speculate = speculate
        self.solo_prefill = solo_prefill
        if threads is not None:
            torch.set_num_threads(threads)
        self.char_ids: dict[str, int] = {}
        for ch in _NUMBER_CHARS:
            ids = tokenizer(ch, add_special_tokens=False).input_ids
            if len(ids) != 1:
                raise ValueError(f"Expected {ch!r} to be a single token of this tokenizer, got ids {ids}")
            self.char_ids[ch] = ids[0]
        head = model.get_output_embeddings().weight
        self._num_head = head[[self.char_ids[c] for c in _NUMBER_CHARS]].detach()
        self._char_row = {c: i for i, c in enumerate(_NUMBER_CHARS)}
        config = model.config
        self.softcap = getattr(config, "final_logit_softcapping", None)
        self.layer_types = list(getattr(config, "layer_types", None) or ["full_attention"] * config.num_hidden_layers)
        kinds = set(self.layer_types)
        if not kinds <= {"full_attention", "sliding_attention"}:
            raise ValueError(f"Unsupported attention layer types {sorted(kinds)}")
        self.window = getattr(config, "sliding_window", None) if "sliding_attention" in kinds else None
        # transformers 5.2x renamed the decoder's `past_key_values` argument to `cache`.
        params = inspect.signature(model.model.forward).parameters
        self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        self._pad_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else 0
        self.context = getattr(config, "max_position_embeddings", None)  # positions the model has
        self._slots: dict[int, Slot] = {}
        self._groups: dict[tuple[int, ...], Group] = {}
        self._piece_ids: dict[str, list[int]] = {}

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
        group = Group(len(key), self.window, self.layer_types)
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

    # -- model calls -------------------------------------------------------------------------
    def _forward(self, cache: RowCache, feeds: dict[int, list[int]]) -> torch.Tensor:
        """Feed ``feeds[row]`` after each row's cached tokens (other rows: padding); the final
        hidden states ``(rows, T, hidden)``.

        When only a few rows take part (the last digits of a rejected draft, say), they are
        run as a batch of their own, on a copy of their cache rows, instead of padding all.
        """
        if cache.rows > 1 and len(feeds) <= cache.rows // 4:
            rows = sorted(feeds)
            sub = cache.select(rows)
            hidden = self._forward(sub, {i: feeds[r] for i, r in enumerate(rows)})
            cache.merge(sub, rows)
            out = hidden.new_zeros((cache.rows, *hidden.shape[1:]))
            out[rows] = hidden
            return out
        t = max(len(ids) for ids in feeds.values())
        lengths = cache.lengths()
        input_ids = torch.full((cache.rows, t), self._pad_id, dtype=torch.long)
        qpos = torch.full((cache.rows, t), -1, dtype=torch.long)
        for row, ids in feeds.items():
            input_ids[row, : len(ids)] = torch.tensor(ids)
            qpos[row, : len(ids)] = torch.arange(len(ids)) + lengths[row]
        config = self.model.config
        saved, config._attn_implementation = config._attn_implementation, ATTENTION
        try:
            out = self.model.model(
                input_ids=input_ids,
                position_ids=qpos.clamp(min=0),
                attention_mask=cache.masks(qpos),
                use_cache=True,
                **{self._cache_kwarg: cache},
            )
        finally:
            config._attn_implementation = saved
        cache.commit(qpos)
        return out.last_hidden_state

    def _number_logits(self, hidden: torch.Tensor, chars: list[str]) -> torch.Tensor:
        if self.restricted_head:
            rows = self._num_head[[self._char_row[c] for c in chars]]
            logits = rows @ hidden
        else:
            full = self.model.lm_head(hidden[None])[0]
            logits = full[[self.char_ids[c] for c in chars]]
        if self.softcap:
            logits = torch.tanh(logits / self.softcap) * self.softcap
        return logits

    def _draw(self, hidden: torch.Tensor, text: str, grammar: NumberGrammar, sampling: SamplingConfig, state: Slot) -> str:
        allowed = sorted(grammar.allowed(text))
        return allowed[sample_token(self._number_logits(hidden, allowed), sampling, state.generator)]

    def _pending(self, state: Slot, cache: RowCache, ids: list[int]) -> list[int]:
        """The tokens still to feed for ``ids``: all of them unless the cache holds a prefix."""
        n = len(state.ids)
        if self.prefix_cache and 0 < n < len(ids) and ids[:n] == state.ids:
            return ids[n:]
        cache.keep(state.row, 0)
        state.ids = []
        return ids

    def _prefill_alone(self, row: Row, cache: RowCache) -> None:
        """Feed all but the last pending token of ``row`` without the other rows: a new prompt
        in a cache of its own, then moved into the row; more tokens after a cached prefix in a
        pass of this row only."""
        ids = row.pending[:-1]
        if row.state.ids:
            self._forward(cache, {row.state.row: ids})
        else:
            solo = RowCache(1, self.window, self.layer_types, initial_capacity=0)
            self._forward(solo, {0: ids})
            cache.load_row(row.state.row, solo)
        row.state.ids.extend(ids)
        row.pending = row.pending[-1:]

    def _verify(self, row: Row, hidden: torch.Tensor, seq: list[int], decisions, sampling: SamplingConfig, cache: RowCache) -> None:
        """Draw each decision's character from the model; keep the fed tokens up to the first
        draw that differs from the draft's guess (or has none)."""
        state = row.state
        base = len(state.ids)
        for index, guess in decisions:
            ch = self._draw(hidden[index], row.text, row.grammar, sampling, state)
            row.text += ch
            row.close_field()
            if ch == guess:
                row.accepted += 1
                continue
            state.ids.extend(seq[: index + 1])
            cache.keep(state.row, base + index + 1)
            row.pending = [self.char_ids[ch]]
            if not row.done and row.text == "":
                row.pending += row.pieces[len(row.texts)]
            return
        state.ids.extend(seq)  # every guess held: the whole draft is cached
        row.pending = []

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
        # The first piece is tokenised with the prompt: the open line ends in a space that
        # merges with the next word (" cart"), exactly as it will in the next step's prompt.
        encoded = [self.tokenizer(job.prompt + job.pieces[0]).input_ids for job in jobs]
        for job, ids in zip(jobs, encoded):  # before any cache is touched
            more = sum(len(self._encode_piece(p)) for p in job.pieces[1:]) + job.grammar.max_length * len(job.pieces)
            self._check_context(len(ids), more)
        group = self._group_for(slots)
        cache = group.cache
        rows = []
        for job, ids in zip(jobs, encoded):
            state = self._slots[job.slot]
            row = Row(self, state, job, self._pending(state, cache, ids))
            usable = self.speculate and row.draft is not None and len(row.draft) == len(row.pieces)
            if not (usable and row.draft is not None and all(job.grammar.is_complete(d) for d in row.draft)):
                row.draft = None
            rows.append(row)
        if len(rows) > 1 or cache.rows > 1:
            for row in rows:
                if len(row.pending) > self.solo_prefill:
                    self._prefill_alone(row, cache)
        while True:
            cache.trim()  # alone, a rejected draft's columns are simply dropped
            active = [r for r in rows if not r.done]
            if not active:
                break
            plans = {r.state.row: r.plan(self.char_ids, self.speculate) for r in active}
            hidden = self._forward(cache, {k: seq for k, (seq, _) in plans.items()})
            for r in active:
                seq, decisions = plans[r.state.row]
                r.passes += 1
                self._verify(r, hidden[r.state.row], seq, decisions, sampling, cache)
        cache.trim()
        cache.compact()
        latency = time.perf_counter() - t0
        results = []
        for row in rows:
            generated = sum(len(x) for x in row.texts)
            fed = len(row.state.ids) - row.fed0
            if not self.prefix_cache:
                self._forget(row.state)
            # A character drawn last may not be in the cache yet: the next prompt feeds it first.
            stats = {
                "tokens_generated": generated,
                "tokens_prefilled": fed - generated + len(row.pending),
                "forward_passes": row.passes,
                "draft_accepted": row.accepted,
                "latency_s": latency,
            }
            results.append((row.texts, stats))
        return results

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
        enc = self.tokenizer(prompt, return_tensors="pt")
        self._check_context(enc.input_ids.shape[1], sampling.max_new_tokens)
        kwargs: dict[str, Any] = {"max_new_tokens": sampling.max_new_tokens, "pad_token_id": self.tokenizer.pad_token_id}
        if sampling.temperature == 0:
            kwargs.update(do_sample=False)
        else:
            # generate() draws from torch's global generator: seed it from the slot's stream.
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=state.generator)))
            kwargs.update(do_sample=True, temperature=sampling.temperature, top_p=sampling.top_p, top_k=0)
        out = self.model.generate(**enc, **kwargs)
        new = out[0, enc.input_ids.shape[1] :]
        text = self.tokenizer.decode(new, skip_special_tokens=True)
        return text, {"tokens_generated": int(len(new)), "tokens_prefilled": int(enc.input_ids.shape[1]), "latency_s": time.perf_counter() - t}
