"""Servers that stall or lie, specs that make no sense (issue 31).

Every server here is a real one on 127.0.0.1 (a threaded ``http.server``), and every test is
bounded in time: a step against a server that trickles, hangs, floods or lies about its usage
returns within its deadline, and what went wrong is counted in the prediction's stats.
"""

import copy
import json
import logging
import math
import random
import re
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

import fwm_gym
from fwm_gym.predict import BackendError, PredictionRequest
from fwm_gym.predict.llm.backend import SamplingConfig
from fwm_gym.predict.llm.http_backend import MAX_ANSWER_CHARS, CircuitOpenError, HTTPBackend
from fwm_gym.predict.llm.predictor import LLMPredictor, default_sampling
from fwm_gym.testing import copy_last_line
from fwm_gym.world.spec import WorldSpec, load_spec

SPEC = load_spec("cartpole_pymunk")


def _request(slot=0):
    history = np.array([[[70.0 + t, 67.8], [70.5 + t, 50.0]] for t in range(3)])
    return PredictionRequest.for_world(SPEC, history, [1, 1, 0], slot=slot)


class Hostile:
    """A completion server on 127.0.0.1 whose POST answers are ``behaviour(handler, body)``
    (``GET /models`` answers normally). ``behaviour`` may be changed while it runs."""

    def __init__(self, behaviour):
        self.behaviour = behaviour
        self.stop = threading.Event()
        self.posts = 0
        owner = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            server_stop = self.stop  # set when the test ends: a hanging handler returns

            def setup(self):
                super().setup()
                self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms delayed-ACK stall per answer

            def log_message(self, *args):
                pass

            def answer(self, payload: bytes, code: int = 200, headers=None):
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(payload)

            def do_GET(self):
                self.answer(json.dumps({"data": [{"id": "m", "owned_by": "test"}]}).encode())

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
                owner.posts += 1
                try:
                    owner.behaviour(self, body)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up: as it should
                    self.close_connection = True

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True

    @property
    def url(self):
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self):
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.httpd.shutdown()
        self.httpd.server_close()


def completion(text: str, usage: str | None = None) -> bytes:
    """A completion's JSON text; ``usage`` is spliced in raw (``NaN`` is not JSON, but servers send it)."""
    out = json.dumps({"choices": [{"text": text}]})
    return (out[:-1] + f', "usage": {usage}}}' if usage is not None else out).encode()


def ok(h, body):
    h.answer(completion(copy_last_line(body["prompt"], body)))


def hang(h, body):
    h.server_stop.wait(30)


def backend(url, **kwargs):
    kwargs.setdefault("backoff_s", 0.01)
    return HTTPBackend(url, check=False, **kwargs)


def predictor(url, **kwargs):
    keys = ("timeout_s", "deadline_s", "retries", "breaker_failures", "breaker_cooldown_s", "max_response_bytes", "backoff_s")
    http = backend(url, **{k: kwargs.pop(k) for k in keys if k in kwargs})
    kwargs.setdefault("on_backend_error", "fallback")
    return LLMPredictor(SPEC, http, decoding="free", **kwargs)


# -- time --------------------------------------------------------------------------------------


def trickle_body(h, body):
    """Headers at once, then one byte of the answer every 50 ms: no socket read ever times out."""
    h.send_response(200)
    h.send_header("Content-Length", "100000")
    h.end_headers()
    while not h.server_stop.is_set():
        h.wfile.write(b" ")
        h.wfile.flush()
        time.sleep(0.05)


def trickle_headers(h, body):
    h.wfile.write(b"HTTP/1.1 200 OK\r\n")
    while not h.server_stop.is_set():
        h.wfile.write(b"X-A: b\r\n")
        h.wfile.flush()
        time.sleep(0.05)


@pytest.fixture
def serve():
    """``serve(behaviour)``: a running :class:`Hostile`, closed after the test."""
    servers = []

    def start(behaviour):
        servers.append(Hostile(behaviour).__enter__())
        return servers[-1]

    yield start
    for s in servers:
        s.__exit__(None, None, None)


