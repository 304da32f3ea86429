"""Imagined steps per second of FWM-CartPole-v0 through an OpenAI-compatible server.

Rows (same reset frames and actions, greedy, 12 measured steps by default):

* plain: completion, parsed, no ``cache_prompt`` (the server may re-read the whole prompt);
* cached + constrained: ``cache_prompt: true`` and the server's own constrained decoding
  (llama.cpp's GBNF ``grammar``; vLLM's ``structured_outputs`` regex);
* chat: the chat-completions path, cached and constrained where the server allows it.

The server is ``--base-url`` if given; otherwise one is started on the embedded GGUF: llama.cpp's
``llama-server`` if it is on PATH, else ``python -m llama_cpp.server`` if llama-cpp-python is
installed with its server extra. With none of them the benchmark says so and exits 0 (it is
optional: llama-cpp-python takes minutes to build; see fwm_gym/predict/llm/llamacpp_backend.py).

Usage: ``python benchmarks/bench_server.py [--steps 12] [--base-url URL] [--server auto]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.request

import gymnasium as gym
import numpy as np

import fwm_gym  # noqa: F401
from fwm_gym.predict.llm.embedded import embedded_gguf


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server() -> tuple[subprocess.Popen | None, str | None, str, str]:
    """``(process, base_url, server kind, why not)``: a server on the embedded GGUF, if any is installed."""
    port = _free_port()
    if shutil.which("llama-server"):
        gguf = str(embedded_gguf())
        cmd = ["llama-server", "-m", gguf, "--port", str(port), "-c", "4096", "--host", "127.0.0.1"]
        kind = "llama.cpp"
    elif importlib.util.find_spec("llama_cpp") is not None and importlib.util.find_spec("llama_cpp.server") is not None:
        gguf = str(embedded_gguf())
        cmd = [sys.executable, "-m", "llama_cpp.server", "--model", gguf, "--port", str(port), "--n_ctx", "4096", "--host", "127.0.0.1"]
        kind = "llama.cpp"  # llama-cpp-python's server takes the grammar field too
    else:
        return (
            None,
            None,
            "",
            (
                "SKIP: no OpenAI-compatible server is installed: put llama.cpp's llama-server on PATH, "
                "or pip install 'llama-cpp-python[server]' (build flags: fwm_gym/predict/llm/llamacpp_backend.py), "
                "or pass --base-url of a running server"
            ),
        )
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/v1"
    deadline = time.time() + 180
    while time.time() < deadline:
        if proc.poll() is not None:
            return None, None, "", f"SKIP: the server exited at start ({' '.join(cmd)}; exit {proc.returncode})"
        try:
            with urllib.request.urlopen(url + "/models", timeout=2) as resp:
                json.loads(resp.read())
            return proc, url, kind, ""
        except OSError:
            time.sleep(1.0)
    proc.kill()
    return None, None, "", "SKIP: the server did not answer /models within 180 s"


def _row(name: str, url: str, steps: int, **kwargs) -> None:
    env = gym.make("FWM-CartPole-v0", predictor="http", predictor_kwargs={"base_url": url, "sampling": {"temperature": 0.0}, **kwargs})
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.step(int(rng.integers(2)))  # the first request fills the server's cache
    times, fallbacks, tokens = [], 0, []
    for _ in range(steps):
        t = time.perf_counter()
        info = env.step(int(rng.integers(2)))[4]
        times.append(time.perf_counter() - t)
        fallbacks += info["prediction"]["fallback"] == "constant_velocity"
        tokens.append(info["predictor"].get("tokens_prefilled", 0))
    backend = env.get_wrapper_attr("predictor").backend
    print(
        f"| {name} | {backend.server} / {backend.api} | {np.mean(times):.3f} | {1 / np.mean(times):.2f} | {np.median(tokens):.0f} "
        f"| {fallbacks} | {backend.constrain} | {backend.cache_prompt} |",
        flush=True,
    )
    env.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--base-url", default=None, help="a running OpenAI-compatible server (default: start one on the embedded GGUF)")
    parser.add_argument("--server", default="auto", help="auto, llama.cpp, vllm or openai")
    args = parser.parse_args(argv)
    proc, url, kind = None, args.base_url, args.server
    if url is None:
        proc, url, started, why = _start_server()
        if url is None:
            print(why)
            return 0
        kind = started if args.server == "auto" else args.server
    try:
        print(f"server {url} ({kind}), {args.steps} steps, FWM-CartPole-v0, greedy")
        print("| path | server / api | s/step | steps/s | prompt tokens the server reports | fallbacks | constrained | cache_prompt |")
        print("|---|---|---|---|---|---|---|---|")
        _row("plain (parsed, no cache_prompt)", url, args.steps, server=kind, constrain=False, cache_prompt=False, api="completions")
        _row("cache_prompt + constrained", url, args.steps, server=kind, api="completions")
        _row("chat, cache_prompt + constrained", url, args.steps, server=kind, api="chat")
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
