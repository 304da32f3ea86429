"""How long and how often to ask a server: retries, deadlines, the circuit breaker.

* :func:`backoff_delay`: jittered exponential backoff between the tries of one call.
* :func:`retry_after_s`: the wait a ``Retry-After`` header asks for (seconds or an HTTP date).
* :class:`Refused`: a 4xx that is not retried (a different request may avoid it).
* :class:`Deadlines`: the deadline of each thread's calls (a step's deadline), carried into the
  request threads of a batch; a call with no time left fails with :class:`DeadlinePassed`.
* :class:`Breaker`: the circuit breaker of one server. After ``failures`` calls in a row failed
  (each after its retries), the server is not asked for ``cooldown_s``: calls fail at once with
  :class:`CircuitOpenError` (logged once per outage). Then one call probes the server: an answer
  closes the breaker (logged), a failure opens it again.
"""

from __future__ import annotations

import contextlib
import email.utils
import logging
import math
import random
import threading
import time
from collections.abc import Iterator

from fwm_gym.predict.llm.backend import BackendError

__all__ = ["CircuitOpenError", "DeadlinePassed", "Refused", "Breaker", "Deadlines", "backoff_delay", "retry_after_s"]

logger = logging.getLogger("fwm_gym.predict.llm.http_backend")  # the backend's: its records keep their logger name


class CircuitOpenError(BackendError):
    """The server was not asked: its circuit breaker is open (it failed too often just now)."""

    circuit_open = True


class DeadlinePassed(BackendError):
    """The server was not asked: the call's (or the step's) deadline had passed."""

    deadline_passed = True


class Refused(Exception):
    """The server answered a 4xx that a different request may avoid."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def backoff_delay(attempt: int, base_s: float, cap_s: float, rng: random.Random) -> float:
    """The wait before retry ``attempt`` (1, 2, ...): ``base_s * 2**(attempt-1)``, capped at
    ``cap_s``, times a random factor in [0.5, 1.5) so that many clients do not retry in step."""
    return min(cap_s, base_s * 2 ** (attempt - 1)) * (0.5 + rng.random())


def retry_after_s(value: str | None) -> float | None:
    """A ``Retry-After`` header's wait in seconds (delta seconds or an HTTP date), or ``None``."""
    if not value:
        return None
    try:
        seconds = float(value)
    except ValueError:
        pass
    else:
        return max(0.0, seconds) if math.isfinite(seconds) else None
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


class Deadlines:
    """The deadline (``time.monotonic()``) of the calls that each thread makes; ``None`` where
    only a call's own deadline bounds it."""

    def __init__(self) -> None:
        self._local = threading.local()  # .until

    @property
    def until(self) -> float | None:
        return getattr(self._local, "until", None)

    @contextlib.contextmanager
    def at(self, until: float | None) -> Iterator[None]:
        """The calls of this thread in this block end by ``until`` (a deadline carried from
        another thread)."""
        old = self.until
        self._local.until = until
        try:
            yield
        finally:
            self._local.until = old

    @contextlib.contextmanager
    def within(self, seconds: float | None) -> Iterator[None]:
        """The calls of this thread in this block end within ``seconds`` from now (``None``: no
        new bound). Nested blocks keep the earlier deadline."""
        old = self.until
        until = old
        if seconds is not None:
            until = time.monotonic() + max(0.0, float(seconds))
            if old is not None:
                until = min(until, old)
        with self.at(until):
            yield

    def end(self, seconds: float) -> float:
        """When a call starting now must be over: ``seconds`` from now, or this thread's
        deadline if sooner."""
        end = time.monotonic() + seconds
        until = self.until
        return end if until is None else min(end, until)


class Breaker:
    """The circuit breaker of one server (see the module docstring)."""

    def __init__(self, url: str, failures: int, cooldown_s: float):
        self.url, self.failures, self.cooldown_s = url, failures, cooldown_s
        self.in_a_row = 0  # calls failed in a row
        self.opened = 0  # times it opened (one per outage, failed probes not counted)
        self.skipped = 0  # calls refused while open
        self._open_until: float | None = None
        self._probing = False
        self._lock = threading.Lock()

    @property
    def is_open(self) -> bool:
        return self._open_until is not None

    def before(self) -> bool:
        """Whether the call may go (``True``: it is the probe of an open breaker; ``False``:
        the breaker is closed); raises :class:`CircuitOpenError` while open."""
        with self._lock:
            if self._open_until is None:
                return False
            wait = self._open_until - time.monotonic()
            if wait > 0 or self._probing:
                self.skipped += 1
                raise CircuitOpenError(
                    f"{self.url} not asked: the circuit breaker is open after {self.in_a_row} failed calls in a row "
                    f"({'a probe is in flight' if self._probing else f'next probe in {wait:.1f} s'})"
                )
            self._probing = True
            return True

    def success(self) -> None:
        with self._lock:
            if self._open_until is not None:
                logger.warning("%s answers again: circuit breaker closed (%d calls were not sent)", self.url, self.skipped)
            self.in_a_row, self._open_until, self._probing = 0, None, False

    def failure(self, probe: bool) -> None:
        with self._lock:
            self.in_a_row += 1
            if probe:
                self._probing = False
            if not self.failures or (self.in_a_row < self.failures and not probe):
                return
            if self._open_until is None:
                self.opened += 1
                logger.warning(
                    "%s failed %d calls in a row: circuit breaker open, the server is asked again every %.0f s "
                    "(calls fail at once meanwhile; logged once until it answers)",
                    self.url,
                    self.in_a_row,
                    self.cooldown_s,
                )
            self._open_until = time.monotonic() + self.cooldown_s
