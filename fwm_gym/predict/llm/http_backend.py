"""An OpenAI-compatible server as an :class:`~fwm_gym.predict.llm.backend.LLMBackend`.

For vLLM, llama.cpp's server, Ollama or OpenAI: the way to scale the imagined world beyond one
machine. It speaks ``POST {base_url}/completions`` (completion style: the world's prompts are
tables to continue) or ``POST {base_url}/chat/completions`` (for chat-only servers and models),
asks for one line (``stop: ["\\n"]``) and leaves parsing to the predictor, or, where the server
has constrained decoding, lets the server write only the numbers:

* **llama.cpp's server** (``server="llama.cpp"``, detected from ``/models``): the answer is
  constrained by a GBNF ``grammar`` (the one the llama.cpp backend builds), and
  ``cache_prompt: true`` keeps the prompt's KV cache between requests, so that a step
  re-reads only the new line;
* **vLLM** (``server="vllm"``, detected): ``structured_outputs: {"regex": ...}`` (and the same
  regex as ``guided_regex`` for vLLM before 0.12); vLLM's automatic prefix caching reuses
  the KV cache of an identical prompt prefix, and the prompts are written so that a step only
  appends to the previous one (the history only grows; a long episode's truncation drops half
  of it at once);
* **anything else**: plain completion, parsed; a server that refuses a constraint (HTTP 400)
  is asked again without it, once, logged, and plain parsing is used from then on.

A chat model is prompted with a constant system message (continue the table's last line, reply
with that only) and the table as the user message; a reply that repeats the open line's label is
trimmed. ``api="auto"`` starts with completions and switches to chat when the server answers
404 or 405 there (logged).

* One keep-alive HTTP connection per concurrent request is kept and reused (no TCP set-up per
  step); a connection that the server closed while idle is replaced at once, not counted.
* Every request has a timeout; a failed request (connection error, timeout, HTTP 5xx or 429,
  a body that is not JSON or not a completion) is retried ``retries`` times with jittered
  exponential backoff (``backoff_s`` doubling, times a random factor in [0.5, 1.5), at most
  ``max_backoff_s``); a ``Retry-After`` header (seconds or an HTTP date) sets the wait instead,
  up to ``max_retry_after_s``; then :class:`BackendError` is raised. Retries are logged.
* The API key is read from the environment variable named by ``api_key_env`` (never passed as
  an argument, never logged or shown in ``repr``).
* ``complete_batch`` / ``generate_numbers_batch`` send the requests of many envs concurrently.
* At construction the server is asked for ``{base_url}/models``; an unreachable server is a
  clear error naming the URL.

Remote sampling cannot be made deterministic from here (a ``seed`` is sent, which some servers
honour): rollouts through this backend are not reproducible in general.
"""

from __future__ import annotations

import email.utils
import http.client
import json
import logging
import os
import queue
import random
import re
import threading
import time
import urllib.parse
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from fwm_gym.predict.llm.backend import BackendBase, BackendError, NumberJob, SamplingConfig
from fwm_gym.predict.llm.llamacpp_backend import gbnf_for
from fwm_gym.predict.llm.prompt import NumberGrammar

__all__ = ["HTTPBackend", "BackendError", "SERVERS", "APIS", "CHAT_SYSTEM_PROMPT", "regex_for", "backoff_delay", "retry_after_s"]

logger = logging.getLogger(__name__)

SERVERS = ("auto", "llama.cpp", "vllm", "openai")
APIS = ("auto", "completions", "chat")
CHAT_SYSTEM_PROMPT = (
    "You continue data tables. The user sends a table whose last line is unfinished. "
    "Reply with the rest of that last line only, in the format of the lines above it: "
    "no explanation, no other lines."
)
_OWNERS = {"llamacpp": "llama.cpp", "vllm": "vllm"}


