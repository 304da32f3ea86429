"""The package's shape, read from its source with ``ast``: no import circle, small modules, short functions.

Every import counts, also one inside a function or under ``if TYPE_CHECKING`` (a lazy import
that climbs back up a layer is still a circle in the design, even where it happens to run).
``from a import b`` is an edge to ``a.b`` where that is a module of the package, else to ``a``.
Importing a module also runs its parent packages' ``__init__``; those implicit edges are not
counted (as import-linter does not), so a package's ``__init__`` may re-export from its own
modules. The layers themselves are contracts in ``pyproject.toml`` (``[tool.importlinter]``,
checked by ``lint-imports`` in ``.ci/run``).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fwm_gym"
MAX_MODULE_LINES = 400
MAX_FUNCTION_LINES = 80


def module_name(path: Path, root: Path = PACKAGE) -> str:
    """``fwm_gym/predict/__init__.py`` -> ``fwm_gym.predict``, ``fwm_gym/world/spec.py`` -> ``fwm_gym.world.spec``."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(root: Path = PACKAGE) -> dict[str, Path]:
    """Every module of the package by dotted name."""
    return {module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def _imported(node: ast.Import | ast.ImportFrom, name: str, is_package: bool, mods: dict[str, Path]) -> list[str]:
    """The modules of the package that an import statement in module ``name`` imports.

    ``from a import b`` is ``a.b`` where that is a module, else ``a`` (``b`` a name in it); a
    name inside a module stands for the module."""
    if isinstance(node, ast.Import):
        wanted = [a.name for a in node.names]
    else:
        if node.level:
            base = name.split(".") if is_package else name.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        wanted = [f"{target}.{a.name}" if f"{target}.{a.name}" in mods else target for a in node.names]
    out = []
    for target in wanted:
        while target and target not in mods:
            target = target.rpartition(".")[0]
        if target and target != name:
            out.append(target)
    return out


def import_graph(root: Path = PACKAGE) -> dict[str, dict[str, int]]:
    """module -> {imported module of the package: the line of the first such import}."""
    mods = modules(root)
    graph: dict[str, dict[str, int]] = {}
    for name, path in mods.items():
        edges: dict[str, int] = {}
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _imported(node, name, path.name == "__init__.py", mods):
                    edges.setdefault(target, node.lineno)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(graph[w])))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    u = stack.pop()
                    on_stack.discard(u)
                    component.append(u)
                    if u == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def long_functions(path: Path, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, lines)`` of every function or method longer than ``limit``."""
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                qual = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    n = (child.end_lineno or child.lineno) - child.lineno + 1
                    if n > limit:
                        out.append((qual, child.lineno, n))
                visit(child, qual + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), str(path)), "")
    return out


def test_the_graph_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from pkg.sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("from . import b\n")
    (pkg / "sub" / "b.py").write_text("from ..a import f\nimport pkg.c\n")
    (pkg / "c.py").write_text("X = 1\n")
    graph = import_graph(pkg)
    assert graph["pkg.a"] == {"pkg.sub.b": 2}
    assert graph["pkg.sub"] == {"pkg.sub.b": 1}
    assert graph["pkg.sub.b"] == {"pkg.a": 1, "pkg.c": 2}
    assert cycles(graph) == [["pkg.a", "pkg.sub.b"]]
    (pkg / "a.py").write_text("def f():\n" + "    x = 1\n" * 81)
    assert long_functions(pkg / "a.py") == [("f", 1, 82)]


def test_no_import_circle():
    graph = import_graph()
    found = cycles(graph)
    lines = []
    for component in found:
        members = set(component)
        lines.append(" <-> ".join(component))
        lines += [f"    {m} imports {t} (line {n})" for m in component for t, n in sorted(graph[m].items()) if t in members]
    assert not found, "import circles in fwm_gym (every import counts, also inside functions):\n" + "\n".join(lines)


@pytest.mark.parametrize("name", sorted(modules()))
def test_module_is_at_most_400_lines(name):
    path = modules()[name]
    n = len(path.read_text().splitlines())
    assert n <= MAX_MODULE_LINES, f"{path.relative_to(PACKAGE.parent)} has {n} lines (at most {MAX_MODULE_LINES}): split it"


@pytest.mark.parametrize("name", sorted(modules()))
def test_functions_are_at_most_80_lines(name):
    path = modules()[name]
    found = long_functions(path)
    where = ", ".join(f"{q} (line {line}: {n} lines)" for q, line, n in found)
    assert not found, f"{path.relative_to(PACKAGE.parent)}: functions over {MAX_FUNCTION_LINES} lines: {where}"


def test_every_module_is_in_a_layer_of_the_import_contract():
    """A new module gets a place in ``[tool.importlinter]``'s layers (else lint-imports never checks
    it). Exempt: the root package and package ``__init__`` files that import nothing of the package
    (their modules are placed one by one, as ``fwm_gym.foundation``'s are)."""
    tomllib = pytest.importorskip("tomllib")
    config = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())
    (layers,) = [c["layers"] for c in config["tool"]["importlinter"]["contracts"] if c["type"] == "layers"]
    placed = [name.strip().strip("()") for layer in layers for name in re.split(r"[:|]", layer)]
    graph = import_graph()
    mods = modules()
    unplaced = [
        m
        for m in mods
        if m != PACKAGE.name and not any(m == p or m.startswith(p + ".") for p in placed) and not (mods[m].name == "__init__.py" and not graph[m])
    ]
    assert not unplaced, f"modules in no layer of pyproject.toml's [tool.importlinter] contract: {unplaced}"


def test_every_package_folder_goes_into_the_wheel():
    """``[tool.setuptools] packages`` names every folder of the package with an ``__init__.py``:
    an editable install finds any, a wheel ships only those listed (it once left out ``cli``,
    ``world`` and five more, so that an installed ``fwm-gym`` could not import)."""
    tomllib = pytest.importorskip("tomllib")
    listed = set(tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {".".join(p.parent.relative_to(PACKAGE.parent).parts) for p in PACKAGE.rglob("__init__.py")}
    assert folders <= listed, f"package folders missing from pyproject.toml's [tool.setuptools] packages: {sorted(folders - listed)}"


def test_the_flat_layouts_names_import_the_moved_modules_themselves():
    """``fwm_gym.wrapper`` (and every other name of the flat layout, submodules too) is the very
    module of its new place, not a second copy; the old files are gone."""
    import importlib

    from fwm_gym import _moved

    for old, new in _moved.MOVED.items():
        assert not (PACKAGE / f"{old}.py").exists() and not (PACKAGE / old).exists(), old
        module = importlib.import_module(f"fwm_gym.{old}")
        assert module is importlib.import_module(f"fwm_gym.{new}")
        assert module.__spec__.name == module.__name__ == f"fwm_gym.{new}"  # its own spec, not the alias's
    from fwm_gym.pipeline.segment.color import ColorSegmenter
    from fwm_gym.segment.color import ColorSegmenter as Old

    assert Old is ColorSegmenter
    assert _moved.new_name("fwm_gym.predict") is None and _moved.new_name("gymnasium.spec") is None
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("fwm_gym.no_such_module")
