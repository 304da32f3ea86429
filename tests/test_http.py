"""The OpenAI-compatible backend against a real local server (fwm_gym.testing.CompletionServer)."""

import socket
import time

import gymnasium as gym
import numpy as np
import pytest

import fwm_gym  # noqa: F401
from fwm_gym.predict import BackendError, PredictionRequest, make_predictor
from fwm_gym.predict.llm.backend import SamplingConfig
from fwm_gym.predict.llm.http_backend import HTTPBackend
from fwm_gym.testing import CompletionServer, embedded_answerer
from fwm_gym.world.spec import load_spec

SPEC = load_spec("cartpole_pymunk")


def _request(slot=0):
    history = np.array([[[70.0 + t, 67.8], [70.5 + t, 50.0]] for t in range(3)])
    return PredictionRequest.for_world(SPEC, history, [1, 1, 0], slot=slot)


def _predictor(url, **kwargs):
    kwargs.setdefault("backoff_s", 0.01)
    return make_predictor("http", SPEC, base_url=url, **kwargs)


def test_unreachable_server_is_a_clear_error_naming_the_url():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}/v1"
    with pytest.raises(ConnectionError, match=f"127.0.0.1:{port}"):
        HTTPBackend(url, timeout_s=1.0)
    with pytest.raises(ValueError, match="base_url"):
        make_predictor("http", SPEC)


def test_a_server_without_a_models_listing_falls_back_to_openai_defaults(caplog):
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    class NoModels(BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), NoModels)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        with caplog.at_level("WARNING", logger="fwm_gym"):
            backend = HTTPBackend(f"http://127.0.0.1:{httpd.server_address[1]}/v1", timeout_s=2.0)
        assert (backend.server, backend.model) == ("openai", "default")
        assert "GET /models" in caplog.text
        backend.close()
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_imagined_rollout_through_the_server(monkeypatch):
    monkeypatch.setenv("FWM_TEST_KEY", "sk-secret-123")
    with CompletionServer() as server:
        env = gym.make("FWM-CartPole-v0", predictor="http", predictor_kwargs={"base_url": server.url, "api_key_env": "FWM_TEST_KEY"})
        env.reset(seed=0)
        for a in (0, 1, 1):
            _, _, _, _, info = env.step(a)
            assert info["prediction"]["fallback"] is None
        body = server.requests[-1]
        assert body["stop"] == ["\n"] and not body["prompt"].endswith(" ") and "seed" in body
        assert server.headers[-1]["Authorization"] == "Bearer sk-secret-123"
        assert env.spec.nondeterministic  # remote sampling cannot be seeded from here
        assert not gym.make("FWM-CartPole-v0", predictor="constant-velocity").spec.nondeterministic
        backend = env.get_wrapper_attr("predictor").backend
        assert "sk-secret" not in repr(backend) and "sk-secret" not in str(vars(backend))


@pytest.mark.parametrize("fault", ["http500", "garbage", "drop", "slow", "bad_shape"])
def test_a_failed_request_is_retried(fault):
    with CompletionServer(faults=[fault], slow_s=1.0) as server:
        predictor = _predictor(server.url, timeout_s=0.4, retries=2)
        pred = predictor.predict([_request()])[0]
        assert pred.fallback is None
        assert len(server.requests) == 2  # the fault, then the retry


def test_retries_are_bounded_and_then_raise_or_fall_back():
    with CompletionServer(faults=["http500"] * 20) as server:
        predictor = _predictor(server.url, retries=1)
        with pytest.raises(BackendError, match="failed 2 times; last: HTTP 500"):
            predictor.predict([_request()])
        predictor = _predictor(server.url, retries=1, on_backend_error="fallback", max_resamples=1)
        pred = predictor.predict([_request()])[0]
        assert pred.fallback == "constant_velocity" and pred.stats["backend_errors"] == 2


def test_no_call_hangs_past_its_timeout():
    with CompletionServer(faults=["slow"] * 10, slow_s=3.0) as server:
        backend = HTTPBackend(server.url, timeout_s=0.2, retries=1, backoff_s=0.05)
        t = time.perf_counter()
        with pytest.raises(BackendError, match="failed 2 times"):
            backend.complete(0, "t=0: ", SamplingConfig())
        assert time.perf_counter() - t < 0.2 * 2 + 0.05 + 1.0


