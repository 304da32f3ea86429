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
from fwm_gym.spec import load_spec
from fwm_gym.testing import CompletionServer, embedded_answerer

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
