"""The decoding pieces of :class:`~fwm_gym.predict.llm.transformers_backend.TransformersBackend`:
top-p sampling, the grouped-query attention kernel, the per-stream state of a batched
constrained decode (:class:`Slot`, :class:`Row`, :class:`Group`), and the plain decoders used
where the fast path cannot run (:func:`plain_numbers`, :func:`generated_numbers`)."""

from __future__ import annotations

import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from fwm_gym.predict.llm.backend import NumberJob, SamplingConfig
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["ATTENTION", "sample_token", "grouped_attention", "Slot", "Row", "Group", "plain_numbers", "generated_numbers"]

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
        self.shared = 0  # tokens a twin took from its leader's pass instead of feeding them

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

    def __init__(self, rows: int, window: int | None, layer_types: Sequence[str], device: torch.device | str | None = None):
        self.cache = RowCache(rows, window, layer_types, device=device)


def _cache_kwarg(model) -> str:
    """The name of the cache argument of ``model.forward`` (``cache`` since transformers 5.2x)."""
    import inspect

    return "cache" if "cache" in inspect.signature(model.forward).parameters else "past_key_values"


def plain_numbers(model, tokenizer, char_ids: dict[str, int], job: NumberJob, sampling: SamplingConfig, generator: torch.Generator):
    """Constrained decoding with the model's own forward pass and cache: each number character is
    drawn from the full head's logits of the grammar's allowed characters (the same
    distribution as the fast path's), one forward pass per character, no reuse across calls.
    For models the fast path cannot run; ``(numbers, stats)``."""
    t0 = time.perf_counter()
    device = next(model.parameters()).device
    kwarg = _cache_kwarg(model)
    cache = None
    passes = fed = 0

    def feed(tokens: list[int]) -> torch.Tensor:
        nonlocal cache, passes, fed
        out = model(input_ids=torch.tensor([tokens], device=device), use_cache=True, **({kwarg: cache} if cache is not None else {}))
        new = out.get("cache", None)
        cache = new if new is not None else out.get("past_key_values", None)
        passes, fed = passes + 1, fed + len(tokens)
        return out.logits[0, -1]

    logits = feed(tokenizer(job.prompt + job.pieces[0]).input_ids)
    texts: list[str] = []
    pending: list[int] = []
    for f, piece in enumerate(job.pieces):
        if f:
            logits = feed(pending + tokenizer(piece, add_special_tokens=False).input_ids)
        number = ""
        while job.grammar.allowed(number):
            allowed = sorted(job.grammar.allowed(number))
            ch = allowed[sample_token(logits[[char_ids[c] for c in allowed]].float().cpu(), sampling, generator)]
            number += ch
            if job.grammar.allowed(number):
                logits = feed([char_ids[ch]])
            else:
                pending = [char_ids[ch]]
        texts.append(number)
    generated = sum(len(t) for t in texts)
    stats = {"tokens_generated": generated, "tokens_prefilled": fed - generated + 1, "forward_passes": passes, "latency_s": time.perf_counter() - t0}
    return texts, stats


def generated_numbers(model, tokenizer, job: NumberJob, sampling: SamplingConfig, generator: torch.Generator):
    """Each gap's number from plain ``model.generate`` on the text so far, for a tokenizer whose
    number characters are not single tokens (no constraint possible): the number the answer
    starts with, or the raw answer when it starts with none (the predictor's parse then
    rejects it, counted). ``(numbers, stats)``."""
    t0 = time.perf_counter()
    device = next(model.parameters()).device
    text, texts, generated, prefilled = job.prompt, [], 0, 0
    for piece in job.pieces:
        text += piece
        enc = tokenizer(text, return_tensors="pt").to(device)
        kwargs: dict[str, Any] = {"max_new_tokens": job.grammar.max_length + 2, "pad_token_id": tokenizer.pad_token_id}
        if sampling.temperature == 0:
            kwargs.update(do_sample=False)
        else:
            torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
            kwargs.update(do_sample=True, temperature=sampling.temperature, top_p=sampling.top_p, top_k=0)
        with torch.inference_mode():
            out = model.generate(**enc, **kwargs)
        new = out[0, enc.input_ids.shape[1] :]
        answer = tokenizer.decode(new, skip_special_tokens=True)
        generated, prefilled = generated + len(new), prefilled + enc.input_ids.shape[1]
        m = re.match(job.grammar.pattern, answer)
        number = m.group(0) if m else answer.split("\n", 1)[0]
        texts.append(number)
        text += number
    return texts, {"tokens_generated": generated, "tokens_prefilled": prefilled, "latency_s": time.perf_counter() - t0}


def common_prefix(a: list[int], b: list[int]) -> int:
    """The length of the longest common prefix of two token lists."""
    n = min(len(a), len(b))
    if a[:n] == b[:n]:
        return n
    differ = np.flatnonzero(np.asarray(a[:n]) != np.asarray(b[:n]))
    return int(differ[0])


def twin_rows(rows: list[Row], jobs: Sequence[NumberJob]) -> dict[Row, Row]:
    """Rows whose first pass is another row's: the same tokens (cached and to feed), pieces,
    grammar and draft, as the samples of one request are (their prompt is the median's). Each
    twin maps to the row of its group with the most tokens cached already (its leader)."""
    groups: dict[tuple, list[Row]] = {}
    for row, job in zip(rows, jobs):
        key = (tuple(row.state.ids) + tuple(row.pending), tuple(job.pieces), job.grammar, None if row.draft is None else tuple(row.draft))
        groups.setdefault(key, []).append(row)
    twins = {}
    for group in groups.values():
        lead = max(group, key=lambda r: len(r.state.ids))
        twins.update({r: lead for r in group if r is not lead})
    return twins
