"""Imagined steps per second of FWM-CartPole-v0: the fast LLM path against plain ``generate``.

Both run in this process on the same model, the same reset frames and the same action sequence;
the ratio is the headline. Usage: ``python benchmarks/bench_step.py [--steps 12] [--envs 16] [--dtype auto]``;
``--compare-dtypes`` times only the fast path in bf16 against fp32; ``--modes`` the fast path in
each prompt mode (with how far objects move per step) and 8 samples a step; ``--int8`` dynamic
int8 against fp32 (number logits and forward-pass time); ``--floor`` the model's linear layers
alone at the step's shapes (the arithmetic floor) beside the fast path; ``--adapter PATH``
the fast path with a LoRA adapter (``fwm-gym finetune``) against the same path zero-shot.

* baseline: ``decoding="free"`` — ``model.generate`` on the whole prompt every step, greedy,
  then the answer is parsed (the paper's way of asking an LLM);
* constrained: ``decoding="constrained", speculate=False`` — numbers only, restricted head,
  per-slot prefix KV cache, one forward pass per digit;
* fast (the default): the same, plus verifying a draft of the numbers (the constant-velocity
  guess) in the same pass;
* llama.cpp (when ``llama-cpp-python`` is installed): the GGUF itself, grammar-constrained,
  one context per env;
* 16 envs: ``FoundationWorldVecEnv`` (one batched forward pass for all envs per step) against
  the same 16 envs sharing the predictor but stepped one by one (``DummyVecEnv``), on the same
  seeds and actions; aggregate env-steps/s.
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import resource
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import torch

import fwm_gym  # noqa: F401
from fwm_gym.predict.llm.embedded import native_bf16, resolve_dtype


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def cpu_flags() -> str:
    """The CPU's vector and matrix extensions that decide the fast path (AVX2, AVX512*, AMX*)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next(line.split(":", 1)[1].split() for line in f if line.startswith("flags"))
    except (OSError, StopIteration):
        return "unknown"
    return " ".join(sorted({x for x in flags if x.startswith(("avx", "amx", "fma"))})) or "none of AVX/AMX"


def peak_mib() -> float:
    """This process's peak resident memory. (``VmHWM``, not ``ru_maxrss``: a child started from
    this process would inherit that high-water mark across fork + exec.)"""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024
    except (OSError, StopIteration):  # not Linux
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1024 * 1024 if sys.platform == "darwin" else 1024)


DTYPE = "auto"  # --dtype


def run(m: int, steps: int, predictor: str = "llm", **predictor_kwargs) -> dict:
    kwargs = {"sampling": {"temperature": 0.0, "max_new_tokens": 24}, **({"dtype": DTYPE} if predictor == "llm" else {}), **predictor_kwargs}
    env = gym.make("FWM-CartPole-v0", history=m, info_latency=True, predictor=predictor, predictor_kwargs=kwargs)
    env.reset(seed=0)
    env.step(0)  # warm-up step (first-call overheads)
    tokens, fed, latency, passes, moved = [], [], [], [], []
    last = None
    t = time.perf_counter()
    for i in range(steps):
        _, _, _, _, info = env.step(i % 2)
        tokens.append(info["predictor"]["tokens_generated"])
        fed.append(info["predictor"]["tokens_generated"] + info["predictor"].get("tokens_prefilled", 0))
        latency.append(info["predictor"]["latency_s"])
        passes.append(info["predictor"].get("forward_passes", float("nan")))  # generate: not counted
        z = np.array(list(info["latent"].values()))
        if last is not None:
            moved.append(float(np.abs(z - last).max()))
        last = z
    wall = time.perf_counter() - t
    return {
        "moved_px": float(np.mean(moved)) if moved else 0.0,
        "step_s_p50": float(np.median(latency)),
        "steps_per_s": steps / wall,
        "tokens_per_step": float(np.mean(tokens)),
        "fed_per_step": float(np.mean(fed)),  # the new prompt row's tokens and the answer's
        "passes_per_step": float(np.mean(passes)),
        "predictor_s": float(np.mean(latency)),
    }


