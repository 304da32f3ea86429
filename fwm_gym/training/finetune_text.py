"""The training text of a LoRA adapter: windows of recorded sequences as the LLM predictor's prompts.

A window of ``m`` reset frames and ``K`` more frames is the prompt of its last imagined step
followed by that step's answer (:func:`build_chunks`); since the prompt only grows a line a
step, every earlier step's prompt and answer are prefixes of it, token for token (checked:
where one is not, the window is split into another forward pass, counted as ``breaks``). The
prompt is tokenised with the first template piece, each number one character token at a time,
the next piece encoded alone, as the backend decodes them.
:func:`~fwm_gym.predict.learned.dataset_sequence_latents` (re-exported here) gives the
centroids the predictor would see for each recorded sequence.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fwm_gym.predict.learned import dataset_sequence_latents
from fwm_gym.predict.llm.adapter import NUMBER_CHARS
from fwm_gym.predict.llm.canonical import ask, prompt_writer
from fwm_gym.predict.llm.prompt import PromptFormat, format_number
from fwm_gym.world.spec import WorldSpec

__all__ = ["Chunk", "build_chunks", "dataset_sequence_latents", "single_token"]


@dataclass
class Chunk:
    """One forward pass of training text and its answer characters.

    Attributes:
        ids: the token ids.
        positions: for each answer character, the index of the hidden state that draws it.
        targets: each answer character's row in :data:`~fwm_gym.predict.llm.adapter.NUMBER_CHARS`.
        allowed: ``(len(targets), 12)`` bool, the characters the grammar allows there.
        sequence: the dataset sequence it comes from.
        steps: imagined steps it teaches.
    """

    ids: list[int]
    positions: list[int] = field(default_factory=list)
    targets: list[int] = field(default_factory=list)
    allowed: list[list[bool]] = field(default_factory=list)
    sequence: int = 0
    steps: int = 0


def single_token(tokenizer: Any, ch: str) -> int:
    """The one token id of the character ``ch`` (a ``ValueError`` where it takes more)."""
    ids = tokenizer(ch, add_special_tokens=False).input_ids
    if len(ids) != 1:
        raise ValueError(f"Expected {ch!r} to be a single token of this tokenizer, got ids {ids}")
    return int(ids[0])


class _Text:
    """Appends answers to chunks: the answer characters with their grammar, the template pieces."""

    def __init__(self, tokenizer: Any):
        self.tokenizer = tokenizer
        self.char_row = {c: i for i, c in enumerate(NUMBER_CHARS)}
        self.char_ids = [single_token(tokenizer, c) for c in NUMBER_CHARS]
        self.pieces: dict[str, list[int]] = {}

    def answer(self, chunk: Chunk, fmt: PromptFormat, values: dict[tuple[str, int], float], where: str) -> None:
        """Append the answer line of ``fmt`` with ``values`` (by object and coordinate) to ``chunk``."""
        pieces = fmt.pieces()
        for i, f in enumerate(fmt.fields):
            text = format_number(values[f.obj, f.index], fmt.decimals)
            for k, ch in enumerate(text):
                allowed = fmt.grammar.allowed(text[:k])
                if ch not in allowed:
                    raise ValueError(f"The number {text!r} does not fit the prompt grammar {fmt.grammar.pattern} ({where})")
                chunk.positions.append(len(chunk.ids) - 1)
                chunk.targets.append(self.char_row[ch])
                chunk.allowed.append([c in allowed for c in NUMBER_CHARS])
                chunk.ids.append(self.char_ids[self.char_row[ch]])
            if i + 1 < len(pieces):
                piece = pieces[i + 1]
                if piece not in self.pieces:
                    self.pieces[piece] = self.tokenizer(piece, add_special_tokens=False).input_ids
                chunk.ids.extend(self.pieces[piece])
        chunk.steps += 1


def build_chunks(
    spec: WorldSpec,
    tokenizer: Any,
    xy: np.ndarray,
    actions: Sequence[Any],
    m: int,
    mode: str,
    start: int = 0,
    stop: int | None = None,
    sequence: int = 0,
) -> tuple[list[Chunk], int]:
    """The training text of one window: frames ``start .. stop - 1`` of a sequence, the first
    ``m`` of them the reset frames, every later one an answer.

    Args:
        spec: the world.
        tokenizer: the model's tokenizer (every character of ``0123456789.-`` one token).
        xy: ``(T, n, 2)`` centroids of the sequence.
        actions: its ``T`` actions (``actions[t]`` taken at frame ``t``).
        m: reset frames.
        mode: the prompt mode.
        start, stop: the window (default: to the end).
        sequence: its index, kept in the chunks.

    Returns:
        ``(chunks, breaks)``: usually one chunk; ``breaks`` counts the steps whose prompt was
        not the previous step's prompt and answer token for token (each starts a new chunk).
    """
    stop = len(xy) if stop is None else stop
    if stop - start <= m:
        raise ValueError(f"Expected a window of more than m={m} frames, got frames {start}..{stop - 1}")
    writer = prompt_writer(spec, mode)
    text = _Text(tokenizer)
    names = list(spec.object_names)
    chunks: list[Chunk] = []
    breaks = 0
    current: Chunk | None = None
    for j in range(start + m, stop):
        fmt, prompt = ask(writer, spec, xy[start:j], actions[start:j], m)
        ids = tokenizer(prompt + fmt.pieces()[0]).input_ids
        if current is not None and ids[: len(current.ids)] == current.ids:
            current.ids.extend(ids[len(current.ids) :])
        else:
            if current is not None:
                breaks += 1
            current = Chunk(list(ids), sequence=sequence)
            chunks.append(current)
        row = writer.mode.values(xy[start : j + 1], m)[-1] + writer.mode.offset
        values = {(f.obj, f.index): float(row[names.index(f.obj), f.index]) for f in fmt.fields}
        text.answer(current, fmt, values, f"sequence {sequence}, frame {j}")
    return chunks, breaks
