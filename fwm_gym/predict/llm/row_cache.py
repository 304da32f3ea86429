"""A KV cache of many token streams in one batch, with per-row holes instead of per-row crops.

Batching several imagined envs into one forward pass means their KV caches share one tensor
``(rows, kv_heads, storage, head_dim)`` per layer, yet each row has its own length, and draft
verification rejects a different number of tokens in each row. ``RowCache`` therefore keeps,
for every storage column of every row, the *real* position of the token stored there, or -1
for a hole (a padding token, or a rejected draft token). Attention masks are built from those
positions, not from storage columns:

* full-attention layers: key position ``<=`` query position;
* sliding-window layers: additionally query position ``-`` key position ``< window``;

and each token is fed with its real position id (RoPE), so a row's stream sees exactly what it
would see alone: holes are invisible. Holes are squeezed out (:meth:`compact`) when they grow
to a large share of the storage.

The sliding-window layers (15 of Gemma 3 270M's 18) keep their own storage, from which tokens
that have fallen behind every future query's window (and a margin of :data:`REUSE_MARGIN`
tokens more) are evicted: their memory and attention cost stay bounded by the window however
long an episode's history grows; only the full layers keep the whole history. The margin lets
a row be cut back a little and go on (:meth:`RowCache.reusable`): the next prompt may differ
from the cached tokens in its last line.

The model calls :meth:`update` from each attention layer (the ``transformers`` cache protocol's
one method that Gemma 3's attention uses); the prepared masks are handed to the model as its
``attention_mask`` mapping, so ``transformers`` builds none of its own.

Example:
    >>> import torch
    >>> cache = RowCache(rows=2, window=4)
    >>> qpos = torch.tensor([[0, 1, 2], [0, 1, -1]])  # row 1 feeds two tokens and a pad
    >>> masks = cache.masks(qpos)
    >>> masks["full_attention"][1, 0].int().tolist()  # the pad attends to itself only
    [[1, 0, 0], [1, 1, 0], [0, 0, 1]]
    >>> cache.commit(qpos); cache.lengths().tolist()
    [3, 2]
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

__all__ = ["RowCache", "REUSE_MARGIN"]

# Tokens kept in the sliding layers' storage beyond what future queries can see, so that a row
# may be cut back by up to this many tokens and go on (a prompt that differs from the cached
# one in its last line: see :meth:`RowCache.reusable`).
REUSE_MARGIN = 128


class _Store:
    """Keys/values of some layers, and the real position held in each (row, column)."""

    def __init__(self, rows: int, initial_capacity: int, device: torch.device | str | None = None):
        self.rows = rows
        self.initial_capacity = initial_capacity
        self.keys: dict[int, torch.Tensor] = {}  # layer -> (rows, heads, capacity, dim)
        self.values: dict[int, torch.Tensor] = {}
        self.pos = torch.full((rows, 0), -1, dtype=torch.long, device=device)  # (rows, storage), on the model's device

    @property
    def storage(self) -> int:
        return self.pos.shape[1]

    def grow(self, layer: int, like: torch.Tensor, need: int) -> None:
        old_k, old_v = self.keys.get(layer), self.values.get(layer)
        capacity = max(need + 64, self.initial_capacity, 2 * (old_k.shape[2] if old_k is not None else 0))
        shape = (self.rows, like.shape[1], capacity, like.shape[3])
        # Uninitialised: a column is written before any pass reads it (every row by `write`;
        # the other rows' new columns are zeroed by `merge` and `load_row`), and the memory of
        # columns never used is never touched, so a large initial capacity costs address space,
        # not memory. (Zero-filling the whole capacity cost up to 1.5 s per growth here, and
        # even copying into fresh pages costs 0.25-0.5 s for 16 rows: growth should be rare.)
        k = torch.empty(shape, dtype=like.dtype, device=like.device)
        v = torch.empty(shape, dtype=like.dtype, device=like.device)
        if old_k is not None and old_v is not None:
            n = min(self.storage, old_k.shape[2])
            k[:, :, :n] = old_k[:, :, :n]
            v[:, :, :n] = old_v[:, :, :n]
        self.keys[layer], self.values[layer] = k, v

    def write(self, layer: int, key: torch.Tensor, value: torch.Tensor, start: int):
        s, t = self.storage, key.shape[2]
        if layer not in self.keys or self.keys[layer].shape[2] < s + t:
            self.grow(layer, key, s + t)
        k, v = self.keys[layer], self.values[layer]
        k[:, :, s : s + t] = key
        v[:, :, s : s + t] = value
        return k[:, :, start : s + t], v[:, :, start : s + t]

    def valid(self) -> torch.Tensor:
        return (self.pos >= 0).sum(1)

    def commit(self, qpos: torch.Tensor) -> None:
        self.pos = torch.cat([self.pos, qpos.clone()], 1)

    def keep(self, row: int, length: int) -> None:
        self.pos[row][self.pos[row] >= length] = -1

    def trim(self) -> None:
        used = (self.pos >= 0).any(0).nonzero()
        self.pos = self.pos[:, : int(used.max()) + 1 if len(used) else 0]

    def compact(self, slack: float, minimum: int) -> bool:
        longest = int(self.valid().max()) if self.rows else 0
        if self.storage <= max(minimum, longest * (1 + slack)):
            return False
        # Each row's valid columns, in storage (= position) order, moved to the front.
        order = torch.argsort((self.pos < 0).to(torch.int8), dim=1, stable=True)[:, :longest]
        for layer in list(self.keys):
            for store in (self.keys, self.values):
                old = store[layer]
                idx = order[:, None, :, None].expand(-1, old.shape[1], -1, old.shape[3])
                old[:, :, :longest] = old[:, :, : self.storage].gather(2, idx)  # in place: no fresh pages
        self.pos = self.pos.gather(1, order)
        return True

    def select(self, idx: torch.Tensor) -> _Store:
        sub = _Store(len(idx), 0, self.pos.device)
        s = self.storage
        for layer in self.keys:
            for mine, theirs in ((self.keys, sub.keys), (self.values, sub.values)):
                old = mine[layer]
                new = old.new_empty((len(idx), old.shape[1], s + 64, old.shape[3]))
                new[:, :, :s] = old[idx, :, :s]
                theirs[layer] = new
        sub.pos = self.pos[idx].clone()
        return sub

    def merge(self, sub: _Store, idx: torch.Tensor) -> None:
        s, t = self.storage, sub.storage - self.storage
        pos = torch.full((self.rows, t), -1, dtype=torch.long, device=self.pos.device)
        pos[idx] = sub.pos[:, s:]
        for layer in sub.keys:
            if layer not in self.keys or self.keys[layer].shape[2] < s + t:
                self.grow(layer, sub.keys[layer], s + t)
            for mine, theirs in ((self.keys, sub.keys), (self.values, sub.values)):
                # Holes of the other rows must hold finite numbers: a masked NaN still poisons
                # attention (0 * NaN).
                mine[layer][:, :, s : s + t] = 0
                mine[layer][idx, :, s : s + t] = theirs[layer][:, :, s : s + t]
        self.pos = torch.cat([self.pos, pos], 1)

    def load_row(self, row: int, other: _Store) -> None:
        n, s = other.storage, self.storage
        if n > s:
            self.pos = torch.cat([self.pos, torch.full((self.rows, n - s), -1, dtype=torch.long, device=self.pos.device)], 1)
        for layer, k in other.keys.items():
            if layer not in self.keys or self.keys[layer].shape[2] < self.storage:
                self.grow(layer, k, self.storage)
            for mine, theirs in ((self.keys, other.keys), (self.values, other.values)):
                if n > s:  # new columns: holes (finite, see `merge`) in the other rows
                    mine[layer][:, :, s:n] = 0
                mine[layer][row, :, :n] = theirs[layer][0, :, :n]
        self.pos[row] = -1
        self.pos[row, :n] = other.pos[0]

    def copy_rows(self, src: torch.Tensor, dst: torch.Tensor) -> None:
        for store in (self.keys, self.values):
            for t in store.values():
                t[dst, :, : self.storage] = t[src, :, : self.storage]
        self.pos[dst] = self.pos[src]

    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for store in (self.keys, self.values) for t in store.values())


class RowCache:
    """Batched KV storage with a real position (or -1, a hole) per row and storage column.

    Args:
        rows: the batch size.
        window: the sliding window of the model's local layers (``None``: no sliding layers).
        layer_types: each layer's kind (``"full_attention"`` or ``"sliding_attention"``); the
            sliding layers get a storage of their own, bounded by the window.
        initial_capacity: storage columns reserved at first (address space; memory is used
            only as columns fill).
        device: where the positions live (the model's device: the keys and values are
            allocated where the model computes them, and masks are built next to them).
        margin: tokens the sliding layers keep beyond every future query's window, so that
            a row can be cut back by that many and go on (``None``: :data:`REUSE_MARGIN`).
    """

    def __init__(
        self,
        rows: int,
        window: int | None = None,
        layer_types: Sequence[str] = (),
        initial_capacity: int = 4096,
        device: torch.device | str | None = None,
        margin: int | None = None,
    ):
        self.rows = rows
        self.window = window
        self.margin = REUSE_MARGIN if margin is None else margin
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.sliding = {i for i, kind in enumerate(layer_types) if kind == "sliding_attention"} if window is not None else set()
        self.full = _Store(rows, initial_capacity, self.device)
        # The sliding layers' storage stays near the window: reserve that, not the whole history.
        reserve = 2 * window + 256 + self.margin if window is not None else 0
        self.slide = _Store(rows, min(initial_capacity, reserve), self.device) if window is not None and self.sliding else None
        self._slide_from = 0  # sliding layers of this pass see their storage from this column

    # -- the protocol transformers' attention layers call -----------------------------------
    def update(self, key: torch.Tensor, value: torch.Tensor, layer_idx: int, *args: Any, **kwargs: Any):
        """Store this pass's keys/values after the committed columns; return what the layer
        attends over (for a sliding layer, only the columns some query can see)."""
        if layer_idx in self.sliding and self.slide is not None:
            return self.slide.write(layer_idx, key, value, self._slide_from)
        return self.full.write(layer_idx, key, value, 0)

    def get_seq_length(self, layer_idx: int = 0) -> int:
        return self.storage

    # -- bookkeeping -------------------------------------------------------------------------
    def _stores(self) -> list[_Store]:
        return [self.full] + ([self.slide] if self.slide is not None else [])

    @property
    def storage(self) -> int:
        """Columns of the full layers' storage (tokens and holes)."""
        return self.full.storage

    @property
    def pos(self) -> torch.Tensor:
        """``(rows, storage)`` real positions of the full layers' columns (-1: hole)."""
        return self.full.pos

    def lengths(self) -> torch.Tensor:
        """Tokens per row (positions 0 .. length-1 are cached, in storage order)."""
        return self.full.valid()

    @staticmethod
    def _mask(pos: torch.Tensor, qpos: torch.Tensor, window: int | None) -> torch.Tensor:
        s, t = pos.shape[1], qpos.shape[1]
        kpos = torch.cat([pos, qpos], 1)
        q, k = qpos[:, :, None], kpos[:, None, :]
        mask = (k >= 0) & (q >= 0) & (k <= q)
        if window is not None:
            mask &= q - k < window
        pad = torch.zeros_like(mask)
        pad[:, torch.arange(t, device=pos.device), torch.arange(s, s + t, device=pos.device)] = qpos < 0
        return mask | pad

    def masks(self, qpos: torch.Tensor) -> dict[str, torch.Tensor]:
        """Boolean ``(rows, 1, T, columns)`` masks for a pass feeding tokens at ``qpos``.

        ``qpos`` is ``(rows, T)``, -1 for padding. A padding query attends to itself only, so
        that no row of the softmax is empty (an all-masked row would be NaN, and a NaN value
        poisons later layers even behind a zero weight).
        """
        qpos = qpos.to(self.device)
        out = {"full_attention": self._mask(self.full.pos, qpos, None)[:, None]}
        self._slide_from = 0
        if self.window is not None:
            if self.slide is not None:
                sliding = self._mask(self.slide.pos, qpos, self.window)
                # The columns no query of this pass can see are left out of the keys altogether.
                seen = sliding.any(1).any(0).nonzero()
                self._slide_from = int(seen.min()) if len(seen) else 0
                out["sliding_attention"] = sliding[:, None, :, self._slide_from :]
            else:  # no sliding layer is fed from this cache; the model may still ask
                out["sliding_attention"] = self._mask(self.full.pos, qpos, self.window)[:, None]
        return out

    def commit(self, qpos: torch.Tensor) -> None:
        """The pass feeding ``qpos`` is done: its columns become storage (pads as holes)."""
        qpos = qpos.to(self.device)
        for store in self._stores():
            store.commit(qpos)

    def keep(self, row: int, length: int) -> None:
        """Row ``row`` keeps its first ``length`` tokens; later ones become holes."""
        for store in self._stores():
            store.keep(row, length)

    def reusable(self, row: int, length: int) -> bool:
        """Whether row ``row`` can be cut back to its first ``length`` tokens and fed on: it
        holds them, and the sliding layers still hold every key a query at ``length`` sees
        (eviction leaves :attr:`margin` tokens more than the window)."""
        if not 0 < length <= int(self.lengths()[row]):
            return False
        if self.slide is None or self.window is None:
            return True
        # A row's held positions are one unbroken run (appended in order, cut from the top by
        # `keep`, evicted from the bottom), so its smallest one says what is left.
        held = self.slide.pos[row][self.slide.pos[row] >= 0]
        return len(held) > 0 and int(held.min()) <= max(0, length - self.window + 1)

    def trim(self) -> None:
        """Drop the storage columns at the end that are holes in every row (no copy)."""
        for store in self._stores():
            store.trim()

    def compact(self, slack: float = 0.5, minimum: int = 256) -> bool:
        """Evict from the sliding layers' storage what no future query can see (a row of
        length n will only ask from position n on; :attr:`margin` tokens more are kept, for
        a row cut back), then squeeze holes out of each storage
        where they are more than ``slack`` of it (and it is over ``minimum`` columns).
        Returns whether the full layers' storage was compacted."""
        if self.slide is not None and self.window is not None:
            horizon = self.lengths()[:, None] - self.window - self.margin
            self.slide.pos[self.slide.pos < horizon] = -1
            self.slide.trim()
            self.slide.compact(slack, minimum)
        return self.full.compact(slack, minimum)

    def select(self, rows: Sequence[int]) -> RowCache:
        """A copy of some rows (for a pass only they take part in); :meth:`merge` takes back
        the columns that pass adds."""
        idx = torch.as_tensor(list(rows), dtype=torch.long, device=self.device)
        sub = RowCache.__new__(RowCache)
        sub.rows, sub.window, sub.sliding, sub._slide_from, sub.device = len(idx), self.window, self.sliding, 0, self.device
        sub.margin = self.margin
        sub.full = self.full.select(idx)
        sub.slide = self.slide.select(idx) if self.slide is not None else None
        return sub

    def merge(self, sub: RowCache, rows: Sequence[int]) -> None:
        """Append the columns a pass added to ``sub`` (made by :meth:`select` of ``rows``); the
        other rows get holes there."""
        idx = torch.as_tensor(list(rows), dtype=torch.long, device=self.device)
        self.full.merge(sub.full, idx)
        if self.slide is not None and sub.slide is not None:
            self.slide.merge(sub.slide, idx)

    def load_row(self, row: int, other: RowCache) -> None:
        """Replace row ``row`` with the (single) row of ``other``, e.g. a prompt prefilled alone."""
        self.full.load_row(row, other.full)
        if self.slide is not None and other.slide is not None:
            self.slide.load_row(row, other.slide)

    def copy_rows(self, src: Sequence[int], dst: Sequence[int]) -> None:
        """Row ``dst[i]`` becomes a copy of row ``src[i]`` (its tokens, positions and holes):
        streams with the same tokens share what one of them computed."""
        s = torch.as_tensor(list(src), dtype=torch.long, device=self.device)
        d = torch.as_tensor(list(dst), dtype=torch.long, device=self.device)
        for store in self._stores():
            store.copy_rows(s, d)

    def nbytes(self) -> int:
        """Bytes reserved for keys and values (resident memory is what has been written)."""
        return sum(store.nbytes() for store in self._stores())