def run_vec(m: int, steps: int, n: int, batched: bool, **predictor_kwargs) -> dict:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from fwm_gym.gym.vector import make_vec_env

    venv = make_vec_env(
        "FWM-CartPole-v0",
        n_envs=n,
        seed=0,
        history=m,
        monitor=False,
        predictor_kwargs={"sampling": {"temperature": 0.0}, "dtype": DTYPE, **predictor_kwargs},
    )
    if not batched:  # the same envs and shared predictor, each env asking for itself
        venv = DummyVecEnv([lambda e=e: e for e in venv.envs])
        venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    venv.step(rng.integers(0, 2, n))  # warm-up step: every env's prompt is prefilled
    answers, passes = [], []
    t = time.perf_counter()
    for _ in range(steps):
        _, _, _, infos = venv.step(rng.integers(0, 2, n))
        answers.append([i["predictor"]["answers"] for i in infos])
        passes.append(max(i["predictor"].get("forward_passes", 0) for i in infos))
    wall = time.perf_counter() - t
    return {"steps_per_s": n * steps / wall, "answers": answers, "passes_per_step": float(np.mean(passes))}


def compare_dtypes(steps: int, n: int, rounds: int = 2) -> None:
    """The fast path (1 env and ``n`` batched envs, m=4) in bf16 and fp32, alternating, so that
    both see the same machine load; the bf16 / fp32 ratio is what ``dtype="auto"`` decides."""
    global DTYPE
    print(f"CPU: {cpu_name()}; native bf16 (AMX / AVX512-BF16): {native_bf16()}; auto picks {resolve_dtype('auto')}")
    timings: dict[str, dict[str, list[float]]] = {"bfloat16": {"1": [], "n": []}, "float32": {"1": [], "n": []}}
    for _ in range(rounds):
        for dtype in timings:
            DTYPE = dtype
            timings[dtype]["1"].append(run(4, steps, decoding="constrained")["steps_per_s"])
            timings[dtype]["n"].append(run_vec(4, steps, n, batched=True)["steps_per_s"])
            print(f"{dtype:>9}: 1 env {timings[dtype]['1'][-1]:6.2f} steps/s, {n} batched {timings[dtype]['n'][-1]:6.2f} env-steps/s", flush=True)
    for key, label in (("1", "1 env"), ("n", f"{n} batched envs")):
        bf, fp = np.median(timings["bfloat16"][key]), np.median(timings["float32"][key])
        print(f"{label}: bf16 {bf:.2f}, fp32 {fp:.2f} (medians); bf16 / fp32 = {bf / fp:.2f}x")


def compare_modes(steps: int, n: int) -> None:
    """The fast path in each prompt mode (m=4, greedy): 1 env and ``n`` batched envs, and how far
    the imagined objects move per step (a copying model in ``absolute`` freezes them, and a
    draft that always matches makes that fast); then the default mode with 8 samples a step."""
    from fwm_gym.predict.llm.modes import DEFAULT_MODE, MODES

    print(f"CPU: {cpu_name()}; native bf16 (AMX / AVX512-BF16): {native_bf16()}; dtype {resolve_dtype(DTYPE)}")
    print(f"{'mode':<16} {'1 env steps/s':>13} {'p50 s/step':>10} {'passes/step':>11} {'moved px/step':>13} {n:>3} batched env-steps/s")
    for mode in MODES:
        one = run(4, steps, decoding="constrained", mode=mode)
        many = run_vec(4, steps, n, batched=True, mode=mode)
        print(
            f"{mode:<16} {one['steps_per_s']:13.2f} {one['step_s_p50']:10.3f} {one['passes_per_step']:11.1f} {one['moved_px']:13.3f} {many['steps_per_s']:23.1f}"
        )
    sampled = run_vec(4, steps, n, batched=True, mode=DEFAULT_MODE, samples=8, sampling={"temperature": 0.7, "top_p": 0.9})
    print(f"{DEFAULT_MODE}, 8 samples a step (temperature 0.7): {n} batched {sampled['steps_per_s']:.1f} env-steps/s")


