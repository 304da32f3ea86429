"""The cached time-attention keys and values of every episode slot of a pretrained model, in one tensor.

Each slot that has been prefilled holds one row of :attr:`KeyPool.data`, of shape
``(layers, 2, rows, K, heads, context, dh)`` (``2``: keys, values); the row is the slot's for
good (a new episode on the slot overwrites it). A step of ``B`` windows reads its rows as one
batch: :meth:`KeyPool.batch` is a view of the pool where the rows are consecutive and in order
(the usual case: a vector env's slots stepping together), else a copy, and the new row's keys
are written in place at each window's length (:meth:`KeyPool.store` writes a copy's back). The
per-slot tensors this replaces copied every window's keys twice a step: stacked into one batch,
then concatenated with the new row.

Example:
    >>> pool = KeyPool(layers=1, objects=1, heads=2, context=8, head_dim=4)
    >>> pool.write(7, [(torch.ones(1, 1, 2, 3, 4), torch.zeros(1, 1, 2, 3, 4))], 0, 3)
    >>> keys, values = pool.batch(pool.locate([7]), 4)[0]
    >>> tuple(keys.shape), float(keys[0, 0, 0, 2, 0]), float(keys[0, 0, 0, 3, 0])
    ((1, 1, 2, 4, 4), 1.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["KeyPool"]


class KeyPool:
    """See the module docstring.

    Args:
        layers, objects, heads, context, head_dim: the model's blocks, object slots, attention
            heads, window length and width of a head.
    """

    def __init__(self, layers: int, objects: int, heads: int, context: int, head_dim: int) -> None:
        self.data = torch.zeros(layers, 2, 0, objects, heads, context, head_dim)
        self.row: dict[int, int] = {}

    def _row_of(self, slot: int) -> int:
        """The slot's row, given one (the pool doubled when full) the first time it is asked."""
        if slot not in self.row:
            rows = self.data.shape[2]
            if len(self.row) == rows:
                grown = torch.zeros(*self.data.shape[:2], max(1, 2 * rows), *self.data.shape[3:])
                grown[:, :, :rows] = self.data
                self.data = grown
            self.row[slot] = len(self.row)
        return self.row[slot]

    def write(self, slot: int, kv: Sequence[tuple[torch.Tensor, torch.Tensor]], b: int, rows: int) -> None:
        """Row ``b`` of a whole-window pass's keys and values (``kv``: per block, each ``(B, K,
        heads, T, dh)``), its last ``rows`` steps, as ``slot``'s first ``rows`` positions
        (``rows`` 0: the slot's row is only made)."""
        row = self._row_of(slot)
        if rows == 0:
            return
        for layer, (key, value) in enumerate(kv):
            width = key.shape[3]
            self.data[layer, 0, row, :, :, :rows] = key[b, :, :, width - rows :]
            self.data[layer, 1, row, :, :, :rows] = value[b, :, :, width - rows :]

    def locate(self, slots: Sequence[int]) -> torch.Tensor | slice:
        """Where ``slots``' rows are: a slice where they are consecutive and in order (read as a
        view), else their indices (read as a copy)."""
        rows = [self.row[s] for s in slots]
        first = rows[0]
        return slice(first, first + len(rows)) if rows == list(range(first, first + len(rows))) else torch.tensor(rows)

    def batch(self, rows: torch.Tensor | slice, length: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per block, the keys and values ``(B, K, heads, length, dh)`` of the :meth:`locate`-d
        ``rows``: a view of the pool for a slice, else a copy."""
        out = []
        for layer in range(self.data.shape[0]):
            both = self.data[layer, :, rows] if isinstance(rows, slice) else self.data[layer, :, :, :, :, :length][:, rows]
            out.append((both[0, ..., :length, :], both[1, ..., :length, :]))
        return out

    def store(self, rows: torch.Tensor | slice, position: torch.Tensor, new: Sequence[tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Write each row's new keys and values (per block ``(B, K, heads, 1, dh)``) at its
        ``position`` (needed after :meth:`batch` gave a copy; a view's were written in place)."""
        if isinstance(rows, slice):
            return
        for layer, (key, value) in enumerate(new):
            self.data[layer, 0, rows, :, :, position] = key[:, :, :, 0]
            self.data[layer, 1, rows, :, :, position] = value[:, :, :, 0]
