"""What the subcommands share: the parser class whose errors are one line, argument types with
clear messages, the verbosity flags and the progress switch."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = [
    "Command",
    "Formatter",
    "Parser",
    "add_executor",
    "add_predictor_kwargs",
    "hub_bars",
    "int_at_least",
    "int_list",
    "json_object",
    "message",
    "name_list",
    "probability",
    "progress",
    "verbosity",
    "version_text",
]

Command = tuple[Callable[[Any], argparse.ArgumentParser], Callable[[argparse.ArgumentParser, argparse.Namespace], int]]
"""A subcommand: a function adding its parser to the subparsers, and one running it on the parsed arguments."""


class Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: ...)`` after the help of every option that has a real default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or action.default is argparse.SUPPRESS or action.required or not action.option_strings:
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr, exit status 2, and whose help
    shows the defaults (its subcommands' parsers are of the same class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", Formatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> Any:  # argparse's own prints the usage first
        one_line = " ".join(str(message).split())
        self.exit(2, f"{self.prog}: error: {one_line} (see {self.prog} --help)\n")


def int_at_least(low: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
        return value

    return parse


def probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {value}")
    return value


def int_list(text: str) -> list[int]:
    """``"1,2,4"`` -> ``[1, 2, 4]``, each >= 1."""
    parse = int_at_least(1)
    return [parse(v.strip()) for v in text.split(",")]


def name_list(choices: Sequence[str]) -> Callable[[str], list[str]]:
    def parse(text: str) -> list[str]:
        names = [v.strip() for v in text.split(",")]
        unknown = [n for n in names if n not in choices]
        if unknown:
            raise argparse.ArgumentTypeError(f"expected names among {', '.join(choices)}, got {', '.join(map(repr, unknown))}")
        return names

    return parse


def json_object(text: str) -> dict[str, Any]:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not valid JSON ({exc.msg} at character {exc.pos}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f'expected a JSON object such as \'{{"dtype": "float32"}}\', got {text!r}')
    return value


def add_predictor_kwargs(p: argparse.ArgumentParser, which: str = "the predictors built by name") -> None:
    p.add_argument(
        "--predictor-kwargs",
        type=json_object,
        default="{}",  # a string: parsed by json_object each time, so no dict is shared between runs
        metavar="JSON",
        help=f'keyword arguments of {which}, a JSON object, e.g. \'{{"sampling": {{"temperature": 0}}}}\' or '
        '\'{"base_url": "http://localhost:8000/v1"}\' for --predictor(s) http',
    )


def add_executor(p: argparse.ArgumentParser) -> None:
    """``--executor`` and ``--ray-address``: where the command's cells run (local processes, or
    tasks on a Ray cluster; :mod:`fwm_gym.experiments.executor`)."""
    p.add_argument(
        "--executor",
        choices=("local", "ray"),
        default="local",
        help="local: this process, or --jobs processes; ray: each cell a task on a Ray cluster (pip install 'fwm-gym[ray]'), the same results",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="the Ray cluster of --executor ray: auto (the one `ray start` runs here), HOST:6379, ray://HOST:10001 "
        "(default: RAY_ADDRESS, else the cluster `ray start` runs here, else a local Ray started for the command)",
    )


def verbosity(p: argparse.ArgumentParser, top: bool) -> None:
    # On the subcommands the defaults are SUPPRESS, so that they do not overwrite the main
    # parser's count: "fwm-gym -v eval" and "fwm-gym eval -v" both work.
    default = 0 if top else argparse.SUPPRESS
    p.add_argument("-v", "--verbose", action="count", default=default, help="more log output (debug records, tracebacks of errors)")
    p.add_argument("-q", "--quiet", action="count", default=default, help="less output (-q: no progress bars, log warnings only; -qq: errors only)")


def progress(args: argparse.Namespace) -> bool:
    """Whether a command shows its progress bars: not under ``-q``."""
    return not getattr(args, "quiet", 0)


@contextlib.contextmanager
def hub_bars(show: bool) -> Iterator[None]:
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


def version_text() -> str:
    """The installed package's version (the source tree's when it is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("fwm-gym")
    except PackageNotFoundError:  # run from a source tree that is not installed
        from fwm_gym import __version__

        return __version__


def message(exc: BaseException) -> str:
    """One line for an error raised by the library."""
    text = exc.args[0] if isinstance(exc, KeyError) and len(exc.args) == 1 else str(exc)
    text = " ".join(str(text).split()) or repr(exc)
    return text if isinstance(exc, ValueError) else f"{type(exc).__name__}: {text}"