def test_wrong_number_count_is_resampled_and_counted():
    with CompletionServer(faults=["wrong_count"]) as server:
        pred = _predictor(server.url).predict([_request()])[0]
        assert pred.fallback == "resample" and pred.stats["attempts"] == 2
        assert "Expected field" in "".join(pred.stats.get("problems", [])) or len(pred.stats["answers"]) == 2


def test_batched_envs_are_sent_concurrently():
    with CompletionServer(faults=["slow"] * 8, slow_s=0.3) as server:
        predictor = _predictor(server.url, max_concurrency=8)
        t = time.perf_counter()
        preds = predictor.predict([_request(slot=i) for i in range(8)])
        elapsed = time.perf_counter() - t
        assert all(p.fallback is None for p in preds) and len(server.requests) == 8
        assert elapsed < 8 * 0.3  # not one after another


@pytest.mark.slow
def test_server_backed_by_the_embedded_model():
    with CompletionServer(embedded_answerer()) as server:
        env = gym.make(
            "FWM-CartPole-v0", predictor="http", predictor_kwargs={"base_url": server.url, "sampling": {"temperature": 0.0, "max_new_tokens": 24}}
        )
        env.reset(seed=0)
        _, _, _, _, info = env.step(1)
        assert info["prediction"]["fallback"] is None, info["predictor"]


# -- connections, backoff, Retry-After -------------------------------------------------------


def test_one_keep_alive_connection_is_reused_across_steps():
    with CompletionServer() as server:
        predictor = _predictor(server.url)
        for _ in range(5):
            assert predictor.predict([_request()])[0].fallback is None
        assert len(server.peers) == 5 and len(set(server.peers)) == 1  # one client port: one TCP connection
        assert predictor.backend._pool.opened == 1  # the /models check's connection, kept


def test_backoff_is_jittered_exponential_and_capped():
    import random

    from fwm_gym.predict.llm.http_backend import backoff_delay, retry_after_s

    rng = random.Random(0)
    delays = [backoff_delay(a, 0.25, 1.0, rng) for a in (1, 2, 3, 4, 5)]
    for a, d in zip((1, 2, 3, 4, 5), delays):
        base = min(1.0, 0.25 * 2 ** (a - 1))
        assert 0.5 * base <= d < 1.5 * base
    assert len({round(backoff_delay(1, 1.0, 8.0, rng), 6) for _ in range(5)}) == 5  # not in lock step
    assert retry_after_s("2") == 2.0 and retry_after_s("0.5") == 0.5 and retry_after_s(None) is None and retry_after_s("soon") is None
    from email.utils import formatdate

    assert 8.0 < retry_after_s(formatdate(time.time() + 10, usegmt=True)) <= 10.0  # an HTTP date


def test_a_429_waits_as_long_as_retry_after_says():
    with CompletionServer(faults=["rate_limited"], retry_after="1") as server:
        predictor = _predictor(server.url, backoff_s=0.01, retries=2)
        t = time.perf_counter()
        assert predictor.predict([_request()])[0].fallback is None
        assert time.perf_counter() - t >= 1.0 and len(server.requests) == 2
    with CompletionServer(faults=["rate_limited"], retry_after="30") as server:
        predictor = _predictor(server.url, backoff_s=0.01, max_retry_after_s=0.3)
        t = time.perf_counter()
        assert predictor.predict([_request()])[0].fallback is None
        assert time.perf_counter() - t < 5.0  # capped by max_retry_after_s


# -- the servers' own constrained decoding, prompt caching ----------------------------------


def _rollout(url, steps=3, **kwargs):
    env = gym.make("FWM-CartPole-v0", predictor="http", predictor_kwargs={"base_url": url, "backoff_s": 0.01, **kwargs})
    env.reset(seed=0)
    infos = [env.step(a)[4] for a in (0, 1, 1)[:steps]]
    return env, infos