class _Refused(Exception):
    """The server answered a 4xx that a different request may avoid."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _regex_escape(text: str) -> str:
    return re.sub(r"([\\.^$|?*+()\[\]{}])", r"\\\1", text)


def regex_for(pieces: Sequence[str], grammar: NumberGrammar, lead: str = "") -> str:
    """The answer's regex for vLLM: ``lead + pieces[0] + number + pieces[1] + number + ...``."""
    return "".join(_regex_escape((lead if i == 0 else "") + p) + grammar.pattern for i, p in enumerate(pieces))


def backoff_delay(attempt: int, base_s: float, cap_s: float, rng: random.Random) -> float:
    """The wait before retry ``attempt`` (1, 2, ...): ``base_s * 2**(attempt-1)``, capped at
    ``cap_s``, times a random factor in [0.5, 1.5) so that many clients do not retry in step."""
    return min(cap_s, base_s * 2 ** (attempt - 1)) * (0.5 + rng.random())


def retry_after_s(value: str | None) -> float | None:
    """A ``Retry-After`` header's wait in seconds (delta seconds or an HTTP date), or ``None``."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _completion_text(answer: Any) -> tuple[dict, str]:
    try:
        choice = answer["choices"][0]
        text = choice["message"]["content"] if "message" in choice else choice["text"]
    except (KeyError, IndexError, TypeError):
        text = None
    if not isinstance(text, str):
        raise ValueError(f"unexpected answer shape {str(answer)[:120]!r}")
    return answer, text


def _numbers_in(text: str, pieces: Sequence[str], grammar: NumberGrammar) -> tuple[list[str], bool]:
    """The numbers of an answer line, and whether it followed the template exactly. A line that
    does not is read leniently (the numbers in order); missing numbers are empty strings, which
    the predictor's parse rejects (resampled, counted)."""
    exact = re.match("".join(r"\s*" + _regex_escape(p.strip()) + r"\s*(" + grammar.pattern + ")" for p in pieces), text)
    if exact is not None:
        return list(exact.groups()), True
    found = re.findall(grammar.pattern, text.split("\n", 1)[0])[: len(pieces)]
    return found + [""] * (len(pieces) - len(found)), False


class _Pool:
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