@pytest.mark.parametrize("behaviour", [trickle_body, trickle_headers, hang], ids=["trickled-body", "trickled-headers", "hung"])
def test_a_try_ends_at_its_timeout_however_the_server_trickles(serve, behaviour):
    server = serve(behaviour)
    http = backend(server.url, timeout_s=0.4, retries=0)
    t = time.perf_counter()
    with pytest.raises(BackendError, match="no complete answer within timeout_s=0.4 s"):
        http.complete(0, "t=0: ", SamplingConfig())
    assert time.perf_counter() - t < 0.4 + 0.5
    http.close()


def test_a_call_ends_at_its_deadline_with_its_retries_and_waits(serve):
    server = serve(trickle_body)
    http = backend(server.url, timeout_s=0.3, deadline_s=0.8, retries=5)
    t = time.perf_counter()
    with pytest.raises(BackendError, match="failed"):
        http.complete(0, "t=0: ", SamplingConfig())
    assert time.perf_counter() - t < 0.8 + 0.5

    def limited(h, body):
        h.answer(b"{}", 429, {"Retry-After": "30"})

    server.behaviour = limited
    http = backend(server.url, deadline_s=0.5, max_retry_after_s=30.0)
    t = time.perf_counter()
    with pytest.raises(BackendError, match="no time left for a retry"):
        http.complete(0, "t=0: ", SamplingConfig())
    assert time.perf_counter() - t < 0.5


def test_a_step_ends_at_its_deadline_resamples_and_batched_envs_included(serve):
    server = serve(hang)
    pred = predictor(server.url, timeout_s=5.0, deadline_s=5.0, step_deadline_s=0.5, breaker_failures=0, max_resamples=5)
    t = time.perf_counter()
    out = pred.predict([_request(slot=i) for i in range(4)])  # concurrent requests: the deadline reaches their threads
    assert time.perf_counter() - t < 0.5 + 0.6
    assert all(p.fallback == "constant_velocity" and p.stats["deadline_passed"] == 1 for p in out)

    def slow_wrong(h, body):  # a parse failure every 0.15 s: resampled until the deadline
        time.sleep(0.15)
        h.answer(completion(" cart x=1.0"))

    server.behaviour = slow_wrong
    pred = predictor(server.url, step_deadline_s=0.5, max_resamples=20)
    t = time.perf_counter()
    p = pred.predict([_request()])[0]
    assert time.perf_counter() - t < 0.5 + 0.4
    assert p.fallback == "constant_velocity" and p.stats["deadline_passed"] == 1 and 2 <= p.stats["attempts"] <= 5


def test_the_step_deadline_defaults_to_the_backends_and_is_checked():
    http = HTTPBackend("http://127.0.0.1:9/v1", check=False, deadline_s=3.0)
    assert LLMPredictor(SPEC, http, decoding="free").step_deadline_s == 3.0
    assert LLMPredictor(SPEC, http, decoding="free", step_deadline_s=1.5).step_deadline_s == 1.5
    for bad in (0, -1.0, math.nan, "1", True):
        with pytest.raises(ValueError, match="step_deadline_s"):
            LLMPredictor(SPEC, http, decoding="free", step_deadline_s=bad)
    for kwargs in ({"timeout_s": math.nan}, {"deadline_s": 0}, {"retries": -1}, {"max_response_bytes": 0}, {"breaker_cooldown_s": math.inf}):
        with pytest.raises(ValueError, match=next(iter(kwargs))):
            HTTPBackend("http://127.0.0.1:9/v1", check=False, **kwargs)


def test_the_watchdog_thread_ends_when_idle_and_comes_back(serve, monkeypatch):
    from fwm_gym.predict.llm import http_backend

    monkeypatch.setattr(http_backend._Watchdog, "IDLE_S", 0.1)
    server = serve(ok)
    http = backend(server.url)
    prompt = "t=0: cart x=1.0, pole x=2.0 y=3.0, action=1\nt=1: "
    http.complete(0, prompt, SamplingConfig())
    assert http._watchdog._thread is not None
    time.sleep(0.4)
    assert http._watchdog._thread is None  # no thread is left behind by an idle backend
    http.complete(0, prompt, SamplingConfig())
    http.close()


