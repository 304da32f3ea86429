"""A griffe extension for the API reference: doctest blocks become fenced ``pycon`` code.

The package's docstrings hold doctests (``>>>`` lines and their expected output) in plain prose,
where Markdown would read ``infos[0]["latent"]`` as a reference link. This extension wraps each
run of ``>>>`` / ``...`` lines, with the output lines that follow it up to the next blank line,
in a fenced block, so the reference shows them as code. Blocks already fenced are left alone.
"""

from __future__ import annotations

import griffe


def fence_doctests(text: str) -> str:
    """``text`` with each doctest block (prompt lines and their output) fenced as ``pycon``."""
    out: list[str] = []
    fenced = in_block = False
    indent = ""
    for line in text.splitlines():
        stripped = line.lstrip()
        if stripped.startswith("```"):
            fenced = not fenced
        if not fenced and not in_block and stripped.startswith(">>>"):
            indent = line[: len(line) - len(stripped)]
            out.append(f"{indent}```pycon")
            in_block = True
        elif in_block and not stripped:
            out.append(f"{indent}```")
            in_block = False
        out.append(line)
    if in_block:
        out.append(f"{indent}```")
    return "\n".join(out)


class DoctestFences(griffe.Extension):
    """Fence the doctests of every docstring that griffe loads."""

    def on_instance(self, *, obj: griffe.Object, **kwargs: object) -> None:
        """Rewrite ``obj``'s docstring in place."""
        if obj.docstring is not None and ">>>" in obj.docstring.value:
            obj.docstring.value = fence_doctests(obj.docstring.value)
