"""The import graph of the source: no cycles at import time, and a runtime that stays lean.

Read with ``ast`` from the source tree (mapped to installed module names the way
pyproject's ``package-dir`` maps them), so a cycle or a forbidden import fails here with
the modules named, not later as a half-initialised module on a robot.

    .venv/bin/python -m pytest tests/core/test_layering.py -q     # the check on its own
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
RUNTIME = "a4d_edge.runtime"
# What the robot side must never reach: the workstation packages (torch, pybullet, onnx live there).
NOT_FROM_RUNTIME = ("a4d_edge.train", "a4d_edge.world", "a4d_edge.discovery", "a4d_edge.export")


def _package_dirs() -> dict[str, Path]:
    with open(ROOT / "pyproject.toml", "rb") as f:
        mapping = tomllib.load(f)["tool"]["setuptools"]["package-dir"]
    return {pkg: ROOT / src for pkg, src in mapping.items()}


def source_modules() -> dict[str, Path]:
    """Every module of the installed ``a4d_edge`` by its dotted name → its source file."""
    dirs = _package_dirs()
    mods: dict[str, Path] = {}
    for pkg, src in sorted(dirs.items(), key=lambda kv: kv[0].count(".")):
        for path in src.rglob("*.py"):
            rel = path.relative_to(src).with_suffix("")
            parts = [*pkg.split("."), *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            name = ".".join(parts)
            # a subpackage mapped elsewhere (a4d_edge.runtime → runtime/) wins over a same-named folder
            if not any(name.startswith(other + ".") or name == other for other in dirs
                       if other != pkg and other.startswith(pkg + ".") and dirs[other] != src):
                mods[name] = path
    return mods


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _statements(body: list[ast.stmt], top_level: bool) -> Iterator[ast.stmt]:
    """Statements that run when the module is imported (``top_level``) or all of them."""
    for node in body:
        yield node
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if not top_level:
                yield from _statements(node.body, top_level)
            continue
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            continue  # never runs
        for field in ("body", "orelse", "finalbody", "handlers"):
            children = getattr(node, field, None) or []
            for child in children:
                yield from _statements(child.body if isinstance(child, ast.ExceptHandler) else [child], top_level)


def imports_of(name: str, path: Path, modules: dict[str, Path], top_level: bool) -> set[str]:
    """The project modules ``name`` imports (at import time only, with ``top_level``)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in _statements(tree.body, top_level):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*base_parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            # `from pkg import mod` imports the module pkg.mod; `from mod import name` imports mod
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        found |= {t for t in targets if t in modules and t != name}
    return found


def import_graph(top_level: bool = True) -> dict[str, set[str]]:
    modules = source_modules()
    return {name: imports_of(name, path, modules, top_level) for name, path in modules.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as a list of modules (first repeated at the end), or None."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                cycle = visit(nxt)
                if cycle:
                    return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            cycle = visit(node)
            if cycle:
                return cycle
    return None


def test_the_source_is_mapped_like_the_installed_package():
    mods = source_modules()
    assert {"a4d_edge", "a4d_edge.contract", "a4d_edge.runtime", "a4d_edge.runtime.node",
            "a4d_edge.export.graph"} <= set(mods)
    assert mods["a4d_edge.runtime.node"] == ROOT / "runtime" / "node.py"


def test_the_cycle_finder_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_no_import_cycles_at_import_time():
    cycle = find_cycle(import_graph(top_level=True))
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_runtime_imports_nothing_from_the_workstation_packages():
    graph = import_graph(top_level=False)  # lazy imports inside functions count too
    offenders = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items())
                 if mod == RUNTIME or mod.startswith(RUNTIME + ".")
                 for dep in sorted(deps) if dep.startswith(NOT_FROM_RUNTIME)]
    assert not offenders, "\n".join(offenders)
    # and nothing the runtime reaches at import time, directly or through other modules, does either
    top = import_graph(top_level=True)
    seen, todo = set(), [m for m in top if m == RUNTIME or m.startswith(RUNTIME + ".")]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(top[m])
    assert not sorted(m for m in seen if m.startswith(NOT_FROM_RUNTIME))
