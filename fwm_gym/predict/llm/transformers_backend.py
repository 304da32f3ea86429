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
import inspect
import logging
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fwm_gym.predict.llm.backend import BackendBase, BackendError, NumberJob, SamplingConfig
from fwm_gym.predict.llm.decoding import ATTENTION, Group, Row, Slot, generated_numbers, plain_numbers, sample_token
from fwm_gym.predict.llm.prompt import NumberGrammar
from fwm_gym.predict.llm.row_cache import RowCache

__all__ = ["TransformersBackend", "NumberJob", "sample_token", "load_model", "resolve_device", "check_device"]

logger = logging.getLogger(__name__)

_NUMBER_CHARS = "0123456789.-"
_PROBE_TEXT = "t=0: cart x=75.5, pole x=75.1 y=57.3, action=1\nt=1: cart x=76.0, pole x=75.4 y=57.2, action=0\nt=2: cart x="


def check_device(device: str) -> str:
    """``device`` checked without touching the GPU (CUDA must not be initialised before a fork):
    ``"auto"``, ``"cpu"``, ``"cuda"``, ``"cuda:1"``, ``"mps"``, ..."""
    if device == "auto":
        return device
    try:
        torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"Expected device 'auto', 'cpu', 'cuda', 'cuda:<index>' or another torch device, got {device!r}") from exc
    return device


def resolve_device(device: str = "auto") -> str:
    """``"auto"``: ``"cuda"`` when a CUDA GPU is available, else ``"cpu"``; a named GPU that is
    not available is a ``ValueError``."""
    check_device(device)
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    kind = torch.device(device).type
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={device!r} but torch sees no CUDA GPU (torch {torch.__version__}); use device='auto' or 'cpu'")
    if kind == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device={device!r} but torch sees no MPS device; use device='auto' or 'cpu'")
    return device


def _source(model: str | os.PathLike | None) -> tuple[str, str]:
    """``(kind, reference)``: the embedded model, a GGUF file, or a Hugging Face id / folder."""
    if model is None or str(model) == "embedded":
        return "embedded", ""
    text = str(model)
    if text.lower().endswith(".gguf"):
        path = Path(text).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"GGUF model file not found: {text}")
        return "gguf", str(path.resolve())
    local = Path(text).expanduser()
    return "pretrained", str(local.resolve()) if local.exists() else text


def load_model(model: str | os.PathLike | None = None, device: str = "auto", dtype: str = "auto"):
    """``(model, tokenizer)`` of a causal LM in eval mode on ``device``, shared within a process.

    Args:
        model: ``None`` or ``"embedded"`` (the packaged Gemma 3 270M), a path to a ``.gguf``
            file (dequantised once into the cache, see :mod:`fwm_gym.predict.llm.embedded`), or
            a Hugging Face model id or local folder (``AutoModelForCausalLM.from_pretrained``).
        device: ``"auto"`` (CUDA when available, else the CPU), ``"cpu"``, ``"cuda:0"``, ...
        dtype: ``"auto"`` (:func:`~fwm_gym.predict.llm.embedded.resolve_dtype`: bf16 on a GPU or
            on a CPU with native bf16, else fp32), ``"bfloat16"``, ``"float32"``, or
            ``"float16"`` (GPUs only).
    """
    from fwm_gym.predict.llm.embedded import resolve_dtype

    kind, ref = _source(model)
    where = resolve_device(device)
    return _load(kind, ref, where, resolve_dtype(dtype, where))


@functools.lru_cache(maxsize=4)
def _load(kind: str, ref: str, device: str, dtype: str):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from fwm_gym.predict.llm import embedded

    t = time.perf_counter()
    if kind == "pretrained":
        tokenizer = AutoTokenizer.from_pretrained(ref)
        weights: str | Path = ref
    else:
        folder = embedded.embedded_model_dir() if kind == "embedded" else embedded.gguf_model_dir(ref)
        weights = embedded.ensure_weights(folder, None if kind == "embedded" else Path(ref), dtype)
        tokenizer = AutoTokenizer.from_pretrained(folder)
    model = AutoModelForCausalLM.from_pretrained(weights, dtype=getattr(torch, dtype))
    if device != "cpu":
        model = model.to(device)  # type: ignore[arg-type]  # transformers types .to oddly
    model.eval()
    name = "the embedded Gemma 3 270M" if kind == "embedded" else ref
    logger.info("Loaded %s (%s) on %s in %s in %.1f s", name, type(model).__name__, device, dtype, time.perf_counter() - t)
    return model, tokenizer


def _common_prefix(a: list[int], b: list[int]) -> int:
    """The length of the longest common prefix of two token lists."""
    n = min(len(a), len(b))
    if a[:n] == b[:n]:
        return n
    differ = np.flatnonzero(np.asarray(a[:n]) != np.asarray(b[:n]))
    return int(differ[0])


def _twins(rows: list[Row], jobs: Sequence[NumberJob]) -> dict[Row, Row]:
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


class TransformersBackend(BackendBase):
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
            _source(model)  # a missing GGUF file is an error now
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
        for ch in _NUMBER_CHARS:
            ids = tokenizer(ch, add_special_tokens=False).input_ids
            if len(ids) == 1:
                self.char_ids[ch] = ids[0]
        self._model, self._tokenizer = model, tokenizer
        missing = [c for c in _NUMBER_CHARS if c not in self.char_ids]
        problem = f"the characters {''.join(missing)!r} are not single tokens of its tokenizer" if missing else self._layout_problem(model)
        if problem is None:
            problem = self._probe()
        self.fast, self.fast_problem = problem is None, problem
        if problem is not None:
            how = "plain generate, parsed" if missing else "plain forward passes with its own cache, one per character"
            logger.warning("The fast path cannot run %s: %s; numbers are decoded by %s (slower)", type(model).__name__, problem, how)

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
        self._num_head = head.weight[[self.char_ids[c] for c in _NUMBER_CHARS]].detach()
        self._char_row = {c: i for i, c in enumerate(_NUMBER_CHARS)}
        return None

    @torch.inference_mode()
    def _probe(self) -> str | None:
        """The fast path checked on this model: the number logits of a text fed in two passes
        through a two-row batched cache (the other row padded) must equal those of the model's
        own forward pass."""
        ids = self._tokenizer(_PROBE_TEXT).input_ids
        other = self._tokenizer("t=9: x=1.0").input_ids
        k = max(1, len(ids) // 2)
        chars = list(_NUMBER_CHARS)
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
        n = min(_common_prefix(ids, state.ids), len(ids) - 1)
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
        twins = _twins(rows, jobs)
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
                "tokens_shared": row.shared,  # of those fed and generated: taken from a twin's pass
                "forward_passes": row.passes,
                "draft_accepted": row.accepted,
                "latency_s": latency,
            }
            results.append((row.texts, stats))
        return results

    def _plain(self, job: NumberJob, sampling: SamplingConfig) -> tuple[list[str], dict[str, Any]]:
        """One job without the fast path (see :attr:`fast_problem`)."""
        state = self._slot(job.slot)
        n = len(self._tokenizer(job.prompt + job.pieces[0]).input_ids)
        self._check_context(n, sum(len(self._encode_piece(p)) for p in job.pieces[1:]) + job.grammar.max_length * len(job.pieces))
        if len(self.char_ids) == len(_NUMBER_CHARS):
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
