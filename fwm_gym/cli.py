"""fwm-gym command line.

demo (an imagined cart-pole rollout, offline), collect, train and eval (the paper's
experiments), fidelity (the open-loop benchmark), finetune (a LoRA adapter of the embedded LLM), pretrain (the
foundation dynamics model, from scratch). Bad input is one line on stderr and exit
status 2; -v shows the traceback of such an error and the debug log, -q only warnings.

Each subcommand is a pair in :data:`COMMANDS`: a function adding its parser and one running it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fwm_gym.demo import demo
from fwm_gym.log import cli_logging, level_of
from fwm_gym.worlds import get_world, world_names

__all__ = ["COMMANDS", "demo", "main"]

log = logging.getLogger(__name__)


# -- argument helpers ------------------------------------------------------------------------------


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` after the help of every option that has a real default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS or action.required or not action.option_strings:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr, exit status 2, and whose help
    shows the defaults (its subcommands' parsers are of the same class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> Any:  # argparse's own prints the usage first
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} (see {self.prog} --help)\n")


def _int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    return parse


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {value}")
    return value


def _int_list(text: str) -> list[int]:
    """``"1,2,4"`` -> ``[1, 2, 4]``, each >= 1."""
    parse = _int_at_least(1)
    return [parse(v.strip()) for v in text.split(",")]


def _name_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        names = [v.strip() for v in text.split(",")]
        unknown = [n for n in names if n not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(f"expected names among {', '.join(choices)}, got {', '.join(map(repr, unknown))}")
        return names

    return parse


def _json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg} at character {exc.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f'expected a JSON object such as \'{{"dtype": "float32"}}\', got {text!r}')
    return value


def _add_predictor_kwargs(p: argparse.ArgumentParser, which: str = "the predictors built by name") -> None:
    p.add_argument(
        "--predictor-kwargs",
        type=_json_object,
        default="{}",  # a string: parsed by _json_object each time, so no dict is shared between runs
        metavar="JSON",
        help=f'keyword arguments of {which}, a JSON object, e.g. \'{{"sampling": {{"temperature": 0}}}}\' or '
        '\'{"base_url": "http://localhost:8000/v1"}\' for --predictor(s) http',
    )


def _verbosity(p: argparse.ArgumentParser, top: bool) -> None:
    # On the subcommands the defaults are SUPPRESS, so that they do not overwrite the main
    # parser's count: "fwm-gym -v eval" and "fwm-gym eval -v" both work.
    default = 0 if top else argparse.SUPPRESS
    p.add_argument("-v", "--verbose", action="count", default=default, help="more log output (debug records, tracebacks of errors)")
    p.add_argument("-q", "--quiet", action="count", default=default, help="less output (-q: no progress bars, log warnings only; -qq: errors only)")


def progress(args: argparse.Namespace) -> bool:
    """Whether a command shows its progress bars: not under ``-q``."""
    return not getattr(args, "quiet", 0)


@contextlib.contextmanager
def _hub_bars(show: bool) -> Iterator[None]:
    """Hugging Face's own progress bars (transformers' "Loading weights", in this process and in
    the workers it spawns) follow ``-q`` too, through the variable that huggingface_hub reads
    when it is imported."""
    name = "HF_HUB_DISABLE_PROGRESS_BARS"
    if show or name in os.environ:
        yield
        return
    os.environ[name] = "1"
    try:
        yield
    finally:
        os.environ.pop(name, None)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fwm-gym")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from fwm_gym import __version__

        return __version__


def _message(exc: BaseException) -> str:
    """One line for an error raised by the library."""
    text = exc.args[0] if isinstance(exc, KeyError) and len(exc.args) == 1 else str(exc)
    text = " ".join(str(text).split()) or repr(exc)
    return text if isinstance(exc, ValueError) else f"{type(exc).__name__}: {text}"


# -- subcommands -----------------------------------------------------------------------------------

Command = tuple[Callable[[Any], argparse.ArgumentParser], Callable[[argparse.ArgumentParser, argparse.Namespace], int]]


def _add_demo(sub: Any) -> argparse.ArgumentParser:
    from fwm_gym.predict import PREDICTORS

    d = sub.add_parser("demo", help="imagined CartPole rollout from real frames, with the embedded LLM, offline")
    d.add_argument("--steps", type=_int_at_least(1), default=12, help="imagined steps")
    d.add_argument("--out", type=Path, default=Path("fwm_demo"), help="folder for the picture")
    d.add_argument("--predictor", default="llm", choices=PREDICTORS, metavar="NAME", help="make_predictor name: " + ", ".join(PREDICTORS))
    d.add_argument("--seed", type=int, default=0, help="seed of the reset")
    d.add_argument("--history", type=_int_at_least(1), default=None, help="m, real frames at reset (default: the spec's)")
    d.add_argument("--temperature", type=float, default=None, help="LLM sampling temperature (0: greedy; default: the mode's)")
    d.add_argument(
        "--beside",
        type=lambda text: _name_list(PREDICTORS)(text) if text.strip() else [],
        default="pretrained",
        metavar="NAMES",
        help="comma-separated predictors imagined beside --predictor from the same frames and actions ('' for none)",
    )
    _add_predictor_kwargs(d, "the predictor")
    return d


def _run_demo(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    return demo(args.steps, args.out, args.predictor, args.seed, args.history, args.temperature, args.predictor_kwargs, args.beside)


def _add_collect(sub: Any) -> argparse.ArgumentParser:
    c = sub.add_parser("collect", help="sequences of a real world under its image-based controller -> .npz shards")
    c.add_argument("--world", required=True, choices=world_names(), help="the real world")
    c.add_argument("--sequences", type=_int_at_least(1), default=2000, help="sequences to record (the baselines' training set)")
    c.add_argument("--m", type=_int_at_least(1), default=8, help="longest history the dataset must serve")
    c.add_argument("--k", type=_int_at_least(1), default=30, help="longest horizon the dataset must serve")
    c.add_argument("--out", type=Path, required=True, help="dataset folder (resumed if it exists)")
    c.add_argument("--seed", type=int, default=0, help="seed of the sequences (eval uses 10000, fidelity 20000)")
    c.add_argument("--shard-size", type=_int_at_least(1), default=50, help="sequences per .npz shard")
    c.add_argument("--jobs", type=_int_at_least(1), default=1, help="worker processes recording shards in parallel (same data as 1)")
    c.add_argument(
        "--noise",
        type=_probability,
        default=None,
        help="probability of a uniformly random action at each step (1: random actions; default: the world's)",
    )
    return c


def _run_collect(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.experiments.data import collect

    path = collect(
        args.world, args.sequences, args.m, args.k, args.out, args.seed, args.shard_size, noise=args.noise, jobs=args.jobs, progress=progress(args)
    )
    print(f"dataset at {path}")
    return 0


def _add_train(sub: Any) -> argparse.ArgumentParser:
    t = sub.add_parser("train", help="train a centroid MLP or LSTM baseline (or the VAE world model) from a collected dataset")
    t.add_argument("--kind", required=True, choices=["mlp", "lstm", "vae"], help="vae: the VAE + MDN-LSTM world model and its CNN safety evaluator")
    t.add_argument("--data", type=Path, required=True, help="dataset folder written by fwm-gym collect")
    t.add_argument("--m", type=_int_at_least(1), required=True, help="history length the model is trained for")
    t.add_argument("--epochs", type=_int_at_least(1), default=30, help="training epochs")
    t.add_argument("--seed", type=int, default=0, help="seed of the weights' initialisation and the batches")
    t.add_argument("--out", type=Path, required=True, help="file for the trained weights")
    t.add_argument("--log-dir", default=None, help="TensorBoard folder")
    t.add_argument("--max-sequences", type=_int_at_least(1), default=500, help="vae: sequences whose frames are loaded")
    return t


def _run_train(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.experiments.data import load_dataset
    from fwm_gym.predict.learned import save_baseline, train_baseline

    # The centroid baselines train on the recorded latents (no frames loaded); the VAE on the
    # frames of the first --max-sequences sequences.
    data = load_dataset(args.data, m=args.m, k=1, frames=args.kind == "vae", limit=args.max_sequences if args.kind == "vae" else None)
    spec = get_world(data.config["world"]).world_spec
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.kind == "vae":
        from fwm_gym.experiments.world_model import save_world_model, train_world_model

        # Refuses (VAEReconstructionError, a ValueError) to return a model that loses an object.
        model = train_world_model(
            data, spec.frame_size, epochs=args.epochs, seed=args.seed, log_dir=args.log_dir, world_spec=spec, progress=progress(args)
        )
        for name, check in model.report["objects"].items():
            print(
                f"held-out reconstruction: {name} found in {check['found']:.0%} of {model.report['held_out_frames']} frames, centroid error {check['centroid_error_px']:.2f} px"
            )
        save_world_model(model, args.out)
    else:
        baseline = train_baseline(args.kind, data, spec, args.m, epochs=args.epochs, seed=args.seed, log_dir=args.log_dir, progress=progress(args))
        save_baseline(baseline, args.out)
    print(f"saved {args.kind} (m={args.m}) to {args.out}")
    return 0


def _add_eval(sub: Any) -> argparse.ArgumentParser:
    e = sub.add_parser("eval", help="the paper's grid: closed-loop imagined rollouts scored against the real world")
    e.add_argument("--worlds", type=_name_list(world_names()), default="cartpole", help="comma-separated: " + ", ".join(world_names()))
    e.add_argument(
        "--predictors",
        default="constant-velocity,llm",
        help="comma-separated: llm, llamacpp, http, constant-velocity, mlp:PATH, lstm:PATH ({m} in PATH: per m), vae:PATH",
    )
    e.add_argument("--m", type=_int_list, default="1,2,4,8", help="comma-separated history lengths")
    e.add_argument(
        "--k", type=_int_list, default=None, help="comma-separated horizons (default: the paper's, cart pole 10,20,30 and lander 10,...,60)"
    )
    e.add_argument("--sequences", type=_int_at_least(1), default=200, help="test sequences per world, predictor and m")
    e.add_argument("--batch", type=_int_at_least(1), default=None, help="sequences stepped together (default 16 for the LLM, 64 otherwise)")
    e.add_argument("--fresh", action="store_true", help="recompute finished cells found in OUT/cells (default: resume)")
    e.add_argument("--jobs", type=_int_at_least(1), default=1, help="worker processes running cells in parallel, the LLM's first")
    e.add_argument("--seed", type=int, default=10_000, help="base seed of the test sequences (collect uses 0, fidelity 20000)")
    _add_predictor_kwargs(e, "the LLM predictors (llm*, llamacpp, http)")
    e.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    return e


def _run_eval(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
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
    )
    print(f"eval took {time.perf_counter() - tic:.1f} s (finished cells in {args.out / 'cells'} are reused; --fresh recomputes)")
    for path in write_tables(rows, strips, args.out):
        print(f"wrote {path}")
    return 0


_QUICK = {"worlds": "gym_cartpole,cartpole", "starts": 20, "k": 10}


def _add_fidelity(sub: Any) -> argparse.ArgumentParser:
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
    _add_predictor_kwargs(f, "the LLM predictors (llm*, llamacpp, http)")
    f.add_argument("--seed", type=int, default=20_000, help="seed of the starts (eval uses 10000, collect 0)")
    f.add_argument("--threshold", type=float, default=0.5, help="predicted safe when P(safe) >= threshold")
    f.add_argument("--cache", type=Path, default=None, help="folder caching the recorded starts (.npz)")
    f.add_argument("--jobs", type=int, default=1, help="processes (the starts, then the rollouts in pieces of --batch rows)")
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
    )
    print(markdown(fid))
    for path in write_report(fid, args.out):
        print(f"wrote {path}")
    print(f"wall time {fid.wall_s:.1f} s")
    return 0


def _add_finetune(sub: Any) -> argparse.ArgumentParser:
    from fwm_gym import finetune

    f = sub.add_parser(
        "finetune", help="a LoRA adapter of the embedded LLM (extra: finetune), or the pretrained dynamics model adapted, on collected sequences"
    )
    finetune.add_arguments(f)
    f.add_argument(
        "--predictor",
        default="llm",
        choices=["llm", "pretrained"],
        help="what is fine-tuned: the embedded LLM (a LoRA adapter folder) or the pretrained dynamics model (--out: a .pt file)",
    )
    f.add_argument("--weights", type=Path, default=None, help="pretrained: the weights to start from (default: the shipped ones)")
    f.add_argument("--steps", type=int, default=None, help="pretrained: optimiser steps (default: 300)")
    return f


def _run_finetune(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    if args.predictor == "pretrained":
        return _finetune_pretrained(parser, args)
    from fwm_gym import finetune

    return finetune.run(args)


def _finetune_pretrained(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    """``fwm-gym finetune --predictor pretrained``: the dynamics model adapted to a collected dataset
    (``--batch``, ``--lr`` left at the LLM's defaults take the adaptation's)."""
    from fwm_gym.experiments.data import load_dataset
    from fwm_gym.foundation.adapt import AdaptConfig, RealSequences, adapt
    from fwm_gym.foundation.model import ModelConfig
    from fwm_gym.predict.learned import dataset_latents

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    data = load_dataset(args.data, frames=False, limit=args.max_sequences)
    world = get_world(data.config["world"])
    spec = world.world_spec
    latents = dataset_latents(data, spec)
    keep = np.isfinite(latents).all(axis=(1, 2, 3))  # a sequence that never saw an object has no reference
    default = AdaptConfig()
    batch = default.batch if args.batch == parser.get_default("batch") else args.batch
    lr = default.lr if args.lr == parser.get_default("lr") else args.lr
    config = AdaptConfig(steps=args.steps or default.steps, batch=batch, lr=lr, val_frac=args.val_frac, seed=args.seed)
    out = args.out if args.out.suffix == ".pt" else args.out / "dynamics.pt"
    seqs = RealSequences.from_arrays(latents[keep], data.actions[keep], spec.frame_size, ModelConfig().max_objects)
    record = adapt(seqs, out, weights=args.weights, config=config, world=world.name, progress=progress(args))
    base, best = record["base_val_nll"], record["best_val_nll"]
    val = f"validation NLL {base:.3f} -> {best:.3f}" if base is not None and best is not None else "no validation split"
    print(
        f"wrote {out}: {config.steps} steps on {record['sequences']['train']} sequences in {record['train_seconds']:.0f} s; {val} (use it as pretrained:{out})"
    )
    return 0


def _add_pretrain(sub: Any) -> argparse.ArgumentParser:
    from fwm_gym.foundation import pretrain

    p = sub.add_parser("pretrain", help="train the foundation dynamics model from scratch on the universe of simulated object worlds")
    pretrain.add_arguments(p)
    return p


def _run_pretrain(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from fwm_gym.foundation import pretrain

    return pretrain.run(args, progress=progress(args))


COMMANDS: dict[str, Command] = {
    "demo": (_add_demo, _run_demo),
    "collect": (_add_collect, _run_collect),
    "train": (_add_train, _run_train),
    "eval": (_add_eval, _run_eval),
    "fidelity": (_add_fidelity, _fidelity),
    "finetune": (_add_finetune, _run_finetune),
    "pretrain": (_add_pretrain, _run_pretrain),
}
"""The subcommands: name -> (add its parser to the subparsers, run it on the parsed arguments)."""


def _user_errors() -> tuple[type[BaseException], ...]:
    """What bad input raises from inside the library: shown as one line, exit status 2."""
    from fwm_gym.predict.llm.backend import BackendError

    # OSError covers missing files, unwritable folders and unreachable servers (ConnectionError);
    # ImportError a missing extra (its message names the pip command).
    return (ValueError, KeyError, OSError, ImportError, BackendError)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The ``fwm-gym`` parser and its subcommands' parsers, by name."""
    parser = _Parser(prog="fwm-gym", description=__doc__.split("\n\n")[1].replace("\n", " ") if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    _verbosity(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    parsers = {}
    for name, (add, _) in COMMANDS.items():
        parsers[name] = add(sub)
        _verbosity(parsers[name], top=False)
    return parser, parsers


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default: ``sys.argv[1:]``); the exit status.

    Bad input, and the ``ValueError`` (or missing file, unknown key, missing extra, model server
    error) that the library raises for it, end in one line on stderr and ``SystemExit(2)``.
    """
    parser, parsers = build_parser()
    args = parser.parse_args(argv)
    sub = parsers[args.command]
    with cli_logging(level_of(args.verbose, args.quiet)), _hub_bars(progress(args)):
        try:
            return COMMANDS[args.command][1](sub, args)
        except BrokenPipeError:  # the reader of the output has gone (fwm-gym ... | head): stop quietly
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # as Python's docs advise: no error at exit
            return 141
        except _user_errors() as exc:
            log.debug("the error's traceback:", exc_info=True)
            sub.exit(2, f"{sub.prog}: error: {_message(exc)}\n")
        except KeyboardInterrupt:
            print(f"{sub.prog}: interrupted", file=sys.stderr)
            return 130
    return 2  # pragma: no cover (sub.error exits)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