# -- the circuit breaker -------------------------------------------------------------------------


def test_a_hung_server_costs_two_deadlines_and_the_probes_not_one_per_step(serve, caplog):
    server = serve(hang)
    deadline = 0.3
    pred = predictor(server.url, timeout_s=5.0, step_deadline_s=deadline, breaker_cooldown_s=1.0)
    t = time.perf_counter()
    with caplog.at_level(logging.WARNING, logger="fwm_gym"):
        preds = [pred.predict([_request()])[0] for _ in range(100)]
    elapsed = time.perf_counter() - t
    probes = int(elapsed / 1.0) + 1
    assert elapsed < 2 * deadline + probes * deadline + 1.0, elapsed
    assert all(p.fallback == "constant_velocity" for p in preds)
    assert sum(p.stats.get("circuit_open", 0) for p in preds) >= 90  # visible in every such step's stats
    assert pred.backend.breaker_opened == 1 and pred.backend.breaker_skipped >= 90
    assert sum("circuit breaker open" in r.getMessage() for r in caplog.records) == 1  # logged once

    server.behaviour = ok  # the server comes back: the next probe closes the breaker
    time.sleep(1.05)
    with caplog.at_level(logging.WARNING, logger="fwm_gym"):
        p = pred.predict([_request()])[0]
    assert p.fallback is None and "circuit_open" not in p.stats
    assert any("answers again" in r.getMessage() for r in caplog.records)
    assert pred.predict([_request()])[0].fallback is None


def test_a_refused_connection_opens_the_breaker_at_once_and_raise_mode_says_so():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/v1"
    pred = predictor(url, step_deadline_s=2.0)
    t = time.perf_counter()
    preds = [pred.predict([_request()])[0] for _ in range(100)]
    assert time.perf_counter() - t < 3.0
    assert all(p.fallback == "constant_velocity" for p in preds) and pred.backend.breaker_opened == 1
    strict = predictor(url, on_backend_error="raise")
    for _ in range(2):
        with pytest.raises(BackendError, match="failed"):
            strict.predict([_request()])
    with pytest.raises(CircuitOpenError, match="circuit breaker is open"):
        strict.predict([_request()])


# -- size -----------------------------------------------------------------------------------------


def huge(h, body):
    h.answer(completion("x" * 5_000_000))


def huge_unannounced(h, body):
    h.send_response(200)
    h.send_header("Connection", "close")
    h.end_headers()
    for _ in range(80):
        h.wfile.write(b"[" * 65536)
    h.close_connection = True


def deep(h, body):
    h.answer(b"[" * 200_000 + b"]" * 200_000)


@pytest.mark.parametrize("behaviour", [huge, huge_unannounced], ids=["announced", "unannounced"])
def test_an_oversized_answer_is_not_read_and_falls_back(serve, behaviour):
    server = serve(behaviour)
    pred = predictor(server.url, max_resamples=0, retries=0)
    t = time.perf_counter()
    p = pred.predict([_request()])[0]
    assert time.perf_counter() - t < 2.0
    assert p.fallback == "constant_velocity" and p.stats["backend_errors"] == 1 and p.stats["answers"] == []
    assert "over max_response_bytes=1000000" in p.stats["problems"][0]
    assert sum(map(len, p.stats["problems"])) < 2000


def test_a_long_answer_is_cut_in_info_and_problems(serve):
    server = serve(lambda h, body: h.answer(completion(" cart x=" + "9" * 500_000)))
    p = predictor(server.url, max_resamples=1).predict([_request()])[0]
    assert p.fallback == "constant_velocity"
    assert all(len(a) <= MAX_ANSWER_CHARS for a in p.stats["answers"]) and len(p.stats["answers"]) == 2
    assert all(len(m) < 400 for m in p.stats["problems"])


