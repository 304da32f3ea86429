"""Algorithm 1 (prompt assembly) and its inverse (answer parsing).

A prompt is ``r1``, then one line per history step::

    t=0: cart x=75.2, pole x=75.4 y=38.1, action=1

then the open line ``r3`` (``"t=4: "``) that the model completes. The line is a template of
*fields* (one per predicted coordinate); the text between the numbers comes from the template,
so a constrained decoder only ever generates digits (see :class:`NumberGrammar`), and a free-form
answer is parsed back with :func:`parse_line`.

Example:
    >>> from fwm_gym.world.spec import load_spec
    >>> fmt = PromptFormat.from_spec(load_spec("cartpole"))
    >>> fmt.format_line(3, {"cart": (75.0, 80.0), "pole": (75.25, 60.0)}, 1)
    't=3: cart x=75.0, pole x=75.2 y=60.0, action=1'
    >>> fmt.pieces()
    ['cart x=', ', pole x=', ' y=']
    >>> parse_line("cart x=75.3, pole x=75.4 y=59.9, action=0", fmt.fields)
    [75.3, 75.4, 59.9]
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from fwm_gym.world.spec import PromptSpec, WorldSpec

__all__ = ["Field", "PromptFormat", "NumberGrammar", "ParseError", "parse_line", "parse_list", "format_number", "EXAMPLES_INTRO", "EPISODE_INTRO"]

EXAMPLES_INTRO = "First, short stretches of other recorded episodes, in the same format, one block each:\n"
"""Written before the worked examples of retrieved real transitions."""
EPISODE_INTRO = "The current episode:\n"
"""Written between the worked examples and the episode's own lines."""


class ParseError(ValueError):
    """An answer that cannot be turned into the expected numbers."""


def format_number(value: float, decimals: int) -> str:
    """The number codec: fixed point, ``decimals`` digits, ``-`` sign, no exponent."""
    if not math.isfinite(value):
        raise ValueError(f"Expected a finite number to write into the prompt, got {value!r}")
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if text == "-0." + "0" * decimals else text


@dataclass(frozen=True)
class Field:
    """One predicted number: an object's coordinate."""

    obj: str
    coord: str  # "x" or "y"

    @property
    def index(self) -> int:
        return 0 if self.coord == "x" else 1


@dataclass(frozen=True)
class NumberGrammar:
    """Numbers the model may write: ``-?[0-9]{1,max_int_digits}\\.[0-9]{decimals}``.

    A number ends after its last decimal, so generation stops without an end token and the
    template's next piece follows.
    """

    decimals: int = 1
    max_int_digits: int = 4

    def allowed(self, text: str) -> set[str]:
        """Characters that may extend the number prefix ``text`` (empty set: complete)."""
        digits = set("0123456789")
        if text in ("", "-"):
            return digits | ({"-"} if text == "" else set())
        if "." in text:
            return digits if len(text.split(".", 1)[1]) < self.decimals else set()
        int_digits = len(text.lstrip("-"))
        return (digits if int_digits < self.max_int_digits else set()) | {"."}

    def is_complete(self, text: str) -> bool:
        return bool(text) and not self.allowed(text)

    @property
    def max_length(self) -> int:
        """Characters of the longest number (sign, integer digits, point, decimals)."""
        return 1 + self.max_int_digits + 1 + self.decimals

    @property
    def pattern(self) -> str:
        return rf"-?[0-9]{{1,{self.max_int_digits}}}\.[0-9]{{{self.decimals}}}"


