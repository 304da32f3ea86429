"""A fast reader for GGUF files, for ``transformers``' GGUF loader.

``transformers`` reads a GGUF file with ``gguf.GGUFReader`` three times when it loads a model from
one (for the tokenizer, the config and the weights). That reader slices a ``numpy.memmap``
once per element of every metadata array, and a tokenizer's arrays are long: the embedded
Gemma 3 has 262,144 tokens, each with a string, a score and a type, so one read makes about
four million memmap views (each through ``memmap.__array_finalize__`` in Python): most of the
first load (profiles in ``docs/lab/speed-avx2.md``).

:class:`FastGGUFReader` is the same reader (a subclass: the same fields, parts, tensors and
offsets) that builds metadata arrays from ``memoryview`` slices of a plain array instead, and
:func:`fast_gguf_reads` makes ``transformers`` use it, one instance per file for all three reads,
and parses the tokenizer's long arrays once, in one pass, instead of element by element in each
read. The parts the reader returns hold the same bytes and values as ``GGUFReader``'s
(``tests/test_llm_fast.py`` compares every field of the embedded model's file).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import os
import struct
import sys
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any, Literal

import numpy as np
from gguf import GGUFReader, GGUFValueType

__all__ = ["FastGGUFReader", "fast_gguf_reads"]

# GGUF's scalar value types (gguf.GGUFValueType) as struct format characters.
_FORMATS = {0: "B", 1: "b", 2: "H", 3: "h", 4: "I", 5: "i", 6: "f", 7: "?", 10: "Q", 11: "q", 12: "d"}
_STRING, _ARRAY = 8, 9


class FastGGUFReader(GGUFReader):
    """``gguf.GGUFReader`` with metadata arrays read from ``memoryview`` slices (see the module)."""

    @property  # type: ignore[override]
    def data(self) -> np.ndarray:
        return self._plain

    @data.setter
    def data(self, value: np.ndarray) -> None:
        # GGUFReader.__init__ assigns its memmap here; a plain view of it slices without
        # memmap's Python-level __array_finalize__, and memoryview slices cheaper still.
        self._memmap = value
        self._plain = value.view(np.ndarray)
        self._view = self._plain.reshape(-1).data  # a memoryview of the bytes

    def _get_field_parts(self, orig_offs: int, raw_type: int) -> tuple[int, list[Any], list[int], list[GGUFValueType]]:
        if raw_type != _ARRAY or self.byte_order != "I" or sys.byteorder != "little":
            return super()._get_field_parts(orig_offs, raw_type)
        item = int(struct.unpack_from("<I", self._view, orig_offs)[0])
        if item != _STRING and item not in _FORMATS:  # nested arrays: the reader's own way
            return super()._get_field_parts(orig_offs, raw_type)
        count = int(struct.unpack_from("<Q", self._view, orig_offs + 4)[0])
        parts: list[Any] = [self._get(orig_offs, np.uint32), self._get(orig_offs + 4, np.uint64)]
        offs, view = orig_offs + 12, self._view
        if item == _STRING:  # each string: its uint64 length, then its bytes (as GGUFReader's parts)
            for _ in range(count):
                (n,) = struct.unpack_from("<Q", view, offs)
                parts.append(view[offs : offs + 8].cast("Q"))
                parts.append(view[offs + 8 : offs + 8 + n])
                offs += 8 + n
            data = list(range(3, 3 + 2 * count, 2))
        else:
            fmt = _FORMATS[item]
            size = struct.calcsize(fmt)
            values = view[offs : offs + size * count].cast(fmt)  # type: ignore[call-overload]
            parts.extend(values[i : i + 1] for i in range(count))
            offs += size * count
            data = list(range(2, 2 + count))
        return offs - orig_offs, parts, data, [GGUFValueType(raw_type), GGUFValueType(item)]


# Metadata arrays this long (a tokenizer's tokens, scores, types and merges) are parsed here,
# not by transformers' per-element ``_gguf_parse_value``.
_LONG = 1024


def _long_arrays(reader: Any) -> dict[str, Any]:
    """The reader's long ``tokenizer.*`` arrays of strings or numbers, by name."""
    return {
        name: field
        for name, field in reader.fields.items()
        if name.startswith("tokenizer.") and len(field.data) >= _LONG and len(field.types) == 2 and int(field.types[0]) == _ARRAY
    }


