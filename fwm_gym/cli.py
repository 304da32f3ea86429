"""``fwm-gym`` command line: ``demo`` (an imagined cart-pole rollout, offline), ``collect``,
``train`` and ``eval`` (the paper's experiments), ``fidelity`` (the open-loop benchmark)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.worlds import get_world, world_names

__all__ = ["demo", "main"]


def demo(steps: int, out: Path, predictor: str, seed: int, history: int | None, temperature: float | None) -> int:
    """Reset from real CartPole-v1 frames, imagine ``steps`` steps, compare with the real env."""
    import cv2
    import gymnasium as gym

    from fwm_gym.experiments.controllers import PoleLeanController
    from fwm_gym.latent import centroids
    from fwm_gym.predicates import holds, pole_angle
    from fwm_gym.wrapper import FoundationWorldEnv

    kwargs: dict[str, Any] = {}
    if predictor == "llm" and temperature is not None:
        kwargs["sampling"] = {"temperature": temperature}
    t0 = time.perf_counter()
    real = gym.make("CartPole-v1", render_mode="rgb_array")
    env = FoundationWorldEnv(real, world_spec="cartpole", predictor=predictor, predictor_kwargs=kwargs, history=history, info_latency=True)
    frame, info = env.reset(seed=seed)
    spec = env.world_spec
    print(f"reset from {info['real_frames']} real frames in {time.perf_counter() - t0:.1f} s (model load included)")
    print(f"real latent at reset: {_fmt(info['latent'])}  safe={info['safe']}")
    controller = PoleLeanController(spec)
    segment = controller.segmenter
    pivot = spec.safety.params.get("pivot_dy", 0.0)
    imagined, truth = [frame], [frame]
    real_frame = frame
    for t in range(1, steps + 1):
        action = controller(frame)
        frame, _, terminated, _, info = env.step(action)
        dt = info["predictor"].get("latency_s", 0.0)
        obs, _, real_done, _, _ = real.step(action)
        real_frame = env.real_frame(obs)
        z_real = centroids(segment.segment_frame(real_frame))
        seen = {name: xy for name, xy in z_real.items() if xy is not None}
        real_safe = holds(spec.safety, seen, spec.frame_size) if len(seen) == len(z_real) else None
        z = info["latent"]
        angle = math.degrees(pole_angle(z, "cart", "pole", spec.frame_size, pivot))
        fb = info["prediction"]["fallback"]
        print(
            f"step {t:2d} action={action} predicted {_fmt(z)} angle={angle:+5.1f} deg "
            f"safe={info['safe']} (real: {real_safe}) predictor {dt:.2f} s" + (f" fallback={fb}" if fb else "")
        )
        imagined.append(frame)
        truth.append(real_frame)
        if terminated or real_done:
            print("episode ended (" + ("imagined" if terminated else "real") + " termination)")
            break
    out.mkdir(parents=True, exist_ok=True)
    picture = np.concatenate([np.concatenate(truth, axis=1), np.concatenate(imagined, axis=1)], axis=0)
    path = out / "real_vs_imagined.png"
    cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    (out / "rollout.json").write_text(json.dumps({"fallbacks": info.get("fallbacks", {}), "steps": len(imagined) - 1}))
    print(f"wrote {path} (top row: real CartPole-v1, bottom row: imagined)  fallbacks={info.get('fallbacks', {})}")
    env.close()
    return 0


def _fmt(latent: Mapping[str, Sequence[float]]) -> str:
    return ", ".join(f"{k}=({v[0]:.1f}, {v[1]:.1f})" for k, v in latent.items())


_QUICK = {"worlds": "gym_cartpole,cartpole", "starts": 20, "k": 10}


def _add_fidelity(sub: Any) -> argparse.ArgumentParser:
    """The ``fidelity`` subcommand's arguments."""
    f = sub.add_parser(
        "fidelity",
        help="open-loop benchmark: imagined vs real centroids from the same real starts, per predictor, with bootstrap CIs",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    f.add_argument("--worlds", default="gym_cartpole,cartpole", help="comma-separated: " + ", ".join(world_names()))
    f.add_argument("--policies", default="random,controller", help="comma-separated: random, controller, held (one action held)")
    f.add_argument(
        "--predictors",
        default="frozen,constant-velocity,constant-acceleration,llm",
        help="comma-separated make_predictor names (llm, llm-MODE, ...), mlp:PATH, lstm:PATH; the trivial three are always added",
    )
    f.add_argument("--starts", type=int, default=200, help="starts per world and policy")
    f.add_argument("--m", type=int, default=4, help="real reset frames")
    f.add_argument("--k", type=int, default=30, help="open-loop steps")
    f.add_argument("--batch", type=int, default=32, help="rows per batched predict call")
    f.add_argument("--samples", type=int, default=1, help="rollouts per start of stochastic (llm*) predictors")
    f.add_argument(
        "--predictor-kwargs",
        type=json.loads,
        default={},
        help='JSON keyword arguments of the llm* predictors, e.g. \'{"sampling": {"temperature": 0}}\'',
    )
    f.add_argument("--seed", type=int, default=20_000, help="seed of the starts (eval uses 10000, collect 0)")
    f.add_argument("--threshold", type=float, default=0.5, help="predicted safe when P(safe) >= threshold")
    f.add_argument("--cache", type=Path, default=None, help="folder caching the recorded starts (.npz)")
    f.add_argument("--out", type=Path, default=Path("results/fidelity"), help="output folder")
    f.add_argument("--quick", action="store_true", help="gym_cartpole,cartpole, 20 starts, k=10 (explicit flags win)")
    return f


def _fidelity(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """Run ``fwm-gym fidelity``: check the names, run, write and print the report."""
    from fwm_gym.experiments.fidelity import POLICIES, check_predictor, cpu_info, run_fidelity
    from fwm_gym.experiments.fidelity_report import markdown, write_report

    if args.quick:  # quick values where the flag was left at its default
        for key, value in _QUICK.items():
            if getattr(args, key) == parser.get_default(key):
                setattr(args, key, value)
    worlds, policies, predictors = (v.split(",") for v in (args.worlds, args.policies, args.predictors))
    unknown = [w for w in worlds if w not in world_names()]
    if unknown:
        parser.error(f"--worlds: expected names among {', '.join(world_names())}, got {', '.join(map(repr, unknown))}")
    bad = [p for p in policies if p not in POLICIES]
    if bad:
        parser.error(f"--policies: expected names among {', '.join(POLICIES)}, got {', '.join(map(repr, bad))}")
    problems = [why for p in predictors if (why := check_predictor(p)) is not None]
    if problems:
        parser.error(f"--predictors: {problems[0]}")
    if not 0.0 <= args.threshold <= 1.0:
        parser.error(f"--threshold must be in [0, 1], got {args.threshold}")
    for key in ("starts", "m", "k", "batch", "samples"):
        if getattr(args, key) < 1:
            parser.error(f"--{key} must be >= 1, got {getattr(args, key)}")
    name, amx = cpu_info()
    print(f"CPU: {name} (amx_bf16: {'yes' if amx else 'no'})")
    fid = run_fidelity(
        worlds,
        policies,
        predictors,
        args.starts,
        args.m,
        args.k,
        args.batch,
        args.samples,
        args.seed,
        args.threshold,
        args.cache,
        progress=True,
        llm_kwargs=args.predictor_kwargs,
    )
    print(markdown(fid))
    for path in write_report(fid, args.out):
        print(f"wrote {path}")
    print(f"wall time {fid.wall_s:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default: ``sys.argv[1:]``); the exit status."""
    parser = argparse.ArgumentParser(prog="fwm-gym", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="imagined CartPole rollout from real frames, with the embedded LLM, offline")
    d.add_argument("--steps", type=int, default=12, help="imagined steps (default 12)")
    d.add_argument("--out", type=Path, default=Path("fwm_demo"), help="folder for the picture (default ./fwm_demo)")
    d.add_argument("--predictor", default="llm", choices=["llm", "constant-velocity"])
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--history", type=int, default=None, help="m, real frames at reset (default: the spec's)")
    d.add_argument("--temperature", type=float, default=None, help="LLM sampling temperature (0: greedy)")
    c = sub.add_parser("collect", help="sequences of a real world under its image-based controller -> .npz shards")
    c.add_argument("--world", required=True, choices=world_names())
    c.add_argument("--sequences", type=int, default=200)
    c.add_argument("--m", type=int, default=8, help="longest history the dataset must serve")
    c.add_argument("--k", type=int, default=30, help="longest horizon the dataset must serve")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--shard-size", type=int, default=50)
    t = sub.add_parser("train", help="train a centroid MLP or LSTM baseline from a collected dataset")
    t.add_argument("--kind", required=True, choices=["mlp", "lstm", "vae"], help="vae: the VAE + MDN-LSTM world model and its CNN safety evaluator")
    t.add_argument("--data", type=Path, required=True)
    t.add_argument("--m", type=int, required=True)
    t.add_argument("--epochs", type=int, default=30)
    t.add_argument("--out", type=Path, required=True)
    t.add_argument("--log-dir", default=None, help="TensorBoard folder")
    e = sub.add_parser("eval", help="the paper's grid: closed-loop imagined rollouts scored against the real world")
    e.add_argument("--worlds", default="cartpole", help="comma-separated: " + ", ".join(world_names()))
    e.add_argument(
        "--predictors",
        default="constant-velocity,llm",
        help="comma-separated: llm, llamacpp, constant-velocity, mlp:PATH, lstm:PATH ({m} in PATH: per m), vae:PATH",
    )
    e.add_argument("--m", default="1,2,4,8")
    e.add_argument("--k", default=None, help="horizons (default: the paper's, cart pole 10,20,30 and lander 10,...,60)")
    e.add_argument("--sequences", type=int, default=8)
    e.add_argument("--out", type=Path, default=Path("results"))
    fidelity_parser = _add_fidelity(sub)
    args = parser.parse_args(argv)
    if args.command == "fidelity":
        return _fidelity(fidelity_parser, args)
    if args.command == "collect":
        from fwm_gym.experiments.data import collect

        path = collect(args.world, args.sequences, args.m, args.k, args.out, args.seed, args.shard_size)
        print(f"dataset at {path}")
        return 0
    if args.command == "train":
        from fwm_gym.experiments.data import load_dataset
        from fwm_gym.predict.learned import save_baseline, train_baseline

        data = load_dataset(args.data, m=args.m, k=1)
        spec = get_world(data.config["world"]).world_spec
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if args.kind == "vae":
            from fwm_gym.experiments.world_model import (
                save_world_model,
                train_world_model,
            )

            save_world_model(train_world_model(data, spec.frame_size, epochs=args.epochs, log_dir=args.log_dir), args.out)
        else:
            save_baseline(train_baseline(args.kind, data, spec, args.m, epochs=args.epochs, log_dir=args.log_dir), args.out)
        print(f"saved {args.kind} (m={args.m}) to {args.out}")
        return 0
    if args.command == "eval":
        from fwm_gym.experiments.evaluate import run_grid, write_tables

        worlds = args.worlds.split(",")
        unknown = [w for w in worlds if w not in world_names()]
        if unknown:
            parser.error(f"--worlds: expected names among {', '.join(world_names())}, got {', '.join(map(repr, unknown))}")
        rows, strips = run_grid(
            worlds,
            args.predictors.split(","),
            [int(v) for v in args.m.split(",")],
            None if args.k is None else [int(v) for v in args.k.split(",")],
            args.sequences,
        )
        for path in write_tables(rows, strips, args.out):
            print(f"wrote {path}")
        return 0
    if args.command == "demo":
        if args.steps < 1:
            parser.error(f"--steps must be >= 1, got {args.steps}")
        return demo(args.steps, args.out, args.predictor, args.seed, args.history, args.temperature)
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
