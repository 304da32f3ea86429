"""``fwm-gym spec ENV_ID``: propose a world spec for a pixel env (:mod:`fwm_gym.autospec`)."""

from __future__ import annotations

import argparse
import shlex
from typing import Any

from fwm_gym.cli.args import int_at_least


def add(sub: Any) -> argparse.ArgumentParser:
    from fwm_gym.autospec import DEFAULT_STEPS

    p = sub.add_parser(
        "spec",
        help="propose a world spec (objects, colours, crop, static objects, safety) for a Gymnasium env from a random rollout",
        description="Roll ENV_ID with seeded random actions, find its moving and static objects, and write spec.json, "
        "preview.png (each object's mask labelled) and report.json. Edit the names and the safety predicate, then run "
        "the printed fwm-gym imagine command.",
    )
    p.add_argument("env_id", metavar="ENV_ID", help="a Gymnasium id (CartPole-v1, ALE/Pong-v5, ...); made with render_mode='rgb_array'")
    p.add_argument("--out", default=None, help="output folder (default: specs/<env name>)")
    p.add_argument("--steps", type=int_at_least(2), default=DEFAULT_STEPS, help="frames to roll")
    p.add_argument("--seed", type=int, default=0, help="seed of the env's reset and of the random actions")
    return p


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.autospec import propose_spec, write_proposal
    from fwm_gym.autospec.propose import spec_name
    from fwm_gym.autospec.rollout import make_env

    env = make_env(args.env_id)
    try:
        spec, report = propose_spec(env, args.steps, args.seed, env_id=args.env_id)
    finally:
        env.close()
    out = args.out or f"specs/{spec_name(env, args.env_id)}"
    paths = write_proposal(spec, report, out)
    names = ", ".join(o["name"] for o in spec["objects"])
    print(f"{args.env_id}: {len(spec['objects'])} objects ({names}), {len(spec['static'])} static, frame {spec['frame_size'][0]}x{spec['frame_size'][1]}"
          + (f", crop {spec['crop']}" if "crop" in spec else "") + f" in {report['seconds']:.1f} s")  # fmt: skip
    for w in report["warnings"]:
        print(f"warning: {w}")
    for what, path in paths.items():
        print(f"wrote {what}: {path}")
    print(f"next: fwm-gym imagine {shlex.quote(args.env_id)} --spec {shlex.quote(str(paths['spec']))} --steps 30")
    return 0