def compare_adapter(adapter: str, steps: int, n: int, rounds: int = 2) -> None:
    """The fast path (1 env and ``n`` batched envs, m=4, greedy) zero-shot and with the LoRA
    ``adapter``, alternating, so that both see the same machine load; how far the imagined
    objects move per step says whether the draft can still match."""
    print(f"CPU: {cpu_name()}; {torch.get_num_threads()} torch threads; dtype {resolve_dtype(DTYPE)}; adapter {adapter}")
    variants = {"zero-shot": {}, "adapter": {"adapter": adapter}}
    timings: dict[str, dict[str, list[float]]] = {v: {"1": [], "p50": [], "moved": [], "passes": [], "n": []} for v in variants}
    for _ in range(rounds):
        for label, kwargs in variants.items():
            one = run(4, steps, decoding="constrained", **kwargs)
            many = run_vec(4, steps, n, batched=True, **kwargs)
            got = timings[label]
            got["1"].append(one["steps_per_s"])
            got["p50"].append(one["step_s_p50"])
            got["moved"].append(one["moved_px"])
            got["passes"].append(one["passes_per_step"])
            got["n"].append(many["steps_per_s"])
            print(
                f"{label:>9}: 1 env {one['steps_per_s']:6.2f} steps/s (p50 {one['step_s_p50']:.3f} s, {one['passes_per_step']:.1f} passes, "
                f"moved {one['moved_px']:.2f} px/step), {n} batched {many['steps_per_s']:6.2f} env-steps/s",
                flush=True,
            )
    med = {v: {k: float(np.median(x)) for k, x in t.items()} for v, t in timings.items()}
    for key, label in (
        ("1", "1 env steps/s"),
        ("p50", "1 env p50 s/step"),
        ("passes", "1 env forward passes/step"),
        ("moved", "1 env moved px/step"),
        ("n", f"{n} batched env-steps/s"),
    ):
        a, z = med["adapter"][key], med["zero-shot"][key]
        print(f"{label}: adapter {a:.3f}, zero-shot {z:.3f} (medians of {rounds}); adapter / zero-shot = {a / z:.2f}x")


def compare_int8(rounds: int = 2) -> None:
    """Dynamic int8 (``torch.ao.quantization.quantize_dynamic``, fbgemm; per-tensor and
    per-channel weight scales) against fp32, on the embedded model: the number logits on the same
    prompts (how far from fp32's, how often the best digit differs), then the decoder's forward
    pass at the shapes of one env's step (1 row x 20 tokens) and of 16 batched envs' (16 x 20),
    alternating so that both see the same machine load. The candidate for ``dtype="auto"`` on
    CPUs without native bf16 (issue 29)."""
    import copy

    from torch.ao.quantization import per_channel_dynamic_qconfig, quantize_dynamic

    from fwm_gym.predict.llm.model_loading import load_embedded

    print(f"CPU: {cpu_name()}; flags {cpu_flags()}; torch {torch.__version__}, {torch.get_num_threads()} threads")
    model, tok = load_embedded("float32")
    linear = {n for n, m in model.named_modules() if isinstance(m, torch.nn.Linear) and n != "lm_head"}
    variants = {
        "int8 per-tensor": quantize_dynamic(copy.deepcopy(model), linear, dtype=torch.qint8),
        "int8 per-channel": quantize_dynamic(copy.deepcopy(model), {n: per_channel_dynamic_qconfig for n in linear}),
        "int8 attention only": quantize_dynamic(copy.deepcopy(model), {n: per_channel_dynamic_qconfig for n in linear if ".self_attn." in n}),
    }
    lines = [f"t={t}: cart x={75.5 + 0.4 * t:.1f}, pole x={75.1 + 0.3 * t:.1f} y={57.3 - 0.1 * t:.1f}, action={t % 2}" for t in range(8)]
    ids = torch.tensor([tok("\n".join(lines)).input_ids])
    digits = [tok(c, add_special_tokens=False).input_ids[0] for c in "0123456789.-"]
    with torch.inference_mode():
        # The positions whose next token is a number character: where the fast path draws a digit.
        at = [i for i in range(ids.shape[1] - 1) if int(ids[0, i + 1]) in digits]
        ref = model(input_ids=ids).logits[0][at][:, digits]
        for name, q in variants.items():
            got = q(input_ids=ids).logits[0][at][:, digits]
            agree = float((got.argmax(-1) == ref.argmax(-1)).float().mean())
            err = float((got - ref).abs().max())
            print(
                f"{name}: number logits vs fp32 at the {len(at)} number positions: max |diff| {err:.2f} "
                f"(fp32 max |logit| {float(ref.abs().max()):.1f}), the same greedy character at {agree:.0%}"
            )
        for rows in (1, 16):
            x = torch.randint(1000, 2000, (rows, 20))
            times: dict[str, list[float]] = {"fp32": [], **{k: [] for k in variants}}
            for _ in range(rounds):
                for name, m in (("fp32", model), *variants.items()):
                    t = time.perf_counter()
                    m.model(input_ids=x)
                    times[name].append(time.perf_counter() - t)
            base = float(np.median(times["fp32"]))
            print(
                f"{rows} x 20 tokens: fp32 {base * 1000:.0f} ms; "
                + ", ".join(f"{k} {float(np.median(v)) * 1000:.0f} ms ({base / float(np.median(v)):.2f}x)" for k, v in times.items() if k != "fp32")
            )


