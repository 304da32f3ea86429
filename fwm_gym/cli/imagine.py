"""``fwm-gym imagine ENV_ID --spec PATH``: an imagined rollout of any pixel env with a world spec."""

from __future__ import annotations

import argparse
import time
from typing import Any

from fwm_gym.cli.args import int_at_least


def add(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "imagine",
        help="reset ENV_ID's imagined world from real frames and imagine steps under random actions, with a world spec file",
    )
    p.add_argument("env_id", metavar="ENV_ID", help="the Gymnasium id the spec was made for")
    p.add_argument("--spec", required=True, help="a world spec: a .json file (fwm-gym spec writes one) or a shipped name")
    p.add_argument("--steps", type=int_at_least(1), default=30, help="imagined steps")
    p.add_argument("--predictor", default="constant-velocity", help="a predictor name (llm: the embedded LLM, slower)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the imagined frames as a PNG strip into this folder")
    return p


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import numpy as np

    from fwm_gym.autospec.rollout import make_env
    from fwm_gym.gym.wrapper import FoundationWorldEnv
    from fwm_gym.world.spec import load_spec

    start = time.perf_counter()
    spec = load_spec(args.spec)
    env = FoundationWorldEnv(make_env(args.env_id), spec, predictor=args.predictor)
    env.action_space.seed(args.seed)
    frame, info = env.reset(seed=args.seed)
    frames = [frame]
    print(f"reset from {len(spec.object_names)} objects' real frames: {_fmt(info['latent'])}")
    for t in range(args.steps):
        frame, reward, terminated, truncated, info = env.step(env.action_space.sample())
        frames.append(frame)
        if t == 0:
            print(f"first imagined step {time.perf_counter() - start:.1f} s after start")
        print(f"step {t + 1}: {_fmt(info['latent'])} safe={info['safe']} reward={reward:g}")
        if terminated or truncated:
            print(f"episode ended ({'terminated' if terminated else 'truncated'})")
            break
    env.close()
    if args.out:
        from pathlib import Path

        import cv2

        Path(args.out).mkdir(parents=True, exist_ok=True)
        strip = np.concatenate(frames[:: max(1, len(frames) // 8)][:8], axis=1)
        path = Path(args.out) / "imagined.png"
        cv2.imwrite(str(path), strip[..., ::-1])
        print(f"wrote {path}")
    return 0


def _fmt(latent: dict[str, Any]) -> str:
    return ", ".join(f"{n}=({x:.1f}, {y:.1f})" for n, (x, y) in latent.items())
