"""The guide is checked, not trusted: its examples run, its links resolve, its commands are CI's.

Every fenced ``python`` block in ``README.md`` and under ``docs/`` carries a marker comment on the
line before it: ``<!-- test: run -->`` (executed here, in a fresh namespace and an empty working
folder), ``<!-- test: slow -->`` (executed by the slow test: the embedded LLM, training) or
``<!-- test: skip: why -->`` (not executable here, e.g. it needs a model server or a trained
adapter). A ``bash`` block marked ``<!-- test: cli -->`` is the paper's experiment pipeline
(``collect``, ``train`` for every m, ``eval``): its ``fwm-gym`` commands run at a tiny size.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MARKED = re.compile(r"<!-- test: (run|slow|cli|skip:[^>]*) -->\n```(\w+)\n(.*?)```", re.S)
FENCE = re.compile(r"^```(\w*)$", re.M)
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def pages() -> list[Path]:
    """The guide's Markdown files: the README and every page of the site."""
    return [README, *sorted(DOCS.rglob("*.md"))]


def blocks(kind: str) -> list[tuple[str, str]]:
    """``(id, code)`` of every block marked ``kind``, ``id`` being the page and line."""
    found = []
    for page in pages():
        text = page.read_text()
        for match in MARKED.finditer(text):
            if match.group(1) == kind:
                line = text[: match.start()].count("\n") + 2
                found.append((f"{page.relative_to(ROOT)}:{line}", match.group(3)))
    return found


def run_block(code: str, where: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    exec(compile(code, where, "exec"), {"__name__": "__docs__"})


def test_every_python_block_is_marked():
    unmarked = []
    for page in pages():
        text = page.read_text()
        marked = {m.start(2) - len("```") for m in MARKED.finditer(text)}
        for fence in FENCE.finditer(text):
            starts_block = text[: fence.start()].count("```") % 2 == 0
            if fence.group(1) == "python" and starts_block and fence.start() not in marked:
                unmarked.append(f"{page.relative_to(ROOT)}:{text[: fence.start()].count(chr(10)) + 1}")
    assert not unmarked, f"python blocks without a '<!-- test: ... -->' marker: {unmarked}"


@pytest.mark.parametrize(("where", "code"), blocks("run"), ids=[w for w, _ in blocks("run")])
def test_docs_example_runs(where, code, tmp_path, monkeypatch):
    run_block(code, where, tmp_path, monkeypatch)


@pytest.mark.slow
@pytest.mark.parametrize(("where", "code"), blocks("slow"), ids=[w for w, _ in blocks("slow")])
def test_slow_docs_example_runs(where, code, tmp_path, monkeypatch):
    run_block(code, where, tmp_path, monkeypatch)


def test_every_link_resolves():
    broken = []
    for page in pages():
        for target in LINK.findall(page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert not broken, broken


def test_the_site_navigation_names_existing_pages():
    nav = re.findall(r":\s*([\w/.-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    assert nav and [p for p in nav if not (DOCS / p).exists()] == []


def test_the_readme_is_short_and_its_commands_are_cis():
    lines = README.read_text().splitlines()
    assert len(lines) <= 200
    first_block = README.read_text().split("```bash\n", 1)[1].split("```", 1)[0].splitlines()
    demo, tests = first_block
    # CI runs it with pip's -q (quiet) flag, nothing else changed.
    ci = [line.replace("pip install -q ", "pip install ") for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert tests in ci, "the README's test command must be the line that .ci/run runs"
    assert tests.endswith("python -m pytest") and demo.endswith("pip install -e . && fwm-gym demo")
    assert demo.split(" && ")[0] == tests.split(" && ")[0]  # the same pinned torch
    from fwm_gym.cli import COMMANDS

    assert "demo" in COMMANDS


def test_the_command_line_page_names_every_subcommand():
    from fwm_gym.cli import COMMANDS

    page = (DOCS / "guide" / "cli.md").read_text()
    assert [name for name in COMMANDS if f"`fwm-gym {name}`" not in page] == []


def test_the_docs_build_runs_in_ci():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "mkdocs build --strict" in ci and re.search(r'pip install -q -e "\.\[[^"]*docs[^"]*\]"', ci)


# The paper's pipeline on the evaluate how-to: only the sizes shrink, every other flag is the page's.
TINY = {("collect", "--sequences"): "4", ("collect", "--k"): "3", ("eval", "--sequences"): "2", ("eval", "--k"): "2"}


def cli_commands() -> list[list[str]]:
    """The ``fwm-gym`` commands of the block marked ``cli``, shell loops expanded."""
    ((_, block),) = blocks("cli")
    lines = [line.split("  #")[0].rstrip() for line in block.replace("\\\n", " ").splitlines()]
    commands: list[str] = []
    loop: tuple[str, list[str], list[str]] | None = None
    for line in filter(None, (x.strip() for x in lines)):
        if m := re.fullmatch(r"for (\w+) in (.+); do", line):
            loop = (m.group(1), m.group(2).split(), [])
        elif line == "done" and loop is not None:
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


def test_the_pipeline_trains_every_m_that_it_evaluates():
    commands = cli_commands()
    trained = {c[c.index("--out") + 1] for c in commands if c[1] == "train"}
    (evaluate,) = [c for c in commands if c[1] == "eval"]
    template = re.search(r"lstm:([^,\"]+)", evaluate[evaluate.index("--predictors") + 1]).group(1)
    ms = evaluate[evaluate.index("--m") + 1].split(",")
    assert {template.format(m=m) for m in ms} <= trained


@pytest.mark.slow
def test_the_pipeline_runs_as_written(tmp_path, monkeypatch):
    from fwm_gym.cli import main

    monkeypatch.chdir(tmp_path)
    commands = cli_commands()
    assert [c[1] for c in commands] == ["collect", "train", "train", "train", "train", "eval"]
    for argv in commands:
        assert main(tiny(argv)) == 0, argv
    table = (tmp_path / "results" / "cartpole" / "results.md").read_text()
    for m in (1, 2, 4, 8):
        assert f"| llm | {m} | all | 2 | 2 |" in table and f"| lstm:models/cartpole_lstm_m{{m}}.pt | {m} | all | 2 | 2 |" in table
