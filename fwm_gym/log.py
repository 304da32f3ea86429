"""The ``fwm_gym`` logger: silent in the library, shown by the command line.

Every module logs to a child of the ``fwm_gym`` logger (``logging.getLogger(__name__)``). The
package itself adds only a :class:`logging.NullHandler`, so a program that imports fwm-gym sees
nothing until it configures logging, e.g. ``logging.basicConfig(level=logging.INFO)`` or a
handler on ``logging.getLogger("fwm_gym")``. The ``fwm-gym`` command shows INFO and above on
stderr; ``-v`` adds DEBUG (and the traceback of an error), ``-q`` keeps warnings and errors.

What is logged:

* INFO: the first-use dequantisation of the embedded model and its cache write, a prompt cut to
  ``max_context_steps`` lines, the fidelity benchmark's progress.
* WARNING: a model server's retried request, a server that refused ``GET /models`` (assumed
  OpenAI-compatible), a backend that falls back to plain decoding, a
  start the fidelity benchmark had to skip.
* DEBUG: each answer the guard replaced by constant velocity (also counted in
  ``info["fallbacks"]``, so it is not a warning).

Example:
    >>> with cli_logging(logging.WARNING) as handler:
    ...     logging.getLogger("fwm_gym").getEffectiveLevel() == logging.WARNING
    True
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TextIO

__all__ = ["LOGGER", "cli_logging", "level_of"]

LOGGER = "fwm_gym"
"""The name of the package's root logger."""

FORMAT = "%(levelname)s %(name)s: %(message)s"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is when a record is emitted (pytest swaps it per test)."""

    def __init__(self) -> None:
        super().__init__()

    @property
    def stream(self) -> TextIO:
        return sys.stderr

    @stream.setter
    def stream(self, value: TextIO) -> None:  # StreamHandler.__init__ assigns it; ignored
        pass


def level_of(verbose: int, quiet: int) -> int:
    """The logging level of ``-v`` given ``verbose`` times and ``-q`` given ``quiet`` times.

    >>> [logging.getLevelName(level_of(v, q)) for v, q in [(0, 0), (1, 0), (0, 1), (0, 2)]]
    ['INFO', 'DEBUG', 'WARNING', 'ERROR']
    """
    return max(logging.DEBUG, min(logging.ERROR, logging.INFO + 10 * (quiet - verbose)))


@contextmanager
def cli_logging(level: int) -> Iterator[logging.Handler]:
    """Show the ``fwm_gym`` logger's records of ``level`` and above on stderr, for the block.

    The handler and the logger's level are removed and restored afterwards, so that the command
    line run in-process (tests) leaves the process's logging as it found it.
    """
    logger = logging.getLogger(LOGGER)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(FORMAT))
    old_level = logger.level
    logger.setLevel(level)
    logger.addHandler(handler)
    try:
        yield handler
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old_level)
