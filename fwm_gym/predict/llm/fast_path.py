"""The fast path of :class:`~fwm_gym.predict.llm.transformers_backend.TransformersBackend`
(its module docstring says what it is): the check that a model's layout allows it and the probe
that it gives the model's own logits, the batched forward pass over a
:class:`~fwm_gym.predict.llm.row_cache.RowCache`, the restricted head, the draw of a number
character, and the verification of a draft."""

from __future__ import annotations

import inspect
from typing import Any

import torch

from fwm_gym.predict.llm.backend import SamplingConfig
from fwm_gym.predict.llm.decoding import ATTENTION, Row, Slot, common_prefix, sample_token
from fwm_gym.predict.llm.prompt import NumberGrammar
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["NUMBER_CHARS", "FastPath"]

NUMBER_CHARS = "0123456789.-"
"""The characters of a number; the fast path needs each to be one token."""
_PROBE_TEXT = "t=0: cart x=75.5, pole x=75.1 y=57.3, action=1\nt=1: cart x=76.0, pole x=75.4 y=57.2, action=0\nt=2: cart x="


class FastPath:
    """The fast path's methods, mixed into the backend (which sets these attributes at load)."""

    _model: Any
    _tokenizer: Any
    _pad_id: int
    device: torch.device
    char_ids: dict[str, int]
    prefix_cache: bool
    restricted_head: bool
    layer_types: list[str]
    window: int | None
    softcap: float | None
    _cache_kwarg: str
    _num_head: torch.Tensor
    _char_row: dict[str, int]

    def _layout_problem(self, model) -> str | None:
        """Why the fast path cannot run this model's layout, or ``None`` (then :meth:`_probe`)."""
        config = model.config
        decoder = getattr(model, "model", None)
        if decoder is None or not callable(getattr(decoder, "forward", None)):
            return "it has no `.model` decoder returning hidden states"
        params = inspect.signature(decoder.forward).parameters
        # transformers 5.2x renamed the decoder's `past_key_values` argument to `cache`.
        self._cache_kwarg = "cache" if "cache" in params else "past_key_values"
        if self._cache_kwarg not in params or "position_ids" not in params:
            return "its decoder takes no cache or position ids"
        if not getattr(model, "_supports_attention_backend", False):
            return "it does not take a registered attention function"
        if getattr(config, "attn_logit_softcapping", None):
            return "its attention soft-caps the logits"
        head = model.get_output_embeddings()
        if head is None or getattr(head, "bias", None) is not None:
            return "its output head is missing or has a bias"
        if any(getattr(config, k, 1.0) not in (None, 1.0) for k in ("logit_scale", "logits_scaling")):
            return "its logits are scaled"
        n = config.num_hidden_layers
        types = getattr(config, "layer_types", None)
        if types is None:  # Mistral-style: every layer slides when a window is set
            slides = getattr(config, "sliding_window", None) is not None and getattr(config, "use_sliding_window", True)
            types = ["sliding_attention" if slides else "full_attention"] * n
        self.layer_types = list(types)
        kinds = set(self.layer_types)
        if not kinds <= {"full_attention", "sliding_attention"}:
            return f"its attention layer types {sorted(kinds)} are not full or sliding attention"
        self.window = getattr(config, "sliding_window", None) if "sliding_attention" in kinds else None
        self.softcap = getattr(config, "final_logit_softcapping", None)
        self._num_head = head.weight[[self.char_ids[c] for c in NUMBER_CHARS]].detach()
        self._char_row = {c: i for i, c in enumerate(NUMBER_CHARS)}
        return None

    @torch.inference_mode()
    def _probe(self) -> str | None:
        """The fast path checked on this model: the number logits of a text fed in two passes
        through a two-row batched cache (the other row padded) must equal those of the model's
        own forward pass."""
        ids = self._tokenizer(_PROBE_TEXT).input_ids
        other = self._tokenizer("t=9: x=1.0").input_ids
        k = max(1, len(ids) // 2)
        chars = list(NUMBER_CHARS)
        try:
            ref = self._model(input_ids=torch.tensor([ids], device=self.device)).logits[0, k:].float()
            theirs = ref[:, [self.char_ids[c] for c in chars]]
            cache = RowCache(2, self.window, self.layer_types, initial_capacity=0, device=self.device)
            self._forward(cache, {0: ids[:k], 1: other})
            hidden = self._forward(cache, {0: ids[k:]})[0, : len(ids) - k]
            ours = torch.stack([self._number_logits(h, chars) for h in hidden]).float()
        except Exception as exc:  # any failure means: not this path
            return f"its decoder does not run on the batched cache ({type(exc).__name__}: {str(exc)[:200]})"
        scale = float(theirs.abs().max().clamp(min=1.0))
        error = float((ours - theirs).abs().max()) / scale if torch.isfinite(ours).all() else float("inf")
        tolerance = 1e-3 if self._num_head.dtype == torch.float32 else 5e-2
        if not error <= tolerance:
            return f"its number logits through the batched cache differ from its own forward pass (relative error {error:.2g})"
        return None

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
        lengths = cache.lengths().tolist()
        input_ids = torch.full((cache.rows, t), self._pad_id, dtype=torch.long)
        qpos = torch.full((cache.rows, t), -1, dtype=torch.long)
        for row, ids in feeds.items():
            input_ids[row, : len(ids)] = torch.tensor(ids)
            qpos[row, : len(ids)] = torch.arange(len(ids)) + lengths[row]
        input_ids, qpos = input_ids.to(self.device), qpos.to(self.device)
        masks = cache.masks(qpos)
        kinds = set(self.layer_types)
        # A model whose layers are all of one kind gets that 4-D mask (transformers passes a
        # prepared 4-D mask through); a mixed one the mapping by layer type (Gemma 3, Qwen 2).
        mask: Any = masks if len(kinds) > 1 else masks[kinds.pop()]
        config = self._model.config
        saved, config._attn_implementation = config._attn_implementation, ATTENTION
        try:
            out = self._model.model(
                input_ids=input_ids,
                position_ids=qpos.clamp(min=0),
                attention_mask=mask,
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
            full = self._model.get_output_embeddings()(hidden[None])[0]
            logits = full[[self.char_ids[c] for c in chars]]
        if self.softcap:
            logits = torch.tanh(logits / self.softcap) * self.softcap
        return logits

    def _draw(self, hidden: torch.Tensor, text: str, grammar: NumberGrammar, sampling: SamplingConfig, state: Slot) -> str:
        allowed = sorted(grammar.allowed(text))
        # The few logits go to the CPU: the slot's random stream lives there on every device.
        return allowed[sample_token(self._number_logits(hidden, allowed).float().cpu(), sampling, state.generator)]

    def _pending(self, state: Slot, cache: RowCache, ids: list[int]) -> list[int]:
        """The tokens still to feed for ``ids``: those after the longest prefix it shares with
        the slot's cached tokens (at least the last one is fed), or all of them.

        The cached tokens are cut back to that prefix, so a prompt whose last line differs from
        what the model wrote (a clipped motion, a constraint that moved an object) costs that
        line, not a new prefill of the whole history.
        """
        n = min(common_prefix(ids, state.ids), len(ids) - 1)
        if self.prefix_cache and n > 0 and cache.reusable(state.row, n):
            cache.keep(state.row, n)  # always: the cache never holds more than ``state.ids``
            del state.ids[n:]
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
            solo = RowCache(1, self.window, self.layer_types, initial_capacity=0, device=self.device)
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