def _values(field: Any) -> list[Any]:
    """What ``transformers``' ``_gguf_parse_value`` makes of each element of ``field``."""
    item = int(field.types[1])
    if item == _STRING:
        return [bytes(field.parts[i]).decode() for i in field.data]
    convert: Any = float if item in (6, 12) else bool if item == 7 else int
    return [convert(field.parts[i][0]) for i in field.data]


def _add_long_arrays(parsed: dict[str, Any], fields: dict[str, Any]) -> None:
    """Put the long arrays where ``load_gguf_checkpoint`` puts them (its renaming table), and the
    vocabulary size it takes from the tokens when the config has none."""
    from transformers.modeling_gguf_pytorch_utils import GGUF_TO_TRANSFORMERS_MAPPING

    mapping: dict[str, dict[str, dict[str, Any]]] = GGUF_TO_TRANSFORMERS_MAPPING  # type: ignore[assignment]
    for name, field in fields.items():
        prefix, _, key = name.partition(".")
        for part, renames in mapping.items():
            renamed = renames.get(prefix, {}).get(key, -1)
            if renamed not in (-1, None):
                parsed[part][renamed] = _values(field)
    tokens = parsed["tokenizer"].get("tokens")
    if "vocab_size" not in parsed["config"] and tokens is not None:
        parsed["config"]["vocab_size"] = len(tokens)


def _no_vocab_size_warning(record: logging.LogRecord) -> bool:
    """Drops ``load_gguf_checkpoint``'s warning that it cannot size the vocabulary (it cannot see
    the tokens, which :func:`_add_long_arrays` counts)."""
    return "vocab_size" not in record.getMessage()


@contextlib.contextmanager
def fast_gguf_reads() -> Iterator[None]:
    """Within the block, ``transformers`` reads GGUF files with :class:`FastGGUFReader`, each
    file once, and parses its metadata fast.

    ``transformers`` imports ``gguf.GGUFReader`` and its own ``load_gguf_checkpoint`` at each
    call, so both are swapped for the block. ``load_gguf_checkpoint`` then runs on the reader
    without the tokenizer's long arrays, which are parsed here and put in its result as it would
    (its one warning that it cannot size the vocabulary without them is filtered out: the size is
    set here); the metadata-only reads (the tokenizer's, the config's) share one parse (each caller
    gets its own copy of the dicts).
    """
    import gguf
    import transformers.modeling_gguf_pytorch_utils as hf_gguf

    readers: dict[str, Any] = {}
    parsed: dict[str, Any] = {}
    original_reader, original_load = gguf.GGUFReader, hf_gguf.load_gguf_checkpoint
    hf_logger = logging.getLogger(hf_gguf.__name__)

    def reader(path: os.PathLike[str] | str, mode: Literal["r", "r+", "c"] = "r") -> Any:
        if mode != "r":
            return original_reader(path, mode)
        key = os.path.realpath(path)
        if key not in readers:
            readers[key] = FastGGUFReader(path)
        lean = copy.copy(readers[key])
        long = _long_arrays(lean)
        lean.fields = OrderedDict((k, f) for k, f in lean.fields.items() if k not in long)
        return lean

    def load(path: Any, return_tensors: bool = False, **kwargs: Any) -> Any:
        key = os.path.realpath(path)
        if return_tensors or kwargs or key not in parsed:
            hf_logger.addFilter(_no_vocab_size_warning)
            try:
                result = original_load(path, return_tensors=return_tensors, **kwargs)
            finally:
                hf_logger.removeFilter(_no_vocab_size_warning)
            if key not in readers:  # transformers read it some other way
                readers[key] = FastGGUFReader(path)
            _add_long_arrays(result, _long_arrays(readers[key]))
            if return_tensors or kwargs:
                return result
            parsed[key] = result
        # Callers edit the dicts (the config pops keys), not the values: a copy two levels deep.
        return {part: {k: list(v) if isinstance(v, list) else v for k, v in values.items()} for part, values in parsed[key].items()}

    # transformers' weights map asks gguf for the same tensor-name table once per module of the
    # model (313 times for Gemma 3 270M, 2-3 s); the table is read, never changed: build it once.
    original_names = gguf.get_tensor_name_map
    names = functools.lru_cache(maxsize=None)(original_names)

    gguf.GGUFReader, hf_gguf.load_gguf_checkpoint = reader, load  # type: ignore[assignment,misc]
    gguf.get_tensor_name_map = names
    try:
        yield
    finally:
        gguf.GGUFReader, hf_gguf.load_gguf_checkpoint = original_reader, original_load  # type: ignore[misc]
        gguf.get_tensor_name_map = original_names
