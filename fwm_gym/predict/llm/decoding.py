"""The fast path's decoding pieces: top-p sampling, the grouped-query attention kernel, and the
per-stream state of a batched constrained decode (:class:`Slot`, :class:`Row`, :class:`Group`),
used by :class:`~fwm_gym.predict.llm.transformers_backend.TransformersBackend`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from fwm_gym.predict.llm.backend import NumberJob, SamplingConfig
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["ATTENTION", "sample_token", "grouped_attention", "Slot", "Row", "Group"]

ATTENTION = "fwm_grouped"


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


def grouped_attention(module, query, key, value, attention_mask, scaling=None, dropout=0.0, **kwargs):
    """SDPA with the key/value heads shared by their query heads (``enable_gqa``).

    ``transformers``' own SDPA path first repeats each key/value head for its query heads (4x
    for Gemma 3 270M's single KV head); with an explicit mask that copy made attention as slow
    as all the model's matrix products here. Same kernel family, no copy.
    """
    mask = attention_mask[..., : key.shape[2]] if attention_mask is not None else None
    out = torch.nn.functional.scaled_dot_product_attention(
        query, key, value, attn_mask=mask, scale=scaling, enable_gqa=key.shape[1] != query.shape[1]
    )
    return out.transpose(1, 2).contiguous(), None


def _register_attention() -> None:
    from transformers import AttentionInterface

    AttentionInterface.register(ATTENTION, grouped_attention)


_register_attention()


@dataclass
class Slot:
    ids: list[int] = field(default_factory=list)  # the tokens whose keys/values are cached
    generator: torch.Generator = field(default_factory=torch.Generator)
    group: tuple[int, ...] | None = None  # which batched cache holds them
    row: int = 0


class Row:
    """One stream's decoding state within a batched call: the fields so far, the tokens to feed
    next, and the draft's guesses still ahead."""

    def __init__(self, backend: Any, state: Slot, job: NumberJob, pending: list[int]):
        self.state, self.grammar = state, job.grammar
        self.pieces = [backend._encode_piece(p) for p in job.pieces]
        self.draft = list(job.draft) if job.draft is not None else None
        self.texts: list[str] = []
        self.text = ""
        self.pending = pending
        self.passes = self.accepted = 0
        self.fed0 = len(state.ids)

    @property
    def done(self) -> bool:
        return len(self.texts) == len(self.pieces)

    def plan(self, char_ids: dict[str, int], speculate: bool) -> tuple[list[int], list[tuple[int, str | None]]]:
        """Tokens to feed now, and the decisions they carry: ``(index whose hidden state draws
        the next character, the draft's guess of it or None)``. Feeding stops after the first
        decision without a guess."""
        seq = list(self.pending)
        decisions: list[tuple[int, str | None]] = []
        f, text = len(self.texts), self.text
        while f < len(self.pieces):
            guess = None
            if speculate and self.draft is not None:
                # The draft's character at this offset, even after the draw left the draft: the
                # rest of a number ("3.5" after "7" of a drafted "72.5") and the next numbers
                # are still good guesses, and a guess never changes what is drawn.
                d = self.draft[f]
                if len(d) > len(text) and d[len(text)] in self.grammar.allowed(text):
                    guess = d[len(text)]
            decisions.append((len(seq) - 1, guess))
            if guess is None:
                break
            seq.append(char_ids[guess])
            text += guess
            if not self.grammar.allowed(text):
                f, text = f + 1, ""
                if f < len(self.pieces):
                    seq += self.pieces[f]
        return seq, decisions

    def close_field(self) -> None:
        if not self.grammar.allowed(self.text):
            self.texts.append(self.text)
            self.text = ""


class Group:
    """The shared cache of slots batched together (row i: the group key's i-th slot)."""

    def __init__(self, rows: int, window: int | None, layer_types: Sequence[str]):
        self.cache = RowCache(rows, window, layer_types)
