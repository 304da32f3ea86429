"""Helpers for testing imagined worlds: a local OpenAI-compatible server, and the reference
decoder that the fast LLM paths must agree with.

:class:`CompletionServer` listens on ``127.0.0.1`` (a free port) and answers
``POST /v1/completions`` and ``POST /v1/chat/completions`` with a function of the prompt, or
with a scripted fault (a 429 with ``Retry-After`` among them), so that the HTTP backend can be
tested against real sockets without any outside server. It speaks HTTP/1.1 keep-alive and
records which connection each request came on; it can pose as llama.cpp's server or vLLM
(``owned_by``), and then enforces the constraint a request carries: the answer is cut to the
longest start that the request's GBNF ``grammar`` or ``structured_outputs`` regex allows, and
a malformed one is a 400, as a real server answers.

Example:
    >>> with CompletionServer(copy_last_line) as server:
    ...     server.url.startswith("http://127.0.0.1:")
    True
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable, Iterable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

__all__ = ["CompletionServer", "copy_last_line", "embedded_answerer", "reference_numbers", "gbnf_to_regex", "FAULTS"]

FAULTS = ("ok", "http500", "garbage", "slow", "drop", "wrong_count", "bad_shape", "rate_limited")


def copy_last_line(prompt: str, body: dict[str, Any]) -> str:
    """A 'model' that repeats the numbers of the prompt's last history line."""
    lines = [line for line in prompt.split("\n")[:-1] if re.match(r"t=\d+: ", line)]  # the last one is the open line
    if not lines:
        return " nothing to copy"
    values = re.sub(r"^action=[^,]*, ", "", lines[-1].split(": ", 1)[1])  # a difference mode's leading action
    return " " + values.rsplit(", action=", 1)[0] + ", action="


def embedded_answerer() -> Callable[[str, dict[str, Any]], str]:
    """Answers with the embedded Gemma 3 270M (plain ``generate``)."""
    from fwm_gym.predict.llm.backend import SamplingConfig
    from fwm_gym.predict.llm.model_loading import load_embedded
    from fwm_gym.predict.llm.transformers_backend import TransformersBackend

    backend = TransformersBackend(*load_embedded())  # a test helper: loaded now, outside any fork
    lock = threading.Lock()

    def answer(prompt: str, body: dict[str, Any]) -> str:
        sampling = SamplingConfig(
            temperature=float(body.get("temperature", 0.0)),
            top_p=float(body.get("top_p", 1.0)) or 1.0,
            max_new_tokens=int(body.get("max_tokens", 32)),
        )
        with lock:
            text, _ = backend.complete(0, prompt, sampling)
        return text.split("\n", 1)[0]

    return answer


def gbnf_to_regex(grammar: str) -> str:
    """The regex of a GBNF grammar of the shape :func:`~fwm_gym.predict.llm.llamacpp_backend.gbnf_for`
    writes (``root`` a sequence of string literals and rule names; rules of literals, ``[..]``
    classes and ``?``). Anything else is a ``ValueError``: the test server's stand-in for
    llama.cpp's grammar parser."""
    rules: dict[str, str] = {}
    for line in grammar.strip().splitlines():
        name, sep, rhs = line.partition("::=")
        if not sep or not re.fullmatch(r"[a-z][a-z0-9-]*", name.strip()):
            raise ValueError(f"not a GBNF rule: {line!r}")
        rules[name.strip()] = rhs.strip()

    def expand(rhs: str, depth: int = 0) -> str:
        if depth > 4:
            raise ValueError("GBNF rules nest too deeply")
        out, pos = "", 0
        token = re.compile(r'\s*(?:"((?:[^"\\]|\\.)*)"|(\[[^\]]*\])|([a-z][a-z0-9-]*))(\??)')
        while pos < len(rhs.rstrip()):
            m = token.match(rhs, pos)
            if m is None:
                raise ValueError(f"unexpected GBNF at {rhs[pos : pos + 20]!r}")
            literal, klass, ref, optional = m.groups()
            if literal is not None:
                part = re.escape(json.loads('"' + literal + '"'))
            elif klass is not None:
                part = klass
            else:
                if ref not in rules:
                    raise ValueError(f"undefined GBNF rule {ref!r}")
                part = expand(rules[ref], depth + 1)
            out += f"(?:{part}){optional}"
            pos = m.end()
        return out

    if "root" not in rules:
        raise ValueError("GBNF grammar without a root rule")
    return expand(rules["root"])


