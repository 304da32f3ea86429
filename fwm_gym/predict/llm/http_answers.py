"""Reading an OpenAI-compatible server's answers: the completion text, the numbers of an
answer line (and :func:`regex_for`, the regex that constrains that line on vLLM), a chat
reply's echoed label, and the ``usage`` token counts.

The completion text kept is cut to :data:`MAX_ANSWER_CHARS` characters. A malformed ``usage``
(NaN, a string, a list, a negative or absurd count) reads as 0 tokens and is flagged: it never
fails a step.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from typing import Any

from fwm_gym.predict.llm.prompt import NumberGrammar

__all__ = ["MAX_ANSWER_CHARS", "regex_for", "completion_text", "numbers_in", "trim_echo", "usage_counts", "short"]

MAX_ANSWER_CHARS = 1000  # of a completion's text kept: one answer line is a few dozen characters
_MAX_TOKENS = 2**31  # a usage count at or above this is not a count


def _regex_escape(text: str) -> str:
    return re.sub(r"([\\.^$|?*+()\[\]{}])", r"\\\1", text)


def regex_for(pieces: Sequence[str], grammar: NumberGrammar, lead: str = "") -> str:
    """The answer's regex for vLLM: ``lead + pieces[0] + number + pieces[1] + number + ...``."""
    return "".join(_regex_escape((lead if i == 0 else "") + p) + grammar.pattern for i, p in enumerate(pieces))


def completion_text(answer: Any) -> tuple[dict, str]:
    try:
        choice = answer["choices"][0]
        text = choice["message"]["content"] if "message" in choice else choice["text"]
    except (KeyError, IndexError, TypeError):
        text = None
    if not isinstance(text, str):
        raise ValueError(f"unexpected answer shape {short(answer)}")
    return answer, text[:MAX_ANSWER_CHARS]


def short(value: Any, n: int = 120) -> str:
    """``repr`` of (the start of) a server's answer, for a message."""
    text = repr(value)
    return text if len(text) <= n else text[:n] + f"... ({len(text)} characters)"


def token_count(value: Any) -> int | None:
    """A usage field's token count: a non-negative integer (a float of one too), 0 when absent;
    ``None`` for anything else (NaN, infinity, a string, a list, a negative or absurd number)."""
    if value is None:
        return 0
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value if 0 <= value < _MAX_TOKENS else None
    if isinstance(value, float) and math.isfinite(value) and value.is_integer() and 0 <= value < _MAX_TOKENS:
        return int(value)
    return None


def usage_counts(answer: dict[str, Any]) -> tuple[int, int, bool]:
    """``(completion tokens, prompt tokens, malformed)`` of an answer's ``usage``."""
    usage = answer.get("usage")
    if usage is None:
        return 0, 0, False
    if not isinstance(usage, dict):
        return 0, 0, True
    generated, prefilled = token_count(usage.get("completion_tokens")), token_count(usage.get("prompt_tokens"))
    return generated or 0, prefilled or 0, generated is None or prefilled is None


def numbers_in(text: str, pieces: Sequence[str], grammar: NumberGrammar) -> tuple[list[str], bool]:
    """The numbers of an answer line, and whether it followed the template exactly. A line that
    does not is read leniently (the numbers in order); missing numbers are empty strings, which
    the predictor's parse rejects (resampled, counted)."""
    exact = re.match("".join(r"\s*" + _regex_escape(p.strip()) + r"\s*(" + grammar.pattern + ")" for p in pieces), text)
    if exact is not None:
        return list(exact.groups()), True
    found = re.findall(grammar.pattern, text.split("\n", 1)[0])[: len(pieces)]
    return found + [""] * (len(pieces) - len(found)), False


def trim_echo(reply: str, prompt: str) -> str:
    """A chat reply without the open line's label when the model repeated it
    (``"t=4: cart x=..."`` -> ``" cart x=..."``)."""
    text = reply.strip().split("\n", 1)[0]
    label = prompt.rsplit("\n", 1)[-1].strip()
    if label and text.startswith(label):
        text = text[len(label) :]
    return " " + text.lstrip()