def test_a_deeply_nested_answer_is_not_json_not_a_recursion_error(serve):
    server = serve(deep)
    with pytest.raises(BackendError, match="not JSON"):
        backend(server.url, retries=0).complete(0, "t=0: ", SamplingConfig())


# -- malformed usage ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "usage",
    [
        '{"completion_tokens": NaN}',
        '{"completion_tokens": Infinity, "prompt_tokens": -Infinity}',
        '{"completion_tokens": "abc"}',
        '{"completion_tokens": [1, 2]}',
        '{"completion_tokens": -3}',
        '{"prompt_tokens": 1e400}',
        '{"completion_tokens": 2.5}',
        '{"completion_tokens": true}',
        '{"completion_tokens": {"n": 1}}',
        '{"prompt_tokens": 100000000000000000000000000000}',
        "[1, 2]",
        '"lots"',
        "7",
    ],
)
def test_a_malformed_usage_is_counted_never_a_crash(serve, usage, caplog):
    server = serve(lambda h, body: h.answer(completion(copy_last_line(body["prompt"], body), usage)))
    with caplog.at_level(logging.WARNING, logger="fwm_gym"):
        p = predictor(server.url, on_backend_error="raise").predict([_request()])[0]
    assert p.fallback is None  # the answer itself was fine
    assert p.stats["malformed_usage"] == 1 and p.stats["tokens_generated"] >= 0 and p.stats["tokens_prefilled"] >= 0
    assert "malformed usage" in caplog.text


def test_a_sound_usage_is_read(serve):
    server = serve(lambda h, body: h.answer(completion(copy_last_line(body["prompt"], body), '{"completion_tokens": 12, "prompt_tokens": 3.0}')))
    p = predictor(server.url).predict([_request()])[0]
    assert p.stats["tokens_generated"] == 12 and p.stats["tokens_prefilled"] == 3 and "malformed_usage" not in p.stats


# -- sampling defaults (item 7) -------------------------------------------------------------------


def test_sampling_defaults_are_the_modes_whichever_the_backend(serve):
    server = serve(ok)
    for mode in ("smooth-velocity", "velocity", "acceleration", "state"):
        assert (
            LLMPredictor(SPEC, backend(server.url), decoding="free", mode=mode).sampling == SamplingConfig(temperature=0.0) == default_sampling(mode)
        )
    assert LLMPredictor(SPEC, backend(server.url), decoding="free", mode="absolute").sampling == SamplingConfig(0.7, 0.9)
    given = LLMPredictor(SPEC, backend(server.url), decoding="free", sampling={"max_new_tokens": 24})
    assert given.sampling == SamplingConfig(temperature=0.0, max_new_tokens=24)  # a dict changes the mode's defaults
    assert LLMPredictor(SPEC, backend(server.url), decoding="free", sampling={"temperature": 0.7}).sampling.temperature == 0.7
    with pytest.raises(ValueError, match="Unknown sampling fields"):
        LLMPredictor(SPEC, backend(server.url), decoding="free", sampling={"temp": 1})

    bodies = []

    def record(h, body):
        bodies.append(body)
        ok(h, body)

    server.behaviour = record
    LLMPredictor(SPEC, backend(server.url), decoding="free").predict([_request()])
    assert bodies[-1]["temperature"] == 0.0  # what the HTTP backend sends by default: greedy


def test_make_predictor_gives_the_modes_sampling_default(serve):
    from fwm_gym.predict import make_predictor

    server = serve(ok)
    assert make_predictor("http", SPEC, base_url=server.url).sampling.temperature == 0.0


# -- specs: every mutation a ValueError with a path, or a spec that round-trips ------------------

_SHIPPED = {p.stem: json.loads(p.read_text()) for p in sorted((Path(fwm_gym.__file__).parent / "specs").glob("*.json"))}
_PATH = re.compile(r"^(\$|[A-Za-z_]\w*(\[\d+\])*(\.[A-Za-z_]\w*(\[\d+\])*)*): ")


def _nested(n, leaf):
    for _ in range(n):
        leaf = [leaf]
    return leaf


