"""An OpenAI-compatible completions server as an :class:`~fwm_gym.predict.llm.backend.LLMBackend`.

For vLLM, llama.cpp's server, Ollama or OpenAI: the way to scale the imagined world beyond one
machine. It speaks ``POST {base_url}/completions`` (completion style: the world's prompts are
tables to continue), asks for one line (``stop: ["\\n"]``) and leaves parsing to the predictor.

* Every request has a timeout; a failed request (connection error, timeout, HTTP 5xx or 429,
  a body that is not JSON or not a completion) is retried ``retries`` times with exponential backoff,
  then :class:`BackendError` is raised. No call waits longer than
  ``timeout_s * (retries + 1) + backoff`` in total.
* The API key is read from the environment variable named by ``api_key_env`` (never passed as
  an argument, never logged or shown in ``repr``).
* ``complete_batch`` sends the requests of many envs concurrently.
* At construction the server is asked for ``{base_url}/models``; an unreachable server is a
  clear error naming the URL.

Remote sampling cannot be made deterministic from here (a ``seed`` is sent, which some servers
honour): rollouts through this backend are not reproducible in general.
"""

from __future__ import annotations

import json
import os
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from fwm_gym.predict.llm.backend import BackendBase, BackendError, SamplingConfig

__all__ = ["HTTPBackend", "BackendError"]


def _completion_text(answer: Any) -> tuple[dict, str]:
    try:
        text = answer["choices"][0]["text"]
    except (KeyError, IndexError, TypeError):
        text = None
    if not isinstance(text, str):
        raise ValueError(f"unexpected answer shape {str(answer)[:120]!r}")
    return answer, text


class HTTPBackend(BackendBase):
    """OpenAI-compatible completions backend.

    Args:
        base_url: e.g. ``"http://127.0.0.1:8000/v1"``.
        model: the model name the server expects.
        api_key_env: name of the environment variable holding the API key (unset: no key sent).
        timeout_s: per-request timeout.
        retries: extra tries of a failed request.
        backoff_s: first backoff; doubled after each failure.
        max_concurrency: requests in flight at once in ``complete_batch``.
        check: ask ``/models`` at construction.
    """

    supports_constrained = False
    deterministic = False  # a seed is sent, but a server need not honour it
    batched = True  # concurrent requests

    def __init__(
        self,
        base_url: str,
        model: str = "default",
        api_key_env: str = "OPENAI_API_KEY",
        timeout_s: float = 30.0,
        retries: int = 2,
        backoff_s: float = 0.25,
        max_concurrency: int = 16,
        check: bool = True,
    ):
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"Expected an http(s) base_url, got {base_url!r}")
        if timeout_s <= 0 or retries < 0 or backoff_s < 0 or max_concurrency < 1:
            raise ValueError(
                f"Expected timeout_s > 0, retries >= 0, backoff_s >= 0, max_concurrency >= 1, got {timeout_s}, {retries}, {backoff_s}, {max_concurrency}"
            )
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key_env = api_key_env
        self.timeout_s = timeout_s
        self.retries = retries
        self.backoff_s = backoff_s
        self.max_concurrency = max_concurrency
        self._seeds: dict[int, np.random.Generator] = {}
        if check:
            try:
                self._request("GET", "/models", None, retries=0)
            except BackendError as exc:
                raise ConnectionError(f"The model server at {self.base_url} is unreachable: {exc}") from None

    def __repr__(self) -> str:
        return f"HTTPBackend(base_url={self.base_url!r}, model={self.model!r}, api_key_env={self.api_key_env!r})"

    def reset(self, slot: int, seed: int | None) -> None:
        self._seeds[slot] = np.random.default_rng(seed)

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def _request(self, method: str, path: str, body: dict | None, retries: int | None = None, validate=None) -> Any:
        """The JSON answer (passed through ``validate``, which raises ``ValueError`` on a bad
        shape); failures and bad shapes are retried."""
        retries = self.retries if retries is None else retries
        data = None if body is None else json.dumps(body).encode()
        delay = self.backoff_s
        problem = ""
        for attempt in range(retries + 1):
            if attempt:
                time.sleep(delay)
                delay *= 2
            req = urllib.request.Request(self.base_url + path, data=data, method=method, headers=self._headers())
            try:
                with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                    payload = resp.read()
                answer = json.loads(payload)
                return validate(answer) if validate else answer
            except urllib.error.HTTPError as exc:
                problem = f"HTTP {exc.code}"
                if exc.code < 500 and exc.code != 429:  # the request itself is wrong: retrying will not help
                    raise BackendError(f"{method} {self.base_url}{path}: {problem}") from None
            except (urllib.error.URLError, TimeoutError, ConnectionError, OSError) as exc:
                problem = f"{type(exc).__name__}: {getattr(exc, 'reason', exc)}"
            except (json.JSONDecodeError, UnicodeDecodeError):
                problem = "the answer is not JSON"
            except ValueError as exc:
                problem = str(exc)
        raise BackendError(f"{method} {self.base_url}{path} failed {retries + 1} times; last: {problem}")

    def complete(self, slot: int, prompt: str, sampling: SamplingConfig) -> tuple[str, dict[str, Any]]:
        t = time.perf_counter()
        rng = self._seeds.setdefault(slot, np.random.default_rng())
        body = {
            "model": self.model,
            "prompt": prompt,
            "max_tokens": sampling.max_new_tokens,
            "temperature": sampling.temperature,
            "top_p": sampling.top_p,
            "stop": ["\n"],
            "seed": int(rng.integers(2**31)),
        }
        out, text = self._request("POST", "/completions", body, validate=_completion_text)
        usage = out.get("usage") or {}
        return text, {
            "tokens_generated": int(usage.get("completion_tokens", 0) or 0),
            "tokens_prefilled": int(usage.get("prompt_tokens", 0) or 0),
            "latency_s": time.perf_counter() - t,
        }

    def complete_batch(self, jobs: Sequence[tuple[int, str]], sampling: SamplingConfig) -> list[tuple[str, dict[str, Any]] | BackendError]:
        """``complete`` for many ``(slot, prompt)`` at once; a failed job yields its error."""

        def run(job):
            try:
                return self.complete(job[0], job[1], sampling)
            except BackendError as exc:
                return exc

        with ThreadPoolExecutor(max_workers=min(self.max_concurrency, max(len(jobs), 1))) as pool:
            return list(pool.map(run, jobs))