class PromptFormat:
    """Writes history lines and the open line; knows the fields and the template pieces."""

    def __init__(
        self,
        prompt: PromptSpec,
        fields: Sequence[Field],
        prefix: str = "",
        action_first: bool = False,
        decimals: int | None = None,
        positions: bool = False,
    ):
        """Args:
        prompt: the spec's fragments.
        fields: the predicted coordinates, in line order.
        prefix: written before each coordinate's name (``"d"``: the line holds differences).
        action_first: a line starts with the action that led to it (and the open line with the
            action the predicted step answers to) instead of ending with its frame's action.
        decimals: digits after the point (default: the spec's).
        positions: after the action, a line also says where the objects were at the frame the
            action was applied at (``at cart x=75.2, pole x=0.4 y=-22.1, ``: the first object's
            position, each other's offset from it; the spec's decimals), which a line of motions
            alone does not (needs ``action_first``).
        """
        if not fields:
            raise ValueError("Expected at least one predicted field, got none")
        if positions and not action_first:
            raise ValueError("Expected action_first=True with positions=True: the positions follow the action that starts a line")
        self.spec = prompt
        self.fields = tuple(fields)
        self.prefix = prefix
        self.action_first = action_first
        self.positions = positions
        self.decimals = prompt.decimals if decimals is None else int(decimals)
        self.grammar = NumberGrammar(decimals=self.decimals)

    @classmethod
    def from_spec(cls, spec: WorldSpec, objects: Sequence[str] | None = None) -> PromptFormat:
        """The format of ``spec``, restricted to ``objects`` (default: all of them)."""
        names = spec.object_names if objects is None else tuple(objects)
        fields = [Field(o, c) for o in names for c in spec.object(o).coords]
        return cls(spec.prompt, fields)

    def pieces(self) -> list[str]:
        """The template text before each field (the first one follows the open line's ``r3``)."""
        out = []
        previous = None
        for f in self.fields:
            if f.obj != previous:
                out.append(("" if previous is None else ", ") + f"{f.obj} {self.prefix}{f.coord}=")
            else:
                out.append(f" {self.prefix}{f.coord}=")
            previous = f.obj
        return out

    def format_values(self, latent: Mapping[str, Sequence[float]]) -> str:
        parts = [p + format_number(float(latent[f.obj][f.index]), self.decimals) for p, f in zip(self.pieces(), self.fields)]
        return "".join(parts)

    def action_text(self, action: object) -> str:
        return self.spec.action_format.format(a=format_action(action))

    def position_text(self, at: Mapping[str, Sequence[float]] | None) -> str:
        """``at cart x=75.2, pole x=0.4 y=-22.1, ``: the fields' object positions ``at`` (the
        first field's object absolute, the others as offsets from it; empty unless
        ``positions``)."""
        if not self.positions:
            return ""
        if at is None:
            raise ValueError("Expected the objects' positions for a line of a format with positions=True, got none")
        origin = self.fields[0].obj
        parts = []
        previous = None
        for f in self.fields:
            value = float(at[f.obj][f.index]) - (0.0 if f.obj == origin else float(at[origin][f.index]))
            label = (f"{f.obj} " if f.obj != previous else "") + f"{f.coord}="
            parts.append(("" if previous is None else ", " if f.obj != previous else " ") + label + format_number(value, self.spec.decimals))
            previous = f.obj
        return "at " + "".join(parts) + ", "

    def format_line(self, t: int, latent: Mapping[str, Sequence[float]], action: object, at: Mapping[str, Sequence[float]] | None = None) -> str:
        """One history line: ``latent`` the line's values; ``at`` the positions it starts from
        (only with ``positions``)."""
        if self.action_first:
            return self.spec.r2.format(t=t) + self.action_text(action) + ", " + self.position_text(at) + self.format_values(latent)
        return self.spec.r2.format(t=t) + self.format_values(latent) + ", " + self.action_text(action)

    def open_line(self, t: int, action: object = None, at: Mapping[str, Sequence[float]] | None = None) -> str:
        """The line the model completes: ``r3``, and the action it answers to when it comes
        first (then the positions ``at``, with ``positions``)."""
        return self.spec.r3.format(t=t) + (self.action_text(action) + ", " + self.position_text(at) if self.action_first else "")

    def build(self, latents: Sequence[Mapping[str, Sequence[float]]], actions: Sequence[object], t0: int = 0) -> str:
        """Algorithm 1: ``r1`` + one line per step + the open line ``r3`` (without its fields)."""
        if len(latents) != len(actions):
            raise ValueError(f"Expected one action per history step, got {len(latents)} steps and {len(actions)} actions")
        lines = [self.format_line(t0 + i, z, a) for i, (z, a) in enumerate(zip(latents, actions))]
        return self.spec.r1 + "".join(line + "\n" for line in lines) + self.spec.r3.format(t=t0 + len(lines))

    def examples(self, blocks: Sequence[Sequence[str]]) -> str:
        """The worked examples (retrieved real stretches, each a list of lines written by
        :meth:`format_line`) as prompt text: :data:`EXAMPLES_INTRO`, the blocks separated by
        blank lines, then :data:`EPISODE_INTRO` (empty without blocks)."""
        if not blocks:
            return ""
        return EXAMPLES_INTRO + "\n".join("".join(line + "\n" for line in b) for b in blocks) + "\n" + EPISODE_INTRO

    def parse(self, answer: str) -> list[float]:
        return parse_line(answer, self.fields, self.prefix)