def _nots(n):
    p = {"kind": "pole_angle", "params": {"cart": "cart", "pole": "pole", "max_abs_angle": 0.5}}
    for _ in range(n):
        p = {"kind": "not", "params": {"predicate": p}}
    return p


_VALUES = [
    *(math.nan, math.inf, -math.inf, -1, 0, 1, 2, -5, 10**9, 10**400, 1e308, -1e-300, 0.5, 3.5, 12.0, 1.7, True, False, None),
    *("", "abc", "{b}", "{t}", "{a}", "{t:>999999999}", "{t[0]}", "{", "a\nb", "A B", "x" * 70, "cart", "pole", "é", "_ok", "Cart"),
    *([], {}, [1, 2], [0, 0, 0], [300, 0, 0], [[1, 2, 3]] * 3, ["x", "y"], ["y"], ["z"], {"kind": "nope"}, {"kind": "not", "params": {}}),
]


def _value(rng):
    pick = rng.randrange(len(_VALUES) + 2)
    if pick == len(_VALUES):
        return _nested(rng.choice([5, 40, 5000]), 1)
    if pick == len(_VALUES) + 1:
        return _nots(rng.choice([3, 12, 200]))
    return copy.deepcopy(_VALUES[pick])


def _nodes(v, path=()):
    yield path, v
    if len(path) < 12 and isinstance(v, dict):
        for k, x in v.items():
            yield from _nodes(x, (*path, k))
    elif len(path) < 12 and isinstance(v, list):
        for i, x in enumerate(v):
            yield from _nodes(x, (*path, i))


def _mutate(spec, rng):
    data = copy.deepcopy(spec)
    for _ in range(rng.choice([1, 1, 1, 2, 3])):
        path, _ = rng.choice(list(_nodes(data)))
        op = rng.random()
        if not path:
            if op < 0.1:
                return rng.choice([[], None, 3, "x", [data]])
            data[rng.choice(["extra", "reward_per_step", "history", "max_episode_steps", "frame_size"])] = _value(rng)
            continue
        parent = data
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        if op < 0.6:
            parent[key] = _value(rng)
        elif op < 0.75 and isinstance(parent, dict):
            del parent[key]
        elif op < 0.85 and isinstance(parent, list):
            parent.append(parent[key])
        elif op < 0.95:
            parent[key] = [parent[key]]
        elif isinstance(parent, dict):
            parent[f"zz_{rng.randrange(9)}"] = _value(rng)
    return data


def test_spec_mutations_raise_a_valueerror_with_a_path_or_round_trip():
    rng = random.Random(31)
    names = sorted(_SHIPPED)
    accepted = refused = 0
    t = time.perf_counter()
    for i in range(2400):
        data = _mutate(_SHIPPED[names[i % len(names)]], rng)
        try:
            spec = load_spec(data) if isinstance(data, dict) else WorldSpec.from_dict(data)
        except ValueError as exc:  # anything else fails the test as it is
            assert _PATH.match(str(exc)), f"no JSON path in {str(exc)[:200]!r}"
            refused += 1
            continue
        text = spec.to_json()
        again = WorldSpec.from_json(text)
        assert again == spec and again.to_json() == text
        accepted += 1
    assert accepted > 100 and refused > 1000  # both sides were exercised
    assert time.perf_counter() - t < 30


@pytest.mark.parametrize(
    "text, path",
    [
        ("[]", r"\$: expected a JSON object"),
        ("null", r"\$: expected a JSON object"),
        ("3", r"\$: expected a JSON object"),
        ("[" * 5000 + "]" * 5000, r"\$: expected a JSON object|\$: nested deeper"),
        ('{"a": ' * 5000 + "1" + "}" * 5000, r"\$: nested deeper|a: Unknown"),
        ("{nope", r"\$: not a JSON document"),
        ("1" * 5000, r"\$: not a JSON document"),
    ],
)
def test_a_spec_file_that_is_not_a_spec_object_is_a_valueerror(tmp_path, text, path):
    file = tmp_path / "w.json"
    file.write_text(text)
    with pytest.raises(ValueError, match=path):
        load_spec(str(file))
