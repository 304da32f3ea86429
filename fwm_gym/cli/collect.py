"""``fwm-gym collect``: sequences of a real world under its controller, written as ``.npz`` shards."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import add_executor, int_at_least, probability, progress
from fwm_gym.world.worlds import world_names


def add(sub: Any) -> argparse.ArgumentParser:
    c = sub.add_parser("collect", help="sequences of a real world under its image-based controller -> .npz shards")
    c.add_argument("--world", required=True, choices=world_names(), help="the real world")
    c.add_argument("--sequences", type=int_at_least(1), default=2000, help="sequences to record (the baselines' training set)")
    c.add_argument("--m", type=int_at_least(1), default=8, help="longest history the dataset must serve")
    c.add_argument("--k", type=int_at_least(1), default=30, help="longest horizon the dataset must serve")
    c.add_argument("--out", type=Path, required=True, help="dataset folder (resumed if it exists)")
    c.add_argument("--seed", type=int, default=0, help="seed of the sequences (eval uses 10000, fidelity 20000)")
    c.add_argument("--shard-size", type=int_at_least(1), default=50, help="sequences per .npz shard")
    c.add_argument("--jobs", type=int_at_least(1), default=1, help="worker processes recording shards in parallel (same data as 1)")
    add_executor(c)
    c.add_argument(
        "--noise",
        type=probability,
        default=None,
        help="probability of a uniformly random action at each step (1: random actions; default: the world's)",
    )
    return c


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.experiments.data import collect

    path = collect(
        args.world,
        args.sequences,
        args.m,
        args.k,
        args.out,
        args.seed,
        args.shard_size,
        noise=args.noise,
        jobs=args.jobs,
        progress=progress(args),
        executor=args.executor,
        address=args.ray_address,
    )
    print(f"dataset at {path}")
    return 0