def linear_floor(steps: int, n: int, rounds: int = 5) -> None:
    """The step's arithmetic floor on this CPU: the embedded model's own linear layers (every
    ``nn.Linear`` of the decoder, not the LM head, which the restricted head replaces) timed at
    one forward pass of the tokens one env feeds a step (the new prompt row and the answer's
    numbers, as the single-env run counted them) and of ``n`` envs', beside the fast path's
    measured rate in the same process (m=4). A step that ran nothing but those matrix products,
    one pass a step, could not beat the floor; the fast path needs 1-1.3 passes a step."""
    from fwm_gym.predict.llm.model_loading import load_embedded

    print(f"CPU: {cpu_name()} ({cpu_flags()}); {torch.get_num_threads()} torch threads; dtype {resolve_dtype(DTYPE)}")
    one, many = run(4, steps), run_vec(4, steps, n, batched=True)
    model, _ = load_embedded(DTYPE)
    layers = [m for name, m in model.named_modules() if isinstance(m, torch.nn.Linear) and not name.endswith("lm_head")]
    weights = sum(m.weight.numel() * m.weight.element_size() for m in layers)
    tokens = round(one["fed_per_step"])  # each step feeds the new prompt row and the answer
    for envs, measured in ((1, one["steps_per_s"]), (n, many["steps_per_s"])):
        rows = envs * tokens
        xs = {m.in_features: torch.randn(rows, m.in_features, dtype=m.weight.dtype) for m in layers}
        times = []
        with torch.no_grad():
            for _ in range(rounds + 1):  # the first round warms up
                t = time.perf_counter()
                for m in layers:
                    m(xs[m.in_features])
                times.append(time.perf_counter() - t)
        s = float(np.median(times[1:]))
        flops = 2 * rows * sum(m.weight.numel() for m in layers)
        print(
            f"{envs:>3} env(s), {rows} tokens a pass ({tokens} an env): the {len(layers)} linear layers ({weights / 2**20:.0f} MiB) alone take "
            f"{s * 1000:.0f} ms ({flops / s / 1e9:.0f} GFLOP/s): at most {envs / s:.1f} env-steps/s; the fast path measured {measured:.2f} "
            f"({measured * s / envs:.0%} of the floor)"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--memory-steps", type=int, default=100, help="steps of the separate peak-RSS run of the batched envs")
    parser.add_argument("--only-batched", type=int, metavar="M", help="(internal) only run the batched envs at history M, print peak RSS")
    parser.add_argument("--dtype", default="auto", choices=["auto", "bfloat16", "float32"], help="the embedded model's dtype")
    parser.add_argument("--compare-dtypes", action="store_true", help="only time the fast path in bf16 and fp32, alternating, m=4")
    parser.add_argument("--modes", action="store_true", help="only time the fast path in each prompt mode, and 8 samples a step")
    parser.add_argument("--adapter", metavar="PATH", help="only time the fast path with this LoRA adapter against zero-shot, m=4")
    parser.add_argument("--int8", action="store_true", help="only compare dynamic int8 with fp32: number logits and forward-pass time")
    parser.add_argument("--rounds", type=int, default=2, help="--compare-dtypes / --adapter: alternating rounds")
    parser.add_argument("--floor", action="store_true", help="only time the model's linear layers at the step's shapes beside the fast path")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    if args.adapter and (args.compare_dtypes or args.modes):
        parser.error("--adapter runs on its own (not with --compare-dtypes or --modes)")
    global DTYPE
    DTYPE = args.dtype
    if args.floor:
        linear_floor(args.steps, args.envs)
        return
    if args.int8:
        compare_int8(args.rounds)
        return
    if args.compare_dtypes:
        compare_dtypes(args.steps, args.envs, args.rounds)
        return
    if args.adapter:
        compare_adapter(args.adapter, args.steps, args.envs, args.rounds)
        return
    if args.modes:
        compare_modes(args.steps, args.envs)
        return
    if args.only_batched:
        r = run_vec(args.only_batched, args.steps, args.envs, batched=True)
        print(
            f"{args.envs} batched envs, m={args.only_batched}, {args.steps} steps: {r['steps_per_s']:.1f} env-steps/s, peak RSS {peak_mib():.0f} MiB"
        )
        return
    t = time.perf_counter()
    env = gym.make("FWM-CartPole-v0", predictor_kwargs={"dtype": DTYPE})
    env.reset(seed=0)
    cold = time.perf_counter() - t
    print(f"machine: {cpu_name()}, {torch.get_num_threads()} torch threads, torch {torch.__version__}; CPU flags: {cpu_flags()}")
    print(f"native bf16 (AMX / AVX512-BF16): {native_bf16()}; model dtype: {resolve_dtype(DTYPE)}")
    print(f"cold start (gym.make + first reset, weights cache warm): {cold:.1f} s; peak RSS {peak_mib():.0f} MiB")
    print(f"{'m':>2} {'path':<12} {'steps/s':>8} {'tokens/step':>12} {'passes/step':>12} {'predictor s/step':>17}")
    for m in (4, 8):
        base = run(m, args.steps, decoding="free")
        constrained = run(m, args.steps, decoding="constrained", speculate=False)
        fast = run(m, args.steps, decoding="constrained")
        rows = [("generate", base), ("constrained", constrained), ("fast", fast)]
        if importlib.util.find_spec("llama_cpp") is not None:  # the optional extra, if built
            rows.append(("llama.cpp", run(m, args.steps, predictor="llamacpp")))
        for name, r in rows:
            print(f"{m:>2} {name:<12} {r['steps_per_s']:8.2f} {r['tokens_per_step']:12.1f} {r['passes_per_step']:12.1f} {r['predictor_s']:17.3f}")
        print(
            f"m={m}: fast / generate = {fast['steps_per_s'] / base['steps_per_s']:.1f}x, "
            f"constrained / generate = {constrained['steps_per_s'] / base['steps_per_s']:.1f}x"
        )
        print(f"peak RSS after the single-env runs: {peak_mib():.0f} MiB")
        one = run_vec(m, args.steps, args.envs, batched=False)
        many = run_vec(m, args.steps, args.envs, batched=True)
        for name, r in ((f"{args.envs} one by one", one), (f"{args.envs} batched", many)):
            print(f"{m:>2} {name:<16} {r['steps_per_s']:8.2f} env-steps/s (max passes/step over envs {r['passes_per_step']:.1f})")
        same = sum(all(a[i] == b[i] for a, b in zip(one["answers"], many["answers"])) for i in range(args.envs))
        print(
            f"m={m}: {args.envs} batched / one by one = {many['steps_per_s'] / one['steps_per_s']:.1f}x, "
            f"/ plain generate (1 env) = {many['steps_per_s'] / base['steps_per_s']:.0f}x; "
            f"envs whose {args.steps} answers equal the one-by-one run's ({resolve_dtype(DTYPE)}): {same}/{args.envs}"
        )
    print(f"peak RSS of this process (all of the above): {peak_mib():.0f} MiB")
    # The imagined world's own footprint, without the baselines' allocations: a fresh process
    # running only the batched envs, for longer (the KV cache grows with the history).
    cmd = [sys.executable, __file__, "--only-batched", "8", "--steps", str(args.memory_steps), "--envs", str(args.envs), "--dtype", DTYPE]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
    print(f"separate process: {out}")


if __name__ == "__main__":
    main()
