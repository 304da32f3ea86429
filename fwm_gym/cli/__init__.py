"""fwm-gym command line.

demo (an imagined cart-pole rollout, offline), collect, train and eval (the paper's
experiments), fidelity (the open-loop benchmark), finetune (a LoRA adapter of the embedded LLM), pretrain (the
foundation dynamics model, from scratch). Bad input is one line on stderr and exit
status 2; -v shows the traceback of such an error and the debug log, -q only warnings.

Each subcommand is a pair in :data:`COMMANDS`: a function adding its parser and one running it.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from fwm_gym.cli import collect, evaluate, fidelity, finetune, pretrain, train
from fwm_gym.cli import demo as demo_command
from fwm_gym.cli import dream as dream_command
from fwm_gym.cli import imagine as imagine_command
from fwm_gym.cli import spec as spec_command
from fwm_gym.cli.args import Command, Parser, hub_bars, message, progress, verbosity, version_text
from fwm_gym.demo import demo
from fwm_gym.log import cli_logging, level_of

__all__ = ["COMMANDS", "build_parser", "demo", "main", "progress"]

log = logging.getLogger(__name__)

COMMANDS: dict[str, Command] = {
    "demo": (demo_command.add, demo_command.run),
    "collect": (collect.add, collect.run),
    "train": (train.add, train.run),
    "eval": (evaluate.add, evaluate.run),
    "fidelity": (fidelity.add, fidelity.run),
    "finetune": (finetune.add, finetune.run),
    "pretrain": (pretrain.add, pretrain.run),
    "spec": (spec_command.add, spec_command.run),
    "imagine": (imagine_command.add, imagine_command.run),
    "dream": (dream_command.add, dream_command.run),
}
"""The subcommands: name -> (add its parser to the subparsers, run it on the parsed arguments).
Each lives in its own module of this package."""


def _user_errors() -> tuple[type[BaseException], ...]:
    """What bad input raises from inside the library: shown as one line, exit status 2."""
    from fwm_gym.predict.llm.backend import BackendError

    # OSError covers missing files, unwritable folders and unreachable servers (ConnectionError);
    # ImportError a missing extra (its message names the pip command).
    return (ValueError, KeyError, OSError, ImportError, BackendError)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The ``fwm-gym`` parser and its subcommands' parsers, by name."""
    parser = Parser(prog="fwm-gym", description=__doc__.split("\n\n")[1].replace("\n", " ") if __doc__ else None)
    parser.add_argument("--version", action="version", version=f"%(prog)s {version_text()}")
    verbosity(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    parsers = {}
    for name, (add, _) in COMMANDS.items():
        parsers[name] = add(sub)
        verbosity(parsers[name], top=False)
    return parser, parsers


def main(argv: list[str] | None = None) -> int:
    """Run the command line on ``argv`` (default: ``sys.argv[1:]``); the exit status.

    Bad input, and the ``ValueError`` (or missing file, unknown key, missing extra, model server
    error) that the library raises for it, end in one line on stderr and ``SystemExit(2)``.
    """
    parser, parsers = build_parser()
    args = parser.parse_args(argv)
    sub = parsers[args.command]
    with cli_logging(level_of(args.verbose, args.quiet)), hub_bars(progress(args)):
        try:
            return COMMANDS[args.command][1](sub, args)
        except BrokenPipeError:  # the reader of the output has gone (fwm-gym ... | head): stop quietly
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # as Python's docs advise: no error at exit
            return 141
        except _user_errors() as exc:
            log.debug("the error's traceback:", exc_info=True)
            sub.exit(2, f"{sub.prog}: error: {message(exc)}\n")
        except KeyboardInterrupt:
            print(f"{sub.prog}: interrupted", file=sys.stderr)
            return 130
    return 2  # pragma: no cover (sub.error exits)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
