"""The HTTP backend's requests: kept connections, deadlines, retries and the circuit breaker.

:class:`RetryingClient` is the part of :class:`~fwm_gym.predict.llm.http_backend.HTTPBackend`
that sends one JSON request and returns its JSON answer, with everything the backend's module
docstring promises about time and failures: each try bounded by ``timeout_s`` as a whole, each
call by ``deadline_s`` or the step's deadline, failed tries retried with jittered exponential
backoff or ``Retry-After``, a 4xx refused at once, and a circuit breaker that keeps calls from
a dead server. The backend inherits it, so that its attributes (``_send``, ``_pool``,
``_breaker``, ...) are the backend's own, as before the split.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import logging
import math
import os
import random
import time
import urllib.parse
from typing import Any

from fwm_gym.predict.llm.backend import BackendError
from fwm_gym.predict.llm.http_retry import Breaker, DeadlinePassed, Deadlines, Refused, backoff_delay, retry_after_s
from fwm_gym.predict.llm.http_transport import Pool, TooLarge, Watchdog, exchange

__all__ = ["RetryingClient", "check_settings"]

logger = logging.getLogger("fwm_gym.predict.llm.http_backend")  # the backend's logger, as before the split


def check_settings(**settings: Any) -> None:
    """Refuse an :class:`~fwm_gym.predict.llm.http_backend.HTTPBackend` setting of the wrong kind
    or out of range, naming it (``ValueError``): the durations in seconds (``timeout_s``,
    ``deadline_s``, ``breaker_cooldown_s`` > 0; the waits ``backoff_s``, ``max_backoff_s``,
    ``max_retry_after_s`` >= 0) and the counts (``retries``, ``breaker_failures`` >= 0;
    ``max_concurrency``, ``max_response_bytes`` >= 1)."""
    for name in ("timeout_s", "deadline_s", "breaker_cooldown_s"):
        value = settings[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"Expected {name} a finite number of seconds > 0, got {value!r}")
    for name in ("backoff_s", "max_backoff_s", "max_retry_after_s"):
        value = settings[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise ValueError(f"Expected {name} a finite number of seconds >= 0, got {value!r}")
    for name, low in (("retries", 0), ("max_concurrency", 1), ("max_response_bytes", 1), ("breaker_failures", 0)):
        value = settings[name]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"Expected {name} an integer >= {low}, got {value!r}")


class RetryingClient:
    """JSON requests to one server with retries, deadlines and a circuit breaker (a mixin of the
    HTTP backend: it sets the breaker, ``_executor`` belongs to the backend)."""

    _breaker: Breaker
    _executor: Any

    def _init_client(
        self, base_url: str, api_key_env: str, timeout_s: float, deadline_s: float, waits: tuple[int, float, float, float], max_response_bytes: int
    ) -> None:
        """The connection pool, watchdog and deadlines of ``base_url``; ``waits`` is ``(retries,
        backoff_s, max_backoff_s, max_retry_after_s)``."""
        self.base_url = base_url.rstrip("/")
        self._path = urllib.parse.urlsplit(self.base_url).path
        self.api_key_env = api_key_env
        self.timeout_s = float(timeout_s)
        self.deadline_s = float(deadline_s)
        self.max_response_bytes = max_response_bytes
        self.retries, self.backoff_s, self.max_backoff_s, self.max_retry_after_s = waits
        self._rng = random.Random()
        self._pid = os.getpid()
        self._pool = Pool(self.base_url, timeout_s)
        self._watchdog = Watchdog()
        self._deadlines = Deadlines()  # of the calls of each thread (a step's)

    @property
    def breaker_opened(self) -> int:
        return self._breaker.opened

    @property
    def breaker_skipped(self) -> int:
        return self._breaker.skipped

    def deadline(self, seconds: float | None) -> contextlib.AbstractContextManager[None]:
        """Every call made in this block (in this thread, and the batch calls' request threads)
        ends within ``seconds`` from now, its tries and waits included (``None``: only
        ``deadline_s`` bounds each call). A call with no time left fails at once
        (:class:`DeadlinePassed`). Nested blocks keep the earlier deadline."""
        return self._deadlines.within(seconds)

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json", "Connection": "keep-alive"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def _after_fork(self) -> None:
        """A forked child must not share its parent's sockets or threads."""
        if os.getpid() != self._pid:
            self._pid = os.getpid()
            self._pool = Pool(self.base_url, self.timeout_s)
            self._watchdog = Watchdog()  # its thread did not come along
            self._breaker = Breaker(self.base_url, self._breaker.failures, self._breaker.cooldown_s)
            self._executor = None

    def _send(self, method: str, path: str, data: bytes | None, end: float) -> tuple[int, bytes, str | None]:
        """One HTTP exchange on a kept connection, over by ``end`` (``time.monotonic()``: the
        watchdog cuts it then, whatever the server trickles), its answer read up to
        ``max_response_bytes`` (:func:`~fwm_gym.predict.llm.http_transport.exchange`)."""
        return exchange(self._pool, self._watchdog, method, self._path + path, data, self._headers, end, self.max_response_bytes)

    def _end(self) -> float:
        """When a call starting now must be over: ``deadline_s`` from now, or the step's
        deadline (:meth:`deadline`) if sooner."""
        return self._deadlines.end(self.deadline_s)

    def _request(
        self, method: str, path: str, body: dict | None, retries: int | None = None, validate=None, end: float | None = None, guarded: bool = True
    ) -> Any:
        """The JSON answer (passed through ``validate``, which raises ``ValueError`` on a bad
        shape); failures and bad shapes are retried until ``end`` (default :meth:`_end`). A 4xx
        other than 429 raises :class:`Refused` (404/405/400/422: the caller may try another
        request) or :class:`BackendError`. ``guarded``: behind the circuit breaker."""
        self._after_fork()
        retries = self.retries if retries is None else retries
        end = self._end() if end is None else end
        where = f"{method} {self.base_url}{path}"
        if end <= time.monotonic():
            raise DeadlinePassed(f"{where} not sent: the deadline had passed")
        probe = self._breaker.before() if guarded else False
        try:
            answer = self._tries(method, path, body, retries, validate, end, where)
        except Refused:
            if guarded:
                self._breaker.success()  # it answered: not a dead server
            raise
        except BackendError:
            if guarded:
                self._breaker.failure(probe)
            raise
        except BaseException:
            if probe:
                self._breaker.failure(probe)
            raise
        if guarded:
            self._breaker.success()
        return answer

    def _tries(self, method: str, path: str, body: dict | None, retries: int, validate, end: float, where: str) -> Any:
        data = None if body is None else json.dumps(body).encode()
        problem = ""
        wait: float | None = None
        tries = 0
        for attempt in range(retries + 1):
            if attempt:
                delay = backoff_delay(attempt, self.backoff_s, self.max_backoff_s, self._rng)
                if wait is not None:
                    delay = min(wait, self.max_retry_after_s)
                if time.monotonic() + delay >= end:
                    if time.monotonic() < end:
                        problem += f"; no time left for a retry within the deadline ({self.deadline_s:g} s or the step's)"
                    break
                logger.warning("Retrying %s in %.2f s (%s; try %d of %d)", where, delay, problem, attempt + 1, retries + 1)
                time.sleep(delay)
            wait = None
            try_end = min(time.monotonic() + self.timeout_s, end)
            tries += 1
            try:
                status, payload, retry_after = self._send(method, path, data, try_end)
            except TooLarge as exc:
                problem = f"{exc} over max_response_bytes={self.max_response_bytes} (the rest was not read)"
                continue
            except TimeoutError:
                problem = f"no complete answer within timeout_s={self.timeout_s:g} s" if try_end < end else "no complete answer before the deadline"
                continue
            except (OSError, http.client.HTTPException) as exc:
                problem = f"{type(exc).__name__}: {exc}"
                continue
            if status >= 400:
                problem = f"HTTP {status}"
                if status == 429 or status >= 500:
                    wait = retry_after_s(retry_after)
                    continue
                message = payload[:200].decode("utf-8", "replace")
                if status in (400, 404, 405, 422):
                    raise Refused(status, f"{where}: {problem}: {message}")
                raise BackendError(f"{where}: {problem}")  # the request itself is wrong
            try:
                answer = json.loads(payload)
                return validate(answer) if validate else answer
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
                problem = "the answer is not JSON"
            except ValueError as exc:
                problem = str(exc)
        raise BackendError(f"{where} failed {tries} time{'s' if tries != 1 else ''}; last: {problem}")
