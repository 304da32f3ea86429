"""``fwm-gym demo``: an imagined cart-pole rollout from real frames, offline."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fwm_gym.cli.args import add_predictor_kwargs, int_at_least, name_list
from fwm_gym.demo import demo


def add(sub: Any) -> argparse.ArgumentParser:
    from fwm_gym.predict import PREDICTORS

    d = sub.add_parser("demo", help="imagined CartPole rollout from real frames, with the embedded LLM, offline")
    d.add_argument("--steps", type=int_at_least(1), default=12, help="imagined steps")
    d.add_argument("--out", type=Path, default=Path("fwm_demo"), help="folder for the picture")
    d.add_argument("--predictor", default="llm", choices=PREDICTORS, metavar="NAME", help="make_predictor name: " + ", ".join(PREDICTORS))
    d.add_argument("--seed", type=int, default=0, help="seed of the reset")
    d.add_argument("--history", type=int_at_least(1), default=None, help="m, real frames at reset (default: the spec's)")
    d.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="LLM sampling temperature of --predictor, >= 0 (0: greedy; default: the mode's); LLM predictors only",
    )
    d.add_argument(
        "--beside",
        type=lambda text: name_list(PREDICTORS)(text) if text.strip() else [],
        default="pretrained",
        metavar="NAMES",
        help="comma-separated predictors imagined beside --predictor from the same frames and actions ('' for none)",
    )
    add_predictor_kwargs(d, "the predictor")
    return d


def run(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    return demo(args.steps, args.out, args.predictor, args.seed, args.history, args.temperature, args.predictor_kwargs, args.beside)
