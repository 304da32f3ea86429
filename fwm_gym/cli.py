"""``fwm-gym`` command line: ``fwm-gym demo`` runs an imagined cart-pole rollout offline."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "demo"]


def demo(steps: int, out: Path, predictor: str, seed: int, history: int | None, temperature: float | None) -> int:
    """Reset from real CartPole-v1 frames, imagine ``steps`` steps, compare with the real env."""
    import cv2
    import gymnasium as gym

    from fwm_gym.controllers import PoleLeanController
    from fwm_gym.latent import centroids
    from fwm_gym.safety import evaluate, pole_angle
    from fwm_gym.wrapper import FoundationWorldEnv

    kwargs = {}
    if predictor == "llm" and temperature is not None:
        kwargs["sampling"] = {"temperature": temperature}
    t0 = time.perf_counter()
    real = gym.make("CartPole-v1", render_mode="rgb_array")
    env = FoundationWorldEnv(real, "cartpole", predictor=predictor, predictor_kwargs=kwargs, history=history, info_latency=True)
    frame, info = env.reset(seed=seed)
    spec = env.world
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
        real_safe = None if None in z_real.values() else evaluate(spec.safety, z_real, spec.frame_size)
        z = info["latent"]
        angle = math.degrees(pole_angle(z, "cart", "pole", spec.frame_size, pivot))
        fb = info["prediction"]["fallback"]
        print(
            f"step {t:2d} action={action} predicted {_fmt(z)} angle={angle:+5.1f} deg "
            f"safe={info['safe']} (real: {real_safe}) predictor {dt:.2f} s"
            + (f" fallback={fb}" if fb else "")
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


def _fmt(latent) -> str:
    return ", ".join(f"{k}=({v[0]:.1f}, {v[1]:.1f})" for k, v in latent.items())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fwm-gym", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="imagined CartPole rollout from real frames, with the embedded LLM, offline")
    d.add_argument("--steps", type=int, default=12, help="imagined steps (default 12)")
    d.add_argument("--out", type=Path, default=Path("fwm_demo"), help="folder for the picture (default ./fwm_demo)")
    d.add_argument("--predictor", default="llm", choices=["llm", "constant-velocity"])
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--history", type=int, default=None, help="m, real frames at reset (default: the spec's)")
    d.add_argument("--temperature", type=float, default=None, help="LLM sampling temperature (0: greedy)")
    args = parser.parse_args(argv)
    if args.command == "demo":
        if args.steps < 1:
            parser.error(f"--steps must be >= 1, got {args.steps}")
        return demo(args.steps, args.out, args.predictor, args.seed, args.history, args.temperature)
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
