"""``fwm-gym eval``: the paper's grid of closed-loop imagined rollouts scored against the real world."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import add_executor, add_predictor_kwargs, int_at_least, int_list, name_list, progress
from fwm_gym.world.worlds import world_names


def add(sub: Any) -> argparse.ArgumentParser:
    e = sub.add_parser("eval", help="the paper's grid: closed-loop imagined rollouts scored against the real world")
    e.add_argument("--worlds", type=name_list(world_names()), default="cartpole", help="comma-separated: " + ", ".join(world_names()))
    e.add_argument(
        "--predictors",
        default="constant-velocity,llm",
        help="comma-separated: llm, llamacpp, http, constant-velocity, mlp:PATH, lstm:PATH ({m} in PATH: per m), vae:PATH",
    )
    e.add_argument("--m", type=int_list, default="1,2,4,8", help="comma-separated history lengths")
    e.add_argument(
        "--k", type=int_list, default=None, help="comma-separated horizons (default: the paper's, cart pole 10,20,30 and lander 10,...,60)"
    )
    e.add_argument("--sequences", type=int_at_least(1), default=200, help="test sequences per world, predictor and m")
    e.add_argument("--batch", type=int_at_least(1), default=None, help="sequences stepped together (default 16 for the LLM, 64 otherwise)")
    e.add_argument("--fresh", action="store_true", help="recompute finished cells found in OUT/cells (default: resume)")
    e.add_argument("--jobs", type=int_at_least(1), default=1, help="worker processes running cells in parallel, the LLM's first")
    add_executor(e)
    e.add_argument("--seed", type=int, default=10_000, help="base seed of the test sequences (collect uses 0, fidelity 20000)")
    add_predictor_kwargs(e, "the LLM predictors (llm*, llamacpp, http)")
    e.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    return e


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.experiments.evaluate import run_grid, write_tables

    tic = time.perf_counter()
    rows, strips = run_grid(
        args.worlds,
        args.predictors.split(","),
        args.m,
        args.k,
        args.sequences,
        seed=args.seed,
        predictor_kwargs=args.predictor_kwargs,
        out=args.out,
        batch=args.batch,
        fresh=args.fresh,
        jobs=args.jobs,
        progress=progress(args),
        executor=args.executor,
        address=args.ray_address,
    )
    print(f"eval took {time.perf_counter() - tic:.1f} s (finished cells in {args.out / 'cells'} are reused; --fresh recomputes)")
    for path in write_tables(rows, strips, args.out):
        print(f"wrote {path}")
    return 0
