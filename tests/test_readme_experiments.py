"""The README's Experiments snippet runs as written (at a tiny size): collect, train for every
m, then the whole eval path (the embedded LLM included) on the grid it names."""

import re
import shlex
from pathlib import Path

import pytest

from fwm_gym.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
# Only the sizes shrink; every other flag is the README's.
TINY = {("collect", "--sequences"): "4", ("collect", "--k"): "3", ("eval", "--sequences"): "2", ("eval", "--k"): "2"}


def snippet_commands() -> list[list[str]]:
    """The ``fwm-gym`` commands of the Experiments section's first bash block, loops expanded."""
    section = README.read_text().split("## Experiments", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    lines = [line.split("  #")[0].rstrip() for line in block.replace("\\\n", " ").splitlines()]
    commands, loop = [], None
    for line in filter(None, (x.strip() for x in lines)):
        if m := re.fullmatch(r"for (\w+) in (.+); do", line):
            loop = (m.group(1), m.group(2).split(), [])
        elif line == "done":
            var, values, body = loop
            commands += [re.sub(rf"\${{?{var}}}?", v, cmd) for v in values for cmd in body]
            loop = None
        elif loop is not None:
            loop[2].append(line)
        else:
            commands.append(line)
    return [shlex.split(c) for c in commands if c.startswith("fwm-gym ")]


def tiny(argv: list[str]) -> list[str]:
    argv = list(argv[1:])
    for i, arg in enumerate(argv[:-1]):
        if (argv[0], arg) in TINY:
            argv[i + 1] = TINY[(argv[0], arg)]
    return argv + (["--epochs", "1"] if argv[0] == "train" else [])


def test_the_snippet_trains_every_m_that_it_evaluates():
    commands = snippet_commands()
    trained = {c[c.index("--out") + 1] for c in commands if c[1] == "train"}
    (evaluate,) = [c for c in commands if c[1] == "eval"]
    template = re.search(r"lstm:([^,\"]+)", evaluate[evaluate.index("--predictors") + 1]).group(1)
    ms = evaluate[evaluate.index("--m") + 1].split(",")
    assert {template.format(m=m) for m in ms} <= trained


@pytest.mark.slow
def test_the_readme_experiments_snippet_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    commands = snippet_commands()
    assert [c[1] for c in commands] == ["collect", "train", "train", "train", "train", "eval"]
    for argv in commands:
        assert main(tiny(argv)) == 0, argv
    table = (tmp_path / "results" / "cartpole" / "results.md").read_text()
    for m in (1, 2, 4, 8):
        assert f"| llm | {m} | all | 2 | 2 |" in table and f"| lstm:models/cartpole_lstm_m{{m}}.pt | {m} | all | 2 | 2 |" in table
