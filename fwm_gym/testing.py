"""Helpers for testing imagined worlds: a local OpenAI-compatible completions server, and the
reference decoder that the fast LLM paths must agree with.

:class:`CompletionServer` listens on ``127.0.0.1`` (a free port) and answers
``POST /v1/completions`` with a function of the prompt, or with a scripted fault, so that the
HTTP backend can be tested against real sockets without any outside server.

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

__all__ = ["CompletionServer", "copy_last_line", "embedded_answerer", "reference_numbers", "FAULTS"]

FAULTS = ("ok", "http500", "garbage", "slow", "drop", "wrong_count", "bad_shape")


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
    from fwm_gym.predict.llm.embedded import load_embedded
    from fwm_gym.predict.llm.transformers_backend import TransformersBackend

    backend = TransformersBackend(*load_embedded())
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


class CompletionServer:
    """A threaded OpenAI-compatible completions server on 127.0.0.1, for tests.

    Args:
        answer: ``answer(prompt, request_body) -> text``.
        faults: a script of behaviours for the successive completion requests (then ``"ok"``):
            ``"ok"``, ``"http500"``, ``"garbage"`` (a body that is not JSON), ``"slow"`` (answers
            after ``slow_s`` seconds), ``"drop"`` (closes the connection without answering),
            ``"wrong_count"`` (an answer missing its last field), ``"bad_shape"`` (JSON without
            ``choices``).
        slow_s: delay of a ``"slow"`` answer.
    """

    def __init__(self, answer: Callable[[str, dict[str, Any]], str] = copy_last_line, faults: Iterable[str] = (), slow_s: float = 2.0):
        self.answer = answer
        self.faults = list(faults)
        unknown = set(self.faults) - set(FAULTS)
        if unknown:
            raise ValueError(f"Unknown faults {sorted(unknown)}; known: {FAULTS}")
        self.slow_s = slow_s
        self.requests: list[dict[str, Any]] = []
        self.headers: list[dict[str, str]] = []
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep test output clean
                pass

            def _send(self, code: int, payload: bytes) -> None:
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (a timeout test)
                    pass

            def do_GET(self):
                if self.path.rstrip("/").endswith("/models"):
                    self._send(200, json.dumps({"data": [{"id": "test-model"}]}).encode())
                else:
                    self._send(404, b"{}")

            def do_POST(self):
                length = int(self.headers.get("Content-Length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                with server._lock:
                    server.requests.append(body)
                    server.headers.append(dict(self.headers))
                    fault = server.faults.pop(0) if server.faults else "ok"
                if fault == "http500":
                    self._send(500, b'{"error": "boom"}')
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
                    time.sleep(server.slow_s)
                text = server.answer(body.get("prompt", ""), body)
                if fault == "wrong_count":
                    text = text.rsplit(" ", 2)[0]
                usage = {"prompt_tokens": len(body.get("prompt", "")) // 4, "completion_tokens": max(len(text) // 2, 1)}
                self._send(200, json.dumps({"choices": [{"text": text, "index": 0}], "usage": usage}).encode())

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._httpd.block_on_close = False  # do not wait for answers a timed-out client left behind
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True)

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