def format_action(action: object) -> str:
    """Actions as text: integers plainly, vectors as ``[a, b]`` with 2 decimals."""
    try:
        import numpy as np

        arr = np.asarray(action)
    except Exception:  # pragma: no cover - numpy is a hard dependency
        return str(action)
    if arr.ndim == 0:
        value = arr.item()
        return str(int(value)) if float(value).is_integer() else f"{float(value):.2f}"
    return "[" + ", ".join(f"{float(v):.2f}" for v in arr.ravel()) + "]"


_NUMBER = r"(-?(?:\d+\.?\d*|\.\d+))"


def parse_line(answer: str, fields: Sequence[Field], prefix: str = "") -> list[float]:
    """Parse a completed line (``"cart x=75.3, pole x=75.4 y=59.9, action=..."``).

    Only the first line is read: a base model continues the table past it. The line must hold
    every field in template order, each as ``name coord=number`` or (after the first coordinate
    of an object) ``coord=number`` (``prefix`` before ``coord``: ``dx``); after the last field
    only ``,`` (the action) may follow.

    Raises:
        ParseError: missing or misordered fields, a non-finite number, or other text.
    """
    if not isinstance(answer, str):
        raise ParseError(f"Expected the answer as text, got {type(answer).__name__}")
    line = answer.split("\n", 1)[0].strip()
    pos = 0
    values: list[float] = []
    previous = None
    for f in fields:
        coord = re.escape(prefix + f.coord)
        label = rf"{re.escape(f.obj)}\s+{coord}" if f.obj != previous else rf"(?:{re.escape(f.obj)}\s+)?{coord}"
        sep = r"\s*" if previous is None else r"\s*,?\s*"
        m = re.compile(sep + label + r"\s*=\s*" + _NUMBER).match(line, pos)
        if m is None:
            raise ParseError(f"Expected field {f.obj} {prefix}{f.coord}=<number> at {line[pos : pos + 40]!r} in answer {line!r}")
        value = float(m.group(1))
        if not math.isfinite(value):
            raise ParseError(f"Non-finite value for {f.obj} {f.coord} in answer {line!r}")
        values.append(value)
        pos = m.end()
        previous = f.obj
    rest = line[pos:].strip()
    if rest and not rest.startswith(","):
        raise ParseError(f"Unexpected text {rest[:40]!r} after the last field in answer {line!r}")
    return values


def parse_list(answer: str, count: int) -> list[float]:
    """Parse the paper's list answer (``"[75.3, 75.4, 59.9]"``) of exactly ``count`` numbers."""
    if not isinstance(answer, str):
        raise ParseError(f"Expected the answer as text, got {type(answer).__name__}")
    m = re.search(r"\[([^\[\]]*)\]", answer)
    if m is None:
        raise ParseError(f"Expected a bracketed list of {count} numbers, got {answer[:80]!r}")
    items = [s.strip() for s in m.group(1).split(",") if s.strip()]
    if len(items) != count:
        raise ParseError(f"Expected {count} numbers, got {len(items)} in {m.group(0)!r}")
    values = []
    for item in items:
        if not re.fullmatch(_NUMBER, item):
            raise ParseError(f"Expected a number, got {item!r} in {m.group(0)!r}")
        values.append(float(item))
    return values
