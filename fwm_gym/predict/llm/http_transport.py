"""One HTTP exchange with a server, bounded in time and size: the transport of
:class:`~fwm_gym.predict.llm.http_backend.HTTPBackend`.

* :class:`Pool`: keep-alive connections to one host, one per request in flight, reused from
  step to step.
* :class:`Watchdog`: the per-try deadline. A socket timeout bounds each read, not the answer;
  one thread shuts a connection's socket down when its exchange runs past its end, so that a
  server trickling a byte a second is cut off at the try's deadline.
* :func:`read_capped`: the response-size cap; the rest of an answer over the cap is never read
  (:class:`TooLarge`).
* :func:`exchange`: one request and its answer on a kept connection, with all of the above.
"""

from __future__ import annotations

import contextlib
import heapq
import http.client
import itertools
import queue
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from typing import Any

__all__ = ["Pool", "Watchdog", "TooLarge", "shut_down", "read_capped", "exchange"]


class TooLarge(Exception):
    """An answer over ``max_response_bytes`` (the rest of it is not read)."""


class Pool:
    """Keep-alive HTTP connections to one host, shared by threads (one per request in flight)."""

    def __init__(self, url: str, timeout_s: float):
        parts = urllib.parse.urlsplit(url)
        self.https = parts.scheme == "https"
        self.host = parts.hostname or "localhost"
        self.port = parts.port
        self.timeout_s = timeout_s
        self._idle: queue.LifoQueue[http.client.HTTPConnection] = queue.LifoQueue()
        self.opened = 0

    def get(self) -> tuple[http.client.HTTPConnection, bool]:
        """A connection and whether it was used before."""
        try:
            return self._idle.get_nowait(), True
        except queue.Empty:
            cls = http.client.HTTPSConnection if self.https else http.client.HTTPConnection
            self.opened += 1
            return cls(self.host, self.port, timeout=self.timeout_s), False

    def put(self, conn: http.client.HTTPConnection) -> None:
        self._idle.put(conn)

    def close(self) -> None:
        while True:
            try:
                self._idle.get_nowait().close()
            except queue.Empty:
                return


def shut_down(conn: http.client.HTTPConnection) -> None:
    """Shut a connection's socket down from another thread: a read blocked on it returns."""
    sock = conn.sock
    if sock is not None:
        with contextlib.suppress(OSError):
            socket.socket.shutdown(sock, socket.SHUT_RDWR)  # the plain socket's, under TLS too


class Watchdog:
    """One thread that cuts the connections whose exchange ran past its end. A socket timeout
    bounds each read, not the answer: a server that sends a byte a second would hold a step
    for as long as it likes. The thread starts with the first exchange and ends when idle."""

    IDLE_S = 30.0  # the thread ends after this long with nothing to watch

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._heap: list[tuple[float, int, list[Any]]] = []
        self._order = itertools.count()
        self._thread: threading.Thread | None = None
        self._generation = 0  # of the thread that should run: an older one returns

    def arm(self, conn: http.client.HTTPConnection, end: float) -> list[Any]:
        """Cut ``conn`` at ``end`` (``time.monotonic()``) unless disarmed before."""
        token: list[Any] = [conn, False]  # the connection (None once disarmed), whether cut
        with self._cv:
            heapq.heappush(self._heap, (end, next(self._order), token))
            if self._thread is None:
                self._generation += 1
                self._thread = threading.Thread(target=self._run, args=(self._generation,), name="fwm-http-watchdog", daemon=True)
                self._thread.start()
            self._cv.notify_all()
        return token

    def disarm(self, token: list[Any]) -> bool:
        """Stop watching; whether the connection was cut."""
        with self._cv:
            token[0] = None
            self._cv.notify_all()  # the thread drops it now, not at its end
            return bool(token[1])

    def stop(self) -> None:
        with self._cv:
            self._generation += 1
            self._thread = None
            self._cv.notify_all()

    def _run(self, generation: int) -> None:
        with self._cv:
            while generation == self._generation:
                while self._heap and self._heap[0][2][0] is None:  # done in time
                    heapq.heappop(self._heap)
                if not self._heap:
                    if not self._cv.wait(self.IDLE_S) and not self._heap and generation == self._generation:
                        self._thread = None  # idle: the next arm starts a new thread
                        return
                    continue
                end, _, token = self._heap[0]
                wait = end - time.monotonic()
                if wait > 0:
                    self._cv.wait(wait)
                    continue
                heapq.heappop(self._heap)
                token[1] = True
                shut_down(token[0])
                token[0] = None


def read_capped(resp: http.client.HTTPResponse, cap: int) -> bytes:
    """The body, up to ``cap`` bytes (:class:`TooLarge` past it, the rest unread)."""
    length = resp.getheader("Content-Length")
    if length is not None and length.strip().isdigit() and int(length) > cap:
        raise TooLarge(f"an answer of {int(length)} bytes")
    chunks: list[bytes] = []
    size = 0
    while True:
        chunk = resp.read(min(1 << 16, cap + 1 - size))
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)
        size += len(chunk)
        if size > cap:
            raise TooLarge("an answer")


def exchange(
    pool: Pool, watchdog: Watchdog, method: str, path: str, data: bytes | None, headers: Callable[[], dict[str, str]], end: float, cap: int
) -> tuple[int, bytes, str | None]:
    """One HTTP exchange on a kept connection of ``pool``, over by ``end`` (``time.monotonic()``:
    ``watchdog`` cuts it then, whatever the server trickles), its answer read up to ``cap``
    bytes; a reused connection that the server closed meanwhile is replaced once, at no cost to
    the retry budget. ``path`` is the URL's whole path; ``headers()`` gives the headers."""
    for _ in range(2):
        remaining = end - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("no time left for the try")
        conn, reused = pool.get()
        conn.timeout = remaining  # connecting
        if conn.sock is not None:
            conn.sock.settimeout(remaining)
        token = watchdog.arm(conn, end)
        try:
            conn.request(method, path, body=data, headers=headers())
            resp = conn.getresponse()
            payload = read_capped(resp, cap)
        except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError, ConnectionAbortedError):
            cut = watchdog.disarm(token)
            conn.close()
            if cut:
                raise TimeoutError("the answer was not complete in time") from None
            if reused:
                continue
            raise
        except BaseException as exc:
            cut = watchdog.disarm(token)
            conn.close()
            if cut and not isinstance(exc, TooLarge):
                raise TimeoutError("the answer was not complete in time") from None
            raise
        if watchdog.disarm(token):  # cut just as the answer ended: not reused
            conn.close()
            raise TimeoutError("the answer was not complete in time")
        if resp.will_close:
            conn.close()
        else:
            pool.put(conn)
        return resp.status, payload, resp.getheader("Retry-After")
    raise ConnectionError("the server closed the connection twice")  # pragma: no cover - a reused then a fresh one
