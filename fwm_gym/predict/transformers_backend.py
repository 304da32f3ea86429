"""A Hugging Face ``transformers`` causal LM as an :class:`~fwm_gym.predict.llm.LLMBackend`.

Constrained decoding (``generate_numbers``) runs its own token loop instead of ``generate``:

* **numbers only** — the template's text is fed, never generated; at each number position only
  the characters the :class:`~fwm_gym.prompt.NumberGrammar` allows are candidates;
* **restricted head** — the logits are computed only for those few tokens (a 12-row slice of
  the output embedding) instead of the whole vocabulary (262k rows for Gemma 3, most of a
  small model's per-token work); the softmax over that slice is exactly the full distribution
  renormalised to the allowed tokens;
* **prefix cache** — each slot keeps the KV cache of the tokens it has seen; when the next
  prompt extends them (the imagined history only grows), only the new tokens are fed;
* **draft verification** — a small model mostly repeats the motion it has seen, so the caller
  may pass a draft of the numbers (the last line's, say); all its tokens are fed in one
  forward pass, each number position is still drawn from the model's own distribution, and
  the cache is cropped back at the first position where the draw differs from the draft.

None of these change the answer: greedy decoding gives what a full-vocabulary, cache-free
masked decoder gives (``tests/test_llm_slow.py``).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from fwm_gym.predict.llm import SamplingConfig
from fwm_gym.prompt import NumberGrammar

__all__ = ["TransformersBackend", "sample_token"]

_NUMBER_CHARS = "0123456789.-"


def sample_token(logits: torch.Tensor, sampling: SamplingConfig, generator: torch.Generator | None) -> int:
    """Index drawn from 1-D ``logits`` by temperature + top-p (argmax when temperature is 0)."""
    if sampling.temperature == 0:
        return int(torch.argmax(logits))
    probs = torch.softmax(logits.float() / sampling.temperature, dim=-1)
    order = torch.argsort(probs, descending=True)
    sorted_p = probs[order]
    # Keep the smallest prefix whose mass reaches top_p (always at least the top token).
    keep = (torch.cumsum(sorted_p, 0) - sorted_p) < sampling.top_p
    kept = sorted_p * keep
    choice = torch.multinomial(kept / kept.sum(), 1, generator=generator)
    return int(order[choice])


@dataclass
class _Slot:
    ids: list[int] = field(default_factory=list)  # tokens whose keys/values are in `cache`
    cache: Any = None
    generator: torch.Generator = field(default_factory=torch.Generator)


class TransformersBackend:
    """Constrained and free decoding on a ``transformers`` causal LM.

    Args:
        model: a causal LM (e.g. ``Gemma3ForCausalLM``) in eval mode.
        tokenizer: its tokenizer; every character of ``0123456789.-`` must be one token.
        prefix_cache: keep each slot's KV cache between calls.
        restricted_head: compute logits only over the number tokens.
        speculate: verify a caller's draft of the numbers in one forward pass.
        threads: torch intra-op threads (``None``: leave torch's setting).
    """

    supports_constrained = True

    def __init__(
        self,
        model,
        tokenizer,
        *,
        prefix_cache: bool = True,
        restricted_head: bool = True,
        speculate: bool = True,
        threads: int | None = None,
    ):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.prefix_cache = prefix_cache
        self.restricted_head = restricted_head
        self.speculate = speculate
        if threads is not None:
            torch.set_num_threads(threads)
        self.char_ids: dict[str, int] = {}
        for ch in _NUMBER_CHARS:
            ids = tokenizer(ch, add_special_tokens=False).input_ids
            if len(ids) != 1:
                raise ValueError(f"Expected {ch!r} to be a single token of this tokenizer, got ids {ids}")
            self.char_ids[ch] = ids[0]
        self._id_char = {i: c for c, i in self.char_ids.items()}
        head = model.get_output_embeddings().weight
        self._num_head = head[[self.char_ids[c] for c in _NUMBER_CHARS]].detach()
        self._char_row = {c: i for i, c in enumerate(_NUMBER_CHARS)}
        self.softcap = getattr(model.config, "final_logit_softcapping", None)
        # transformers 5.2x renamed the decoder's `past_key_values` argument to `cache`.
        params = inspect.signature(model.model.forward).parameters
        self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        self._slots: dict[int, _Slot] = {}
        self._piece_ids: dict[str, list[int]] = {}

    # -- slots -------------------------------------------------------------------------------
    def reset(self, slot: int, seed: int | None) -> None:
        state = self._slots.setdefault(slot, _Slot())
        state.ids, state.cache = [], None
        if seed is not None:
            state.generator.manual_seed(int(seed))

    def _slot(self, slot: int) -> _Slot:
        return self._slots.setdefault(slot, _Slot())

    def _encode_piece(self, text: str) -> list[int]:
        if text not in self._piece_ids:
            self._piece_ids[text] = self.tokenizer(text, add_special_tokens=False).input_ids
        return self._piece_ids[text]

    # -- model calls -------------------------------------------------------------------------
    def _forward(self, state: _Slot, ids: list[int]) -> torch.Tensor:
        """Feed ``ids`` after the slot's cached tokens; the final hidden state of each of them."""
        from transformers import DynamicCache

        if state.cache is None:
            # A plain (non-sliding) cache: it can be cropped back after a rejected draft at
            # any length; the model's sliding-window layers still mask to their window.
            state.cache = DynamicCache()
        out = self.model.model(input_ids=torch.tensor([ids]), use_cache=True, **{self._cache_kwarg: state.cache})
        state.ids.extend(ids)
        return out.last_hidden_state[0]

    def _crop(self, state: _Slot, keep: int) -> None:
        """Drop the cached tokens after the first ``keep``."""
        drop = len(state.ids) - keep
        if drop > 0:
            state.cache.crop(-drop)
            del state.ids[keep:]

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

    def _choose(self, hidden: torch.Tensor, text: str, grammar: NumberGrammar, sampling: SamplingConfig, state: _Slot) -> str:
        allowed = sorted(grammar.allowed(text))
        return allowed[sample_token(self._number_logits(hidden, allowed), sampling, state.generator)]

    def _start(self, state: _Slot, ids: list[int]) -> list[int]:
        """The tokens still to feed for ``ids``: all of them unless the cache holds a prefix."""
        n = len(state.ids)
        if self.prefix_cache and state.cache is not None and 0 < n < len(ids) and ids[:n] == state.ids:
            return ids[n:]
        state.ids, state.cache = [], None
        return ids

    def _speculate(self, state, pending, pieces, draft, grammar, sampling, texts) -> tuple[int, bool, list[int]]:
        """Feed the draft's numbers in one forward pass and keep the prefix the model agrees with.

        Each number position is drawn from the model's own distribution given the tokens before
        it (exactly as sequential decoding would draw it); while the draw equals the draft, the
        draft token's keys and values are already cached. At the first disagreement the cache is
        cropped back. Returns ``(field, piece_fed, pending)`` to continue sequential decoding
        (``texts`` then ends with that field's digits so far).
        """
        seq = list(pending)
        slots = []  # per field: positions in seq of its draft digits
        for f, number in enumerate(draft):
            if f > 0:
                seq += self._encode_piece(pieces[f])
            slots.append(list(range(len(seq), len(seq) + len(number))))
            seq += [self.char_ids[c] for c in number]
        base = len(state.ids)
        hidden = self._forward(state, seq)
        for f, number in enumerate(draft):
            text = ""
            # Draft numbers are complete under the grammar, so a draw that agrees with every
            # digit ends exactly where the draft does.
            for k, p in enumerate(slots[f]):
                ch = self._choose(hidden[p - 1], text, grammar, sampling, state)
                text += ch
                if ch != number[k]:
                    self._crop(state, base + p)
                    texts.append(text)
                    return f, True, [self.char_ids[ch]]
            texts.append(text)
        return len(pieces), True, []

    @torch.inference_mode()
    def generate_numbers(
        self,
        slot: int,
        prompt: str,
        pieces: Sequence[str],
        grammar: NumberGrammar,
        sampling: SamplingConfig,
        draft: Sequence[str] | None = None,
    ) -> tuple[list[str], dict[str, Any]]:
        """Numbers for the template's gaps; ``draft`` (one guess per gap) is verified at once.

        A draft never changes the answer, only how many forward passes it takes.
        """
        t = time.perf_counter()
        state = self._slot(slot)
        # The first piece is tokenised with the prompt: the open line ends in a space that
        # merges with the next word (" cart"), exactly as it will in the next step's prompt.
        pending = self._start(state, self.tokenizer(prompt + pieces[0]).input_ids)
        fed0 = len(state.ids)
        passes = 0
        texts: list[str] = []
        field, piece_fed = 0, True
        usable = draft is not None and self.speculate and len(draft) == len(pieces)
        if usable and all(grammar.is_complete(d) for d in draft) and len(pending) > 0:
            field, piece_fed, pending = self._speculate(state, pending, pieces, list(draft), grammar, sampling, texts)
            passes += 1
        accepted = sum(len(x) for x in texts) - len(pending)
        for f in range(field, len(pieces)):
            if not piece_fed:
                pending = pending + self._encode_piece(pieces[f])
            piece_fed = False
            text = texts.pop() if len(texts) > f else ""
            while grammar.allowed(text):
                hidden = self._forward(state, pending)[-1]
                passes += 1
                ch = self._choose(hidden, text, grammar, sampling, state)
                text += ch
                pending = [self.char_ids[ch]]
            texts.append(text)
        generated = sum(len(x) for x in texts)
        fed = len(state.ids) - fed0
        if not self.prefix_cache:
            state.ids, state.cache = [], None
        # A token drawn last may not be in the cache yet: the next prompt feeds it first.
        stats = {
            "tokens_generated": generated,
            "tokens_prefilled": fed - generated + len(pending),
            "forward_passes": passes,
            "draft_accepted": accepted if usable else 0,
            "latency_s": time.perf_counter() - t,
        }
        return texts, stats

    @torch.inference_mode()
    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        """Plain ``model.generate`` on the whole prompt (no cache reuse): the baseline path."""
        t = time.perf_counter()
        state = self._slot(slot)
        enc = self.tokenizer(prompt, return_tensors="pt")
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