def test_llama_cpp_server_gets_the_grammar_and_cache_prompt():
    with CompletionServer(owned_by="llamacpp") as server:
        env, infos = _rollout(server.url, mode="absolute")
        backend = env.get_wrapper_attr("predictor").backend
        assert backend.server == "llama.cpp" and backend.supports_constrained and backend.model == "test-model"
        assert env.get_wrapper_attr("predictor").decoding == "constrained"
        assert all(i["prediction"]["fallback"] is None for i in infos)
        for body in server.requests:
            assert body["cache_prompt"] is True and body["grammar"].startswith('root ::= " cart x="')
            assert not body["prompt"].endswith(" ")  # the open line's space is in the grammar
        # the server cut its answer to what the grammar allows: no ", action=" tail came back
        assert all(a.endswith(tuple("0123456789")) for i in infos for a in i["predictor"]["answers"])


def test_vllm_gets_a_structured_outputs_regex_and_identical_prompt_prefixes():
    import re

    with CompletionServer(owned_by="vllm") as server:
        env, infos = _rollout(server.url, mode="absolute")
        assert env.get_wrapper_attr("predictor").backend.server == "vllm"
        assert all(i["prediction"]["fallback"] is None for i in infos)
        for body in server.requests:
            rx = body["structured_outputs"]["regex"]
            assert body["guided_regex"] == rx and "cache_prompt" not in body
            assert re.fullmatch(rx, " cart x=75.5, pole x=-0.5 y=57.3")
        # prefix caching: each step's prompt starts with the previous one's history lines
        prompts = [b["prompt"] for b in server.requests]
        for before, after in zip(prompts, prompts[1:]):
            assert after.startswith(before.rsplit("\n", 1)[0] + "\n")


def test_a_plain_server_gets_only_openai_fields():
    with CompletionServer() as server:
        env, infos = _rollout(server.url, steps=1)
        assert env.get_wrapper_attr("predictor").decoding == "free"
        assert not {"grammar", "cache_prompt", "structured_outputs", "guided_regex"} & set(server.requests[-1])


def test_a_server_that_refuses_the_constraint_is_parsed_instead(caplog):
    import logging

    with CompletionServer(owned_by="llamacpp", refuse_constraints=True) as server, caplog.at_level(logging.WARNING, logger="fwm_gym"):
        env, infos = _rollout(server.url)
        assert all(i["prediction"]["fallback"] is None for i in infos)
        assert "grammar" in server.requests[0] and "grammar" not in server.requests[-1]
        assert sum("refused the constraint" in r.getMessage() for r in caplog.records) == 1
        assert "cache_prompt" not in server.requests[-1]


# -- chat completions ------------------------------------------------------------------------


@pytest.mark.parametrize("owned_by", ["test", "llamacpp"])
def test_a_chat_only_server_is_asked_through_chat_completions(owned_by, caplog):
    import logging

    from fwm_gym.predict.llm.http_backend import CHAT_SYSTEM_PROMPT

    with CompletionServer(chat_only=True, owned_by=owned_by) as server, caplog.at_level(logging.WARNING, logger="fwm_gym"):
        env, infos = _rollout(server.url)
        assert all(i["prediction"]["fallback"] is None for i in infos)
        assert env.get_wrapper_attr("predictor").backend.api == "chat"
        assert server.paths[0].endswith("/v1/completions") and all(p.endswith("/v1/chat/completions") for p in server.paths[1:])
        messages = server.requests[-1]["messages"]
        assert messages[0] == {"role": "system", "content": CHAT_SYSTEM_PROMPT}
        assert messages[1]["role"] == "user" and messages[1]["content"].rsplit("\n", 1)[-1].startswith("t=")
        assert sum("using chat completions" in r.getMessage() for r in caplog.records) == 1


def test_a_chat_reply_that_repeats_the_label_is_trimmed():
    def echo(prompt, body):
        return prompt.rsplit("\n", 1)[-1] + copy_last_line(prompt, body)

    from fwm_gym.testing import copy_last_line

    with CompletionServer(echo) as server:
        env, infos = _rollout(server.url, api="chat")
        assert all(i["prediction"]["fallback"] is None for i in infos)
        assert all(not a.lstrip().startswith("t=") for i in infos for a in i["predictor"]["answers"])