def _longest_allowed_start(pattern: str, text: str) -> str:
    """The longest start of ``text`` that fully matches ``pattern`` (what a constrained model
    writing ``text``'s characters would stop at), or ``""``."""
    rx = re.compile(pattern)
    for end in range(len(text), -1, -1):
        if rx.fullmatch(text[:end]):
            return text[:end]
    return ""


class _Server(ThreadingHTTPServer):
    """The HTTP server of a :class:`CompletionServer` (``owner``: whose settings it answers by)."""

    owner: CompletionServer


class _Handler(BaseHTTPRequestHandler):
    """One request to a :class:`CompletionServer`, answered as its settings say."""

    protocol_version = "HTTP/1.1"  # keep-alive, as real servers

    @property
    def owner(self) -> CompletionServer:
        server = self.server
        assert isinstance(server, _Server)
        return server.owner

    def log_message(self, *args):  # keep test output clean
        pass

    def _send(self, code: int, payload: bytes, headers: dict[str, str] | None = None) -> None:
        try:
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(payload)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(payload)
        except (BrokenPipeError, ConnectionResetError):  # the client gave up (a timeout test)
            pass

    def do_GET(self):
        if self.path.rstrip("/").endswith("/models"):
            self._send(
                200, json.dumps({"object": "list", "data": [{"id": "test-model", "object": "model", "owned_by": self.owner.owned_by}]}).encode()
            )
        else:
            self._send(404, b"{}")

    def do_POST(self):
        length = int(self.headers.get("Content-Length", 0))
        body = json.loads(self.rfile.read(length) or b"{}")
        chat = self.path.rstrip("/").endswith("/chat/completions")
        with self.owner._lock:
            self.owner.requests.append(body)
            self.owner.headers.append(dict(self.headers))
            self.owner.paths.append(self.path)
            self.owner.peers.append(self.client_address[:2])
            fault = self.owner.faults.pop(0) if self.owner.faults else "ok"
        if not chat and not self.path.rstrip("/").endswith("/completions") or (self.owner.chat_only and not chat):
            self._send(404, b'{"error": "not found"}')
            return
        if fault == "http500":
            self._send(500, b'{"error": "boom"}')
            return
        if fault == "rate_limited":
            self._send(429, b'{"error": "slow down"}', {"Retry-After": self.owner.retry_after})
            return
        if fault == "garbage":
            self._send(200, b"<<this is not json>>")
            return
        if fault == "drop":
            self.close_connection = True
            self.connection.shutdown(2)
            return
        if fault == "bad_shape":
            self._send(200, b'{"id": "x"}')
            return
        if fault == "slow":
            time.sleep(self.owner.slow_s)
        try:
            pattern = self.owner._constraint(body)
        except ValueError as exc:
            self._send(400, json.dumps({"error": str(exc)}).encode())
            return
        if chat:
            users = [m.get("content", "") for m in body.get("messages", []) if m.get("role") == "user"]
            prompt = users[-1] if users else ""
        else:
            prompt = body.get("prompt", "")
        text = self.owner.answer(prompt, body)
        if pattern is not None:
            text = _longest_allowed_start(pattern, (text.lstrip() if chat else text))
        if fault == "wrong_count":
            text = text.rsplit(" ", 2)[0]
        usage = {"prompt_tokens": len(prompt) // 4, "completion_tokens": max(len(text) // 2, 1)}
        choice: dict[str, Any] = {"index": 0}
        choice.update({"message": {"role": "assistant", "content": text}} if chat else {"text": text})
        self._send(200, json.dumps({"choices": [choice], "usage": usage}).encode())


class CompletionServer:
    """A threaded OpenAI-compatible server on 127.0.0.1, for tests.

    Args:
        answer: ``answer(prompt, request_body) -> text`` (for a chat request the prompt is the
            last user message).
        faults: a script of behaviours for the successive completion requests (then ``"ok"``):
            ``"ok"``, ``"http500"``, ``"garbage"`` (a body that is not JSON), ``"slow"`` (answers
            after ``slow_s`` seconds), ``"drop"`` (closes the connection without answering),
            ``"wrong_count"`` (an answer missing its last field), ``"bad_shape"`` (JSON without
            ``choices``), ``"rate_limited"`` (HTTP 429 with ``Retry-After: retry_after``).
        slow_s: delay of a ``"slow"`` answer.
        owned_by: the ``owned_by`` of the listed model (``"llamacpp"``: llama.cpp's server,
            ``"vllm"``; others are a plain server, which answers as if no constraint was sent).
        chat_only: answer 404 on ``/v1/completions`` (a chat-only server).
        refuse_constraints: answer 400 to a request carrying a constraint.
        retry_after: the ``Retry-After`` header of a ``"rate_limited"`` answer.

    Attributes:
        requests, headers, paths, peers: each request's body, headers, path, and client
            ``(host, port)`` (one port per connection).
    """

    def __init__(
        self,
        answer: Callable[[str, dict[str, Any]], str] = copy_last_line,
        faults: Iterable[str] = (),
        slow_s: float = 2.0,
        owned_by: str = "test",
        chat_only: bool = False,
        refuse_constraints: bool = False,
        retry_after: str = "1",
    ):
        self.answer = answer
        self.faults = list(faults)
        unknown = set(self.faults) - set(FAULTS)
        if unknown:
            raise ValueError(f"Unknown faults {sorted(unknown)}; known: {FAULTS}")
        self.slow_s = slow_s
        self.owned_by = owned_by
        self.chat_only = chat_only
        self.refuse_constraints = refuse_constraints
        self.retry_after = retry_after
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self.paths: list[str] = []
        self.peers: list[tuple[str, int]] = []
        self._lock = threading.Lock()
        self._httpd = _Server(("127.0.0.1", 0), _Handler)
        self._httpd.owner = self
        self._httpd.daemon_threads = True
        self._httpd.block_on_close = False  # do not wait for answers a timed-out client left behind
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)

    def _constraint(self, body: dict[str, Any]) -> str | None:
        """The regex the answer must follow, as the posed-as server reads the request; a
        malformed constraint (or any, with ``refuse_constraints``) is a ``ValueError``."""
        grammar = body.get("grammar")
        structured = body.get("structured_outputs")
        regex = structured.get("regex") if isinstance(structured, dict) else body.get("guided_regex")
        if (grammar is not None or regex is not None) and self.refuse_constraints:
            raise ValueError("constraints are not supported here")
        if self.owned_by == "llamacpp" and grammar is not None:
            return gbnf_to_regex(grammar)
        if self.owned_by == "vllm" and regex is not None:
            try:
                re.compile(regex)
            except re.error as exc:
                raise ValueError(f"invalid regex: {exc}") from None
            return regex
        return None

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host!s}:{port}/v1"

    def __enter__(self) -> CompletionServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()


def reference_numbers(model, tokenizer, prompt: str, pieces, grammar) -> list[str]:
    """Greedy numbers for the template's gaps from a cache-free, full-vocabulary decoder masked
    to the grammar: the whole text is run through ``model`` for every character, with
    ``transformers``' own attention masks. What the fast decoder must return greedily."""
    import torch

    text = prompt
    out = []
    for piece in pieces:
        text += piece
        number = ""
        while grammar.allowed(number):
            allowed = sorted(grammar.allowed(number))
            with torch.inference_mode():
                logits = model(torch.tensor([tokenizer(text + number).input_ids])).logits[0, -1]
            ids = [tokenizer(c, add_special_tokens=False).input_ids[0] for c in allowed]
            number += allowed[int(torch.argmax(logits[ids]))]
        out.append(number)
        text += number
    return out