class HTTPBackend(BackendBase):
    """OpenAI-compatible completions / chat backend.

    Args:
        base_url: e.g. ``"http://127.0.0.1:8000/v1"``.
        model: the model name the server expects (default: the first one ``/models`` lists,
            else ``"default"``).
        api_key_env: name of the environment variable holding the API key (unset: no key sent).
        timeout_s: per-request timeout.
        retries: extra tries of a failed request.
        backoff_s: first backoff; doubled after each failure, jittered.
        max_backoff_s: the longest backoff.
        max_retry_after_s: the longest wait a ``Retry-After`` header may ask for.
        max_concurrency: requests in flight at once in the batch calls.
        check: ask ``/models`` at construction (and detect the server there).
        server: ``"auto"`` (from ``/models``' ``owned_by``), ``"llama.cpp"``, ``"vllm"`` or
            ``"openai"`` (any other server: nothing but the OpenAI fields is sent).
        api: ``"auto"`` (completions, chat when the server has no completions endpoint),
            ``"completions"`` or ``"chat"``.
        constrain: use the server's constrained decoding where it has one (llama.cpp's grammar,
            vLLM's structured outputs).
        cache_prompt: send ``cache_prompt`` (default: to llama.cpp's server only).
        system_prompt: the chat path's system message (default :data:`CHAT_SYSTEM_PROMPT`).
    """

    supports_constrained = False
    deterministic = False  # a seed is sent, but a server need not honour it
    batched = True  # concurrent requests

    def __init__(
        self,
        base_url: str,
        model: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        timeout_s: float = 30.0,
        retries: int = 2,
        backoff_s: float = 0.25,
        max_backoff_s: float = 8.0,
        max_retry_after_s: float = 30.0,
        max_concurrency: int = 16,
        check: bool = True,
        server: str = "auto",
        api: str = "auto",
        constrain: bool = True,
        cache_prompt: bool | None = None,
        system_prompt: str | None = None,
    ):
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"Expected an http(s) base_url, got {base_url!r}")
        if timeout_s <= 0 or retries < 0 or backoff_s < 0 or max_backoff_s < 0 or max_retry_after_s < 0 or max_concurrency < 1:
            raise ValueError(
                "Expected timeout_s > 0, retries >= 0, backoff_s, max_backoff_s, max_retry_after_s >= 0, max_concurrency >= 1, got "
                f"{timeout_s}, {retries}, {backoff_s}, {max_backoff_s}, {max_retry_after_s}, {max_concurrency}"
            )
        if server not in SERVERS:
            raise ValueError(f"Expected server one of {SERVERS}, got {server!r}")
        if api not in APIS:
            raise ValueError(f"Expected api one of {APIS}, got {api!r}")
        self.base_url = base_url.rstrip("/")
        self._path = urllib.parse.urlsplit(self.base_url).path
        self.model = model or "default"
        self.api_key_env = api_key_env
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_retry_after_s = max_retry_after_s
        self.max_concurrency = max_concurrency
        self.api = "completions" if api == "auto" else api
        self._auto_api = api == "auto"
        self.system_prompt = CHAT_SYSTEM_PROMPT if system_prompt is None else system_prompt
        self._seeds: dict[int, np.random.Generator] = {}
        self._rng = random.Random()
        self._lock = threading.Lock()
        self._pid = os.getpid()
        self._pool = _Pool(self.base_url, timeout_s)
        self._executor: ThreadPoolExecutor | None = None
        self._warned_outside = False
        self.server = server
        if check:
            try:
                listing = self._request("GET", "/models", None, retries=0)
            except _Refused as exc:
                logger.warning(
                    "%s refused GET /models (HTTP %d): assuming an OpenAI-compatible server, model %r", self.base_url, exc.code, self.model
                )
                listing = None
            except BackendError as exc:
                raise ConnectionError(f"The model server at {self.base_url} is unreachable: {exc}") from None
            models = listing.get("data") if isinstance(listing, dict) else None
            first = models[0] if isinstance(models, list) and models and isinstance(models[0], dict) else {}
            if model is None and isinstance(first.get("id"), str):
                self.model = first["id"]
            if server == "auto":
                self.server = _OWNERS.get(str(first.get("owned_by", "")).lower(), "openai")
        elif server == "auto":
            self.server = "openai"
        self.constrain = bool(constrain) and self.server in ("llama.cpp", "vllm")
        self.supports_constrained = self.constrain
        self.cache_prompt = self.server == "llama.cpp" if cache_prompt is None else bool(cache_prompt)
        logger.info("HTTP backend %s: server %s, api %s, constrained: %s", self.base_url, self.server, self.api, self.constrain)

    def __repr__(self) -> str:
        return f"HTTPBackend(base_url={self.base_url!r}, model={self.model!r}, server={self.server!r}, api={self.api!r}, api_key_env={self.api_key_env!r})"

    def reset(self, slot: int, seed: int | None) -> None:
        self._seeds[slot] = np.random.default_rng(seed)

    def close(self) -> None:
        """Close the kept connections and the request threads."""
        if self._executor is not None:
            self._executor.shutdown(wait=False)
            self._executor = None
        self._pool.close()

    # -- transport ---------------------------------------------------------------------------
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
            self._pool = _Pool(self.base_url, self.timeout_s)
            self._executor = None

    def _send(self, method: str, path: str, data: bytes | None) -> tuple[int, bytes, str | None]:
        """One HTTP exchange on a kept connection; a reused connection that the server closed
        meanwhile is replaced once, at no cost to the retry budget."""
        for _ in range(2):
            conn, reused = self._pool.get()
            try:
                conn.request(method, self._path + path, body=data, headers=self._headers())
                resp = conn.getresponse()
                payload = resp.read()
            except (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError, ConnectionAbortedError):
                conn.close()
                if reused:
                    continue
                raise
            except BaseException:
                conn.close()
                raise
            if resp.will_close:
                conn.close()
            else:
                self._pool.put(conn)
            return resp.status, payload, resp.getheader("Retry-After")
        raise ConnectionError("the server closed the connection twice")  # pragma: no cover - a reused then a fresh one

    def _request(self, method: str, path: str, body: dict | None, retries: int | None = None, validate=None) -> Any:
        """The JSON answer (passed through ``validate``, which raises ``ValueError`` on a bad
        shape); failures and bad shapes are retried. A 4xx other than 429 raises
        :class:`_Refused` (404/405/400/422: the caller may try another request) or
        :class:`BackendError`."""
        self._after_fork()
        retries = self.retries if retries is None else retries
        data = None if body is None else json.dumps(body).encode()
        problem = ""
        wait: float | None = None
        for attempt in range(retries + 1):
            if attempt:
                delay = backoff_delay(attempt, self.backoff_s, self.max_backoff_s, self._rng)
                if wait is not None:
                    delay = min(wait, self.max_retry_after_s)
                logger.warning("Retrying %s %s%s in %.2f s (%s; try %d of %d)", method, self.base_url, path, delay, problem, attempt + 1, retries + 1)
                time.sleep(delay)
            wait = None
            try:
                status, payload, retry_after = self._send(method, path, data)
            except (TimeoutError, OSError, http.client.HTTPException) as exc:
                problem = f"{type(exc).__name__}: {exc}"
                continue
            if status >= 400:
                problem = f"HTTP {status}"
                if status == 429 or status >= 500:
                    wait = retry_after_s(retry_after)
                    continue
                message = payload[:200].decode("utf-8", "replace")
                if status in (400, 404, 405, 422):
                    raise _Refused(status, f"{method} {self.base_url}{path}: {problem}: {message}")
                raise BackendError(f"{method} {self.base_url}{path}: {problem}")  # the request itself is wrong
            try:
                answer = json.loads(payload)
                return validate(answer) if validate else answer
            except (json.JSONDecodeError, UnicodeDecodeError):
                problem = "the answer is not JSON"
            except ValueError as exc:
                problem = str(exc)
        raise BackendError(f"{method} {self.base_url}{path} failed {retries + 1} times; last: {problem}")

    # -- requests ----------------------------------------------------------------------------
    def _body(self, slot: int, prompt: str, sampling: SamplingConfig, max_tokens: int, constraint: tuple | None) -> tuple[str, dict[str, Any]]:
        rng = self._seeds.setdefault(slot, np.random.default_rng())
        body: dict[str, Any] = {
            "model": self.model,
            "max_tokens": max_tokens,
            "temperature": sampling.temperature,
            "top_p": sampling.top_p,
            "stop": ["\n"],
            "seed": int(rng.integers(2**31)),
        }
        if self.api == "chat":
            # The system message is constant and the table only grows: the rendered chat
            # prompt keeps an identical prefix from step to step (prefix caching).
            body["messages"] = [{"role": "system", "content": self.system_prompt}, {"role": "user", "content": prompt}]
            path = "/chat/completions"
        else:
            body["prompt"] = prompt
            path = "/completions"
        if self.cache_prompt:
            body["cache_prompt"] = True
        if constraint is not None:
            pieces, grammar, lead = constraint
            body.update(self._constraint(pieces, grammar, "" if self.api == "chat" else lead))  # a chat reply is a message of its own
        return path, body

    def _generate(
        self, slot: int, prompt: str, sampling: SamplingConfig, max_tokens: int, constraint: tuple | None = None
    ) -> tuple[str, dict[str, Any]]:
        t = time.perf_counter()
        while True:
            path, body = self._body(slot, prompt, sampling, max_tokens, constraint)
            try:
                out, text = self._request("POST", path, body, validate=_completion_text)
                break
            except _Refused as exc:
                if self._auto_api and self.api == "completions" and exc.code in (404, 405):
                    with self._lock:
                        if self.api == "completions":
                            logger.warning("%s has no completions endpoint (HTTP %d): using chat completions", self.base_url, exc.code)
                            self.api = "chat"
                    continue
                extras = [k for k in ("cache_prompt", "grammar", "structured_outputs") if k in body]
                if exc.code in (400, 422) and extras:
                    # Plain parsing stays the fallback: a server that refuses the extra fields
                    # is asked without them, from now on.
                    with self._lock:
                        if self.constrain or self.cache_prompt:
                            logger.warning(
                                "%s refused the constraint / cache_prompt fields %s (%s): answers are parsed from now on", self.base_url, extras, exc
                            )
                        self.constrain = self.cache_prompt = False
                    constraint = None
                    continue
                raise BackendError(str(exc)) from None
        if self.api == "chat":
            text = _trim_echo(text, prompt)
        usage = out.get("usage") or {}
        return text, {
            "tokens_generated": int(usage.get("completion_tokens", 0) or 0),
            "tokens_prefilled": int(usage.get("prompt_tokens", 0) or 0),
            "latency_s": time.perf_counter() - t,
        }

    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        return self._generate(slot, prompt, sampling, sampling.max_new_tokens)

    def _constraint(self, pieces: Sequence[str], grammar: NumberGrammar, lead: str) -> dict[str, Any]:
        if self.server == "llama.cpp":
            return {"grammar": gbnf_for(pieces, grammar, lead)}
        rx = regex_for(pieces, grammar, lead)
        return {"structured_outputs": {"regex": rx}, "guided_regex": rx}

    def generate_numbers(
        self, slot: int, prompt: str, pieces: Sequence[str], grammar: NumberGrammar, sampling: SamplingConfig, draft: Sequence[str] | None = None
    ) -> tuple[list[str], dict[str, Any]]:
        """The numbers of the open line, written under the server's constraint (``draft`` is
        not used). Without one (refused, or not available) the answer is parsed."""
        # The prompt's trailing space moves into the constraint: a prompt ending in a space
        # tokenises badly.
        stripped = prompt.rstrip(" ")
        lead = prompt[len(stripped) :]
        if self.constrain:
            text, stats = self._generate(slot, stripped, sampling, 16 * len(pieces), (pieces, grammar, lead))
        else:
            text, stats = self.complete(slot, stripped, sampling)
        numbers, exact = _numbers_in(text, pieces, grammar)
        if not exact and self.constrain and not self._warned_outside:
            self._warned_outside = True
            logger.warning("%s answered %r outside its constraint (read leniently; warned once)", self.base_url, text[:80])
        return numbers, stats

    def _map(self, fn, jobs: Sequence[Any]) -> list[Any]:
        def run(job):
            try:
                return fn(job)
            except BackendError as exc:
                return exc

        self._after_fork()
        if len(jobs) <= 1:
            return [run(j) for j in jobs]
        with self._lock:
            if self._executor is None:  # kept: its threads' connections stay open between steps
                self._executor = ThreadPoolExecutor(max_workers=self.max_concurrency, thread_name_prefix="fwm-http")
            executor = self._executor
        return list(executor.map(run, jobs))

    def complete_batch(self, jobs: Sequence[tuple[int, str]], sampling: SamplingConfig) -> list[tuple[str, dict[str, Any]] | BackendError]:
        """``complete`` for many ``(slot, prompt)`` at once; a failed job yields its error."""
        return self._map(lambda job: self.complete(job[0], job[1], sampling), jobs)

    def generate_numbers_batch(self, jobs: Sequence[NumberJob], sampling: SamplingConfig) -> list[tuple[list[str], dict[str, Any]]]:
        """``generate_numbers`` for many slots, sent concurrently; the first failure raises."""
        out = self._map(lambda j: self.generate_numbers(j.slot, j.prompt, j.pieces, j.grammar, sampling, j.draft), jobs)
        for item in out:
            if isinstance(item, BackendError):
                raise item
        return out


def _trim_echo(reply: str, prompt: str) -> str:
    """A chat reply without the open line's label when the model repeated it
    (``"t=4: cart x=..."`` -> ``" cart x=..."``)."""
    text = reply.strip().split("\n", 1)[0]
    label = prompt.rsplit("\n", 1)[-1].strip()
    if label and text.startswith(label):
        text = text[len(label) :]
    return " " + text.lstrip()
