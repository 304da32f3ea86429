"""Imagined steps per second of FWM-CartPole-v0: the fast LLM path against plain ``generate``.

Both run in this process on the same model, the same reset frames and the same action sequence;
the ratio is the headline. Usage: ``python benchmarks/bench_step.py [--steps 12]``.

* baseline: ``decoding="free"`` — ``model.generate`` on the whole prompt every step, greedy,
  then the answer is parsed (the paper's way of asking an LLM);
* constrained: ``decoding="constrained", speculate=False`` — numbers only, restricted head,
  per-slot prefix KV cache, one forward pass per digit;
* fast (the default): the same, plus verifying the last line's numbers as a draft in one pass.
"""

from __future__ import annotations

import argparse
import platform
import resource
import time

import gymnasium as gym
import numpy as np
import torch

import fwm_gym  # noqa: F401


def run(m: int, steps: int, **predictor_kwargs) -> dict:
    env = gym.make("FWM-CartPole-v0", history=m, info_latency=True, predictor_kwargs={"sampling": {"temperature": 0.0, "max_new_tokens": 24}, **predictor_kwargs})
    env.reset(seed=0)
    env.step(0)  # warm-up step (first-call overheads)
    tokens, latency, passes = [], [], []
    t = time.perf_counter()
    for i in range(steps):
        _, _, _, _, info = env.step(i % 2)
        tokens.append(info["predictor"]["tokens_generated"])
        latency.append(info["predictor"]["latency_s"])
        passes.append(info["predictor"].get("forward_passes", float("nan")))  # generate: not counted
    wall = time.perf_counter() - t
    return {
        "steps_per_s": steps / wall,
        "tokens_per_step": float(np.mean(tokens)),
        "passes_per_step": float(np.mean(passes)),
        "predictor_s": float(np.mean(latency)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=12)
    args = parser.parse_args()
    t = time.perf_counter()
    env = gym.make("FWM-CartPole-v0")
    env.reset(seed=0)
    cold = time.perf_counter() - t
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}")
    print(f"cold start (gym.make + first reset, weights cache warm): {cold:.1f} s")
    print(f"{'m':>2} {'path':<12} {'steps/s':>8} {'tokens/step':>12} {'passes/step':>12} {'predictor s/step':>17}")
    for m in (4, 8):
        base = run(m, args.steps, decoding="free")
        constrained = run(m, args.steps, decoding="constrained", speculate=False)
        fast = run(m, args.steps, decoding="constrained")
        for name, r in (("generate", base), ("constrained", constrained), ("fast", fast)):
            print(
                f"{m:>2} {name:<12} {r['steps_per_s']:8.2f} {r['tokens_per_step']:12.1f} "
                f"{r['passes_per_step']:12.1f} {r['predictor_s']:17.3f}"
            )
        print(
            f"m={m}: fast / generate = {fast['steps_per_s'] / base['steps_per_s']:.1f}x, "
            f"constrained / generate = {constrained['steps_per_s'] / base['steps_per_s']:.1f}x"
        )
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
