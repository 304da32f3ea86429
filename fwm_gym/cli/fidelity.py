"""``fwm-gym fidelity``: the open-loop benchmark, imagined vs real centroids from the same real starts."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import add_executor, add_predictor_kwargs, progress
from fwm_gym.world.worlds import world_names

_QUICK = {"worlds": "gym_cartpole,cartpole", "starts": 20, "k": 10}


def add(sub: Any) -> argparse.ArgumentParser:
    """The ``fidelity`` subcommand's arguments."""
    f = sub.add_parser(
        "fidelity",
        help="open-loop benchmark: imagined vs real centroids from the same real starts, per predictor, with bootstrap CIs",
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
    add_predictor_kwargs(f, "the LLM predictors (llm*, llamacpp, http)")
    f.add_argument("--seed", type=int, default=20_000, help="seed of the starts (eval uses 10000, collect 0)")
    f.add_argument("--threshold", type=float, default=0.5, help="predicted safe when P(safe) >= threshold")
    f.add_argument("--cache", type=Path, default=None, help="folder caching the recorded starts (.npz)")
    f.add_argument("--jobs", type=int, default=1, help="processes (the starts, then the rollouts in pieces of --batch rows)")
    add_executor(f)
    f.add_argument("--out", type=Path, default=Path("results/fidelity"), help="output folder")
    f.add_argument("--quick", action="store_true", help="gym_cartpole,cartpole, 20 starts, k=10 (explicit flags win)")
    return f


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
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
    for key in ("starts", "m", "k", "batch", "samples", "jobs"):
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
        progress=progress(args),
        llm_kwargs=args.predictor_kwargs,
        jobs=args.jobs,
        executor=args.executor,
        address=args.ray_address,
    )
    print(markdown(fid))
    for path in write_report(fid, args.out):
        print(f"wrote {path}")
    print(f"wall time {fid.wall_s:.1f} s")
    return 0
