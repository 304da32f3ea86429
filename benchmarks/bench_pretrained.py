"""Speed of the pretrained dynamics model, beside the kinematic predictors, in one run.

python benchmarks/bench_pretrained.py                      # shipped weights, 2 threads
python benchmarks/bench_pretrained.py --weights runs/pt/dynamics.pt --envs 1,16,256 --threads 2

Two figures per predictor and batch size B:
* ``predict``: one batched :meth:`~fwm_gym.predict.Predictor.predict` call for B cart-pole
  histories of the reset length (m = 4) and of the longest the model reads (its context), timed
  alone: the model's own cost;
* ``env``: imagined env-steps per second of ``FWM-CartPole-v0`` with ``observation="latent"``
  (B = 1: one env; B > 1: :func:`fwm_gym.gym.vector.make_vec_env`, one predict call per step for all
  B envs): the whole step, frame rebuild, reward and safety included.
The CPU is printed first (its model name and whether it has AMX / AVX512-BF16).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import fwm_gym  # noqa: F401  (registers the ids)
from fwm_gym.experiments.fidelity import cpu_info
from fwm_gym.predict import PredictionRequest, make_predictor
from fwm_gym.world.spec import load_spec


def _requests(n: int, t: int, seed: int) -> list[PredictionRequest]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        hist = np.cumsum(rng.normal(0, 0.5, (t, 2, 2)), 0) + [[72.0, 80.0], [72.0, 60.0]]
        out.append(PredictionRequest(("cart", "pole"), hist, list(rng.integers(0, 2, t)), (96, 144), slot=i, observed=min(t, 4)))
    return out


def time_predict(name: str, weights: str | None, batch: int, t: int, repeats: int) -> float:
    """Seconds per batched predict call."""
    spec = load_spec("cartpole_pymunk")
    p = make_predictor(name, spec, **({"weights": weights} if weights and name == "pretrained" else {}))
    reqs = _requests(batch, t, 0)
    p.predict(reqs)  # warm-up
    tic = time.perf_counter()
    for _ in range(repeats):
        p.predict(reqs)
    return (time.perf_counter() - tic) / repeats


def time_env(name: str, weights: str | None, n_envs: int, steps: int) -> float:
    """Imagined env-steps per second (latent observation)."""
    kwargs = {"weights": weights} if weights and name == "pretrained" else {}
    if n_envs == 1:
        env = gym.make("FWM-CartPole-v0", predictor=name, predictor_kwargs=kwargs, observation="latent")
        env.reset(seed=0)
        tic = time.perf_counter()
        for i in range(steps):
            _, _, term, trunc, _ = env.step(i % 2)
            if term or trunc:
                env.reset()
        rate = steps / (time.perf_counter() - tic)
        env.close()
        return rate
    from fwm_gym.gym.vector import make_vec_env

    venv = make_vec_env("FWM-CartPole-v0", n_envs=n_envs, seed=0, predictor=name, predictor_kwargs=kwargs, env_kwargs={"observation": "latent"})
    venv.reset()
    actions = np.arange(n_envs) % 2
    venv.step(actions)
    tic = time.perf_counter()
    for _ in range(steps):
        venv.step(actions)
    rate = steps * n_envs / (time.perf_counter() - tic)
    venv.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=None, help="a fwm-gym pretrain file (default: the shipped weights)")
    p.add_argument("--predictors", default="pretrained,constant-velocity,linear-fit")
    p.add_argument("--envs", default="1,16,256", help="batch sizes")
    p.add_argument("--steps", type=int, default=30, help="env steps timed per batch size")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    name, amx = cpu_info()
    cpuinfo = Path("/proc/cpuinfo")
    flags = cpuinfo.read_text() if cpuinfo.exists() else ""
    print(f"CPU: {name} (amx_bf16: {'yes' if amx else 'no'}, avx512_bf16: {'yes' if 'avx512_bf16' in flags else 'no'}); torch threads {args.threads}")
    context = 32
    print("| predictor | B | predict, m=4 (ms) | predict, context (ms) | env-steps/s |")
    print("|---|---|---|---|---|")
    for pred in args.predictors.split(","):
        for b in (int(x) for x in args.envs.split(",")):
            reps = max(3, 60 // max(1, b // 16))
            short = time_predict(pred, args.weights, b, 4, reps)
            long = time_predict(pred, args.weights, b, context, reps)
            rate = time_env(pred, args.weights, b, args.steps if b > 1 else 10 * args.steps)
            print(f"| {pred} | {b} | {short * 1e3:.2f} | {long * 1e3:.2f} | {rate:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
