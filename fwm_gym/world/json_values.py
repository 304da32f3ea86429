"""What every parser of a spec's JSON shares: the path of a value in error messages, a short
``repr`` of a bad value, the error about one field of a dataclass, and the nesting limit."""

from __future__ import annotations

import reprlib
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["MAX_DEPTH", "FieldError", "at", "brief", "check_depth"]

MAX_DEPTH = 32
"""The deepest nesting of lists and objects a spec's JSON may have (the shipped ones: 7)."""

_brief_repr = reprlib.Repr()
_brief_repr.maxlevel, _brief_repr.maxstring, _brief_repr.maxother = 3, 60, 60
_brief_repr.maxlist = _brief_repr.maxtuple = _brief_repr.maxdict = 6


def at(path: str, key: str) -> str:
    """The JSON path of ``key`` in the object at ``path`` (``""``: the top)."""
    return f"{path}.{key}" if path else key


def brief(value: Any) -> str:
    """A short ``repr`` of a JSON value for a message (never the whole of a huge or deep one)."""
    return _brief_repr.repr(value)


class FieldError(ValueError):
    """A ``ValueError`` about one field of a spec's dataclass; whoever parses the JSON puts the
    path of the dataclass before ``field`` (``objects[1]`` + ``name``)."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field, self.message = field, message


def check_depth(value: Any, path: str = "", limit: int = MAX_DEPTH) -> None:
    """``ValueError`` (naming the JSON path) if ``value`` nests lists and objects deeper than
    ``limit``, or an object has a key that is not a string. Iterative: any depth is refused
    without recursion."""
    stack: list[tuple[Any, str, int]] = [(value, path, 0)]
    while stack:
        v, where, depth = stack.pop()
        items: Iterable[tuple[str, Any]]
        if isinstance(v, Mapping):
            for k in v:
                if not isinstance(k, str):
                    raise ValueError(f"{where or '$'}: expected string keys, got {brief(k)}")
            items = ((at(where, k), x) for k, x in v.items())
        elif isinstance(v, (list, tuple)):
            items = ((f"{where}[{i}]", x) for i, x in enumerate(v))
        else:
            continue
        if depth >= limit:
            raise ValueError(f"{where or '$'}: nested deeper than {limit} levels of lists and objects")
        stack.extend((x, w, depth + 1) for w, x in items)
