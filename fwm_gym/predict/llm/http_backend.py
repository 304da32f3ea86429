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
* Time is bounded twice: ``timeout_s`` bounds one try as a whole (connecting, sending and
  reading the whole answer: a server that trickles a byte a second is cut off at
  ``timeout_s``, not after every byte), and ``deadline_s`` bounds a call with all its tries,
  backoffs and ``Retry-After`` waits. The LLM predictor also gives each step a deadline (the
  backend's ``deadline_s`` by default): every request of one step, resamples included, ends
  by then (:meth:`HTTPBackend.deadline`).
* A failed try (connection error, timeout, HTTP 5xx or 429, a body that is not JSON or not a
  completion, an answer over ``max_response_bytes``) is retried ``retries`` times with jittered
  exponential backoff (``backoff_s`` doubling, times a random factor in [0.5, 1.5), at most
  ``max_backoff_s``); a ``Retry-After`` header (seconds or an HTTP date) sets the wait instead,
  up to ``max_retry_after_s``; a wait that would pass the deadline is not waited. Then
  :class:`BackendError` is raised. Retries are logged.
* An answer is read up to ``max_response_bytes`` (1 MB by default; a completion of one line
  is a few hundred bytes): the rest of a larger one is never read (the connection is dropped)
  and the try fails. The completion text kept (in ``info["predictor"]["answers"]``, in error
  messages) is cut to :data:`MAX_ANSWER_CHARS` characters. A malformed ``usage`` (NaN, a
  string, a list, a negative or absurd count) reads as 0 tokens, counted in the answer's
  ``malformed_usage`` (logged once): it never fails a step.
* A circuit breaker: after ``breaker_failures`` calls in a row failed (each after its
  retries), the server is not asked for ``breaker_cooldown_s``: calls fail at once with
  :class:`CircuitOpenError` (a :class:`BackendError`; counted in ``breaker_skipped``, and in
  the prediction's ``circuit_open``; logged once per outage). Then one call probes the server:
  an answer closes the breaker (logged), a failure opens it again. A dead server so costs
  about two deadlines and a probe per cooldown, not a deadline every step.
* The API key is read from the environment variable named by ``api_key_env`` (never passed as
  an argument, never logged or shown in ``repr``).
* ``complete_batch`` / ``generate_numbers_batch`` send the requests of many envs concurrently.
* At construction the server is asked for ``{base_url}/models``; an unreachable server is a
  clear error naming the URL.

Remote sampling cannot be made deterministic from here (a ``seed`` is sent, which some servers
honour): rollouts through this backend are not reproducible in general.

The pieces are modules of their own: :mod:`~fwm_gym.predict.llm.http_client` (one JSON request
with its tries, deadline and breaker: the backend's base class), :mod:`~fwm_gym.predict.llm.http_transport` (kept
connections, the per-try watchdog, the response-size cap), :mod:`~fwm_gym.predict.llm.http_retry`
(backoff, ``Retry-After``, the call's and the step's deadlines, the circuit breaker) and
:mod:`~fwm_gym.predict.llm.http_answers` (reading an answer: its text, its numbers, its ``usage``).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from fwm_gym.predict.llm.backend import BackendBase, BackendError, NumberJob, SamplingConfig
from fwm_gym.predict.llm.http_answers import MAX_ANSWER_CHARS, completion_text, numbers_in, regex_for, short, trim_echo, usage_counts
from fwm_gym.predict.llm.http_client import RetryingClient, check_settings
from fwm_gym.predict.llm.http_retry import Breaker, CircuitOpenError, Refused, backoff_delay, retry_after_s
from fwm_gym.predict.llm.http_transport import Watchdog
from fwm_gym.predict.llm.llamacpp_backend import gbnf_for
from fwm_gym.predict.llm.prompt import NumberGrammar

__all__ = [
    "HTTPBackend",
    "BackendError",
    "CircuitOpenError",
    "SERVERS",
    "APIS",
    "CHAT_SYSTEM_PROMPT",
    "MAX_ANSWER_CHARS",
    "regex_for",
    "backoff_delay",
    "retry_after_s",
]

logger = logging.getLogger(__name__)
_Watchdog = Watchdog  # its name here before the split into modules (tests patch its IDLE_S)

SERVERS = ("auto", "llama.cpp", "vllm", "openai")
APIS = ("auto", "completions", "chat")
CHAT_SYSTEM_PROMPT = (
    "You continue data tables. The user sends a table whose last line is unfinished. "
    "Reply with the rest of that last line only, in the format of the lines above it: "
    "no explanation, no other lines."
)
_OWNERS = {"llamacpp": "llama.cpp", "vllm": "vllm"}


class HTTPBackend(RetryingClient, BackendBase):
    """OpenAI-compatible completions / chat backend.

    Args:
        base_url: e.g. ``"http://127.0.0.1:8000/v1"``.
        model: the model name the server expects (default: the first one ``/models`` lists,
            else ``"default"``).
        api_key_env: name of the environment variable holding the API key (unset: no key sent).
        timeout_s: the longest one try may take, all of it (connecting, sending, reading the
            whole answer).
        deadline_s: the longest one call may take, with its retries and waits (and the LLM
            predictor's default deadline of a step).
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
        max_response_bytes: the largest answer read (larger ones fail the try, unread).
        breaker_failures: failed calls in a row that open the circuit breaker (0: never).
        breaker_cooldown_s: how long an open breaker keeps calls from the server before one
            probe.

    Attributes:
        breaker_opened, breaker_skipped: how often the circuit breaker opened, and the calls
            it refused meanwhile.
    """

    supports_constrained = False
    deterministic = False  # a seed is sent, but a server need not honour it
    batched = True  # concurrent requests

    def __init__(
        self,
        base_url: str,
        model: str | None = None,
        api_key_env: str = "OPENAI_API_KEY",
        timeout_s: float = 10.0,
        deadline_s: float = 10.0,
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
        max_response_bytes: int = 1_000_000,
        breaker_failures: int = 2,
        breaker_cooldown_s: float = 30.0,
    ):
        if not isinstance(base_url, str) or not base_url.startswith(("http://", "https://")):
            raise ValueError(f"Expected an http(s) base_url, got {base_url!r}")
        check_settings(
            timeout_s=timeout_s,
            deadline_s=deadline_s,
            breaker_cooldown_s=breaker_cooldown_s,
            backoff_s=backoff_s,
            max_backoff_s=max_backoff_s,
            max_retry_after_s=max_retry_after_s,
            retries=retries,
            max_concurrency=max_concurrency,
            max_response_bytes=max_response_bytes,
            breaker_failures=breaker_failures,
        )
        if server not in SERVERS:
            raise ValueError(f"Expected server one of {SERVERS}, got {server!r}")
        if api not in APIS:
            raise ValueError(f"Expected api one of {APIS}, got {api!r}")
        self._init_client(base_url, api_key_env, timeout_s, deadline_s, (retries, backoff_s, max_backoff_s, max_retry_after_s), max_response_bytes)
        self._breaker = Breaker(self.base_url, breaker_failures, float(breaker_cooldown_s))
        self.model = model or "default"
        self.max_concurrency = max_concurrency
        self.api = "completions" if api == "auto" else api
        self._auto_api = api == "auto"
        self.system_prompt = CHAT_SYSTEM_PROMPT if system_prompt is None else system_prompt
        self._seeds: dict[int, np.random.Generator] = {}
        self._lock = threading.Lock()
        self._executor: ThreadPoolExecutor | None = None
        self._warned_outside = False
        self._warned_usage = False
        self.server = server
        if check:
            try:
                listing = self._request("GET", "/models", None, retries=0, guarded=False)
            except Refused as exc:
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
        self._watchdog.stop()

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
        end = self._end()  # one deadline for the call, whichever requests it takes
        while True:
            path, body = self._body(slot, prompt, sampling, max_tokens, constraint)
            try:
                out, text = self._request("POST", path, body, validate=completion_text, end=end)
                break
            except Refused as exc:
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
            text = trim_echo(text, prompt)
        generated, prefilled, malformed = usage_counts(out)
        stats: dict[str, Any] = {"tokens_generated": generated, "tokens_prefilled": prefilled, "latency_s": time.perf_counter() - t}
        if malformed:
            stats["malformed_usage"] = 1
            if not self._warned_usage:
                self._warned_usage = True
                logger.warning("%s answered a malformed usage %s: read as 0 tokens, counted (warned once)", self.base_url, short(out.get("usage")))
        return text, stats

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
        numbers, exact = numbers_in(text, pieces, grammar)
        if not exact and self.constrain and not self._warned_outside:
            self._warned_outside = True
            logger.warning("%s answered %r outside its constraint (read leniently; warned once)", self.base_url, text[:80])
        return numbers, stats

    def _map(self, fn, jobs: Sequence[Any]) -> list[Any]:
        until = self._deadlines.until  # the caller's deadline, for the request threads too

        def run(job):
            with self._deadlines.at(until):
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
