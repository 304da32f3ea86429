"""A Hugging Face ``transformers`` causal LM as an :class:`~fwm_gym.predict.llm.LLMBackend`.

Constrained decoding (``generate_numbers``) runs its own token loop instead of ``generate``:

* **numbers only** — the template's text is fed, never generated; at each number position only
  the characters the :class:`~fwm_gym.prompt.NumberGrammar` allows are candidates;
* **restricted head** — the logits are computed only for those few tokens (a 12-row slice of
  the output embedding) instead of the whole vocabulary (262k rows for Gemma 3, most of a
  small model's per-token work); the softmax over that slice is exactly the full distribution
  renormalised to the allowed tokens;
* **prefix cache** — each slot keeps the KV cache of the tokens it has seen; when the next
  prompt extends them (the imagined history only grows), only the new tokens are fed.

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
        threads: torch intra-op threads (``None``: leave torch's setting).
    """

    supports_constrained = True

    def __init__(self, model, tokenizer, *, prefix_cache: bool = True, restricted_head: bool = True, threads: int | None = None):
        self.model = model.eval()
        self.tokenizer = tokenizer
        self.prefix_cache = prefix_cache
        self.restricted_head = restricted_head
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
        """Feed ``ids`` after the slot's cached tokens; the last position's final hidden state."""
        from transformers import DynamicCache

        if state.cache is None:
            state.cache = DynamicCache(config=self.model.config)
        out = self.model.model(input_ids=torch.tensor([ids]), use_cache=True, **{self._cache_kwarg: state.cache})
        state.ids.extend(ids)
        return out.last_hidden_state[0, -1]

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

    def _start(self, state: _Slot, ids: list[int]) -> list[int]:
        """The tokens still to feed for ``ids``: all of them unless the cache holds a prefix."""
        n = len(state.ids)
        if self.prefix_cache and state.cache is not None and 0 < n <= len(ids) and ids[:n] == state.ids:
            return ids[n:]
        state.ids, state.cache = [], None
        return ids

    @torch.inference_mode()
    def generate_numbers(
        self, slot: int, prompt: str, pieces: Sequence[str], grammar: NumberGrammar, sampling: SamplingConfig
    ) -> tuple[list[str], dict[str, Any]]:
        t = time.perf_counter()
        state = self._slot(slot)
        # The first piece is tokenised with the prompt: the open line ends in a space that
        # merges with the next word (" cart"), exactly as it will in the next step's prompt.
        pending = self._start(state, self.tokenizer(prompt + pieces[0]).input_ids)
        fed = 0
        generated = 0
        texts = []
        for i, piece in enumerate(pieces):
            if i > 0:
                pending = pending + self._encode_piece(piece)
            text = ""
            while True:
                allowed = sorted(grammar.allowed(text))
                if not allowed:
                    break
                hidden = self._forward(state, pending)
                fed += len(pending)
                logits = self._number_logits(hidden, allowed)
                ch = allowed[sample_token(logits, sampling, state.generator)]
                text += ch
                generated += 1
                pending = [self.char_ids[ch]]
            texts.append(text)
        # The last drawn token is not in the cache yet: the next prompt feeds it first.
        if not self.prefix_cache:
            state.ids, state.cache = [], None
        return texts, {"tokens_generated": generated, "tokens_prefilled": fed - generated + 1, "latency_s": time.perf_counter() - t}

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
