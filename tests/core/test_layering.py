"""The import graph of the source: no cycles, a runtime that stays lean and holds no tooling, arrows downward.

Read with ``ast`` from the source tree (mapped to installed module names the way
pyproject's ``package-dir`` maps them), so a cycle or a forbidden import fails here with
the modules named, not later as a half-initialised module on a robot. Imports inside
functions (lazy imports) count as edges everywhere except where a check says "at import
time"; imports under ``if TYPE_CHECKING:`` never run and never count.

The floors (docs/design.md §3):
- no import cycle between modules at import time, and none between packages counting lazy
  imports (a package is a subpackage of ``a4d_edge`` or a top-level module of it; ``__main__``
  modules are entry points nobody imports, so they are left out);
- the runtime reaches none of the workstation packages, and nothing the runtime imports
  at import time does either;
- the runtime holds no tooling: it imports neither the benches nor the fault campaign (nor
  the ``commands`` package), and every module under it is reached from its entry points
  (``python -m a4d_edge.runtime`` and the ``run`` command) through imports within it;
- only the tooling imports the tooling;
- the runtime, export and world never import ``a4d_edge.commands`` (the CLI helpers they
  share live in ``a4d_edge/cliutil.py`` and ``a4d_edge/model_args.py``);
- the evaluation harness never imports the discovery peer: what both need (labelled sets,
  learners, the few-shot harness) is ``a4d_edge.learning``, and their metrics ``a4d_edge.metrics``;
- the few-shot curves (``a4d-edge fewshot``, ``probe``, the report's acquisition section)
  draw and score through the one harness, ``a4d_edge/fewshot_harness.py``;
- balanced accuracy and the best constant guess are each defined once, in
  ``a4d_edge/metrics.py``;
- training imports the world and never the other way (the world's own commands render its
  folders), and no two training modules import each other;
- world folders have one reader, ``a4d_edge/world/folder.py``: only it names the markers
  file, and only the world's writers use its line parser.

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
NOT_FROM_RUNTIME = ("a4d_edge.train", "a4d_edge.world", "a4d_edge.discovery", "a4d_edge.learning", "a4d_edge.export")
# Tooling: the benches and the fault campaign run against the runtime, never inside it.
TOOLING = ("a4d_edge.bench", "a4d_edge.reliability")
COMMANDS = "a4d_edge.commands"
# Packages below the workstation commands: they may be imported by ``commands``, never the other way.
BELOW_COMMANDS = (RUNTIME, "a4d_edge.export", "a4d_edge.world")
# What ``a4d-edge run`` starts from: ``python -m a4d_edge.runtime`` and the command module.
RUNTIME_ENTRY_POINTS = ("a4d_edge.runtime.__main__", "a4d_edge.runtime.cli")
EVALUATION, DISCOVERY = "a4d_edge.evaluation", "a4d_edge.discovery"
# Figures every table, gate and curve reads the same way: one function each, in this module.
METRICS_MODULE = "a4d_edge.metrics"
SINGLE_DEFINITIONS = {"balanced_accuracy": "balanced_accuracy", "constant guess": "constant_guess"}
# The few-shot curves of `a4d-edge fewshot`, `a4d-edge probe` and the eval report: one protocol.
FEWSHOT_HARNESS = "a4d_edge.fewshot_harness"
FEWSHOT_CURVES = ("a4d_edge.discovery.fewshot", "a4d_edge.train.probe", "a4d_edge.evaluation.acquisition")
TRAIN, WORLD = "a4d_edge.train", "a4d_edge.world"
# World folders: one reader; the markers file is named there, and its line parser serves the writers only.
WORLD_READER = "a4d_edge.world.folder"
WORLD_WRITERS = ("a4d_edge.world.generate", "a4d_edge.world.pretrain_world")
MARKERS_FILE, WRITER_NAMES = "progress.jsonl", ("PROGRESS_FILE", "parse_markers")
# Cycles that exist today and are still to be untangled; a new one fails. An entry may go
# once its cycle is gone (the check asserts no cycle outside this list, not that these remain).
KNOWN_PACKAGE_CYCLES: list[set[str]] = []
KNOWN_MODULE_CYCLES = [
    # the config checks a source's kind against the registry lazily; the sources import the config's types
    {"a4d_edge.runtime.config", "a4d_edge.runtime.pipeline.sources"},
]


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


def within(mod: str, packages: str | tuple[str, ...]) -> bool:
    """``mod`` is one of ``packages`` or inside one of them."""
    return any(mod == p or mod.startswith(p + ".") for p in ((packages,) if isinstance(packages, str) else packages))


def strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Every group of two or more nodes that reach each other (Tarjan), each a set."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return groups


def package_of(mod: str, packages: set[str]) -> str:
    """``a4d_edge.discovery.console.app`` → ``a4d_edge.discovery``; a top-level module is its own package."""
    parts = mod.split(".")
    top = ".".join(parts[:2])
    return top if top in packages else mod


def package_graph() -> dict[str, set[str]]:
    """Imports between packages (lazy ones included), ``__main__`` entry points left out."""
    mods = source_modules()
    packages = {name for name, path in mods.items() if path.name == "__init__.py"}
    graph: dict[str, set[str]] = {}
    for mod, deps in import_graph(top_level=False).items():
        if mod.endswith(".__main__"):
            continue
        a = package_of(mod, packages)
        graph.setdefault(a, set()).update(b for b in (package_of(d, packages) for d in deps) if b != a)
    return graph


def _new_cycles(groups: list[set[str]], known: list[set[str]]) -> list[str]:
    return [" <-> ".join(sorted(g)) for g in groups if g not in known]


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


def test_lazy_imports_count_and_type_checking_imports_do_not():
    mods = source_modules()
    name = "a4d_edge.runtime.cli"
    lazy = imports_of(name, mods[name], mods, top_level=False)
    eager = imports_of(name, mods[name], mods, top_level=True)
    assert "a4d_edge.runtime.node" in lazy - eager  # imported inside _make_node only
    assert "a4d_edge.runtime.config" in lazy - eager  # also under TYPE_CHECKING, which is not counted
    assert strongly_connected({"a": {"b"}, "b": {"a", "c"}, "c": set(), "d": {"d"}}) == [{"a", "b"}]


def test_no_import_cycles_among_packages_counting_lazy_imports():
    new = _new_cycles(strongly_connected(package_graph()), KNOWN_PACKAGE_CYCLES)
    assert not new, "package import cycles (lazy imports count): " + "; ".join(new)


def test_no_new_module_cycles_counting_lazy_imports():
    graph = {m: d for m, d in import_graph(top_level=False).items() if not m.endswith(".__main__")}
    new = _new_cycles(strongly_connected(graph), KNOWN_MODULE_CYCLES)
    assert not new, "module import cycles (lazy imports count): " + "; ".join(new)


def test_the_runtime_holds_no_tooling_and_no_commands():
    graph = import_graph(top_level=False)
    offenders = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items()) if within(mod, RUNTIME)
                 for dep in sorted(deps) if within(dep, (*TOOLING, COMMANDS))]
    assert not offenders, "\n".join(offenders)


def test_every_runtime_module_is_what_run_executes():
    """Reached from the runtime's entry points through imports within the runtime (lazy ones count):
    a module nothing of ``a4d-edge run`` imports (a bench, a campaign, a script) belongs elsewhere."""
    graph = import_graph(top_level=False)
    runtime = {m for m in graph if within(m, RUNTIME)}
    seen, todo = set(), [RUNTIME, *RUNTIME_ENTRY_POINTS]
    assert set(todo) <= runtime
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo.extend(d for d in graph[m] if within(d, RUNTIME))
            todo.extend(p for p in (m.rsplit(".", i)[0] for i in range(1, m.count(".") + 1))
                        if within(p, RUNTIME))  # importing a.b.c runs a.b's __init__ first
    assert runtime <= seen, f"under a4d_edge.runtime but never run by a4d-edge run: {sorted(runtime - seen)}"


def test_only_the_tooling_imports_the_tooling():
    graph = import_graph(top_level=False)
    offenders = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items()) if not within(mod, TOOLING)
                 for dep in sorted(deps) if within(dep, TOOLING)]
    assert not offenders, "\n".join(offenders)


def test_runtime_export_and_world_never_import_the_commands():
    graph = import_graph(top_level=False)
    offenders = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items()) if within(mod, BELOW_COMMANDS)
                 for dep in sorted(deps) if within(dep, COMMANDS)]
    assert not offenders, "\n".join(offenders)


def test_the_evaluation_never_imports_the_discovery_peer():
    graph = import_graph(top_level=False)  # lazy imports count
    offenders = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items()) if within(mod, EVALUATION)
                 for dep in sorted(deps) if within(dep, DISCOVERY)]
    assert not offenders, "\n".join(offenders)


def function_definitions() -> dict[str, list[str]]:
    """Every function and method of the source by name → the modules defining one of that name."""
    out: dict[str, list[str]] = {}
    for mod, path in source_modules().items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.setdefault(node.name, []).append(mod)
    return out


def test_balanced_accuracy_and_the_constant_guess_are_defined_once():
    defs = function_definitions()
    for what, fn in SINGLE_DEFINITIONS.items():
        assert defs.get(fn) == [METRICS_MODULE], f"{what}: defined in {defs.get(fn)}, expected {METRICS_MODULE} only"
        # and no second function under a variant of the name (constant_guess_accuracy, _balanced_accuracy, ...)
        variants = {name: mods for name, mods in defs.items() if fn in name and name != fn}
        assert not variants, f"{what}: other functions named like it: {variants}"


def test_the_fewshot_curves_share_one_harness():
    graph = import_graph(top_level=False)
    missing = [m for m in FEWSHOT_CURVES if FEWSHOT_HARNESS not in graph[m]]
    assert not missing, f"few-shot curves not drawn through {FEWSHOT_HARNESS}: {missing}"


def test_training_sits_above_the_world_and_its_modules_import_one_way():
    graph = import_graph(top_level=False)  # lazy imports count
    upward = [f"{mod} imports {dep}" for mod, deps in sorted(graph.items()) if within(mod, WORLD)
              for dep in sorted(deps) if within(dep, TRAIN)]
    assert not upward, "\n".join(upward)
    train = {m: {d for d in deps if within(d, TRAIN)} for m, deps in graph.items() if within(m, TRAIN)}
    assert "a4d_edge.train.trainer" in train["a4d_edge.train.pretrain"]  # the check sees the one direction
    cycles = strongly_connected(train)
    assert not cycles, "training modules importing each other: " + "; ".join(" <-> ".join(sorted(c)) for c in cycles)


def _non_docstring_strings(tree: ast.Module) -> Iterator[str]:
    """Every string constant of ``tree`` except docstrings (a docstring may name a file it does not read)."""
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            yield node.value


def test_world_folders_have_one_reader():
    mods = source_modules()
    naming, parsing = [], []
    for mod, path in sorted(mods.items()):
        tree = ast.parse(path.read_text(), str(path))
        if mod != WORLD_READER and any(MARKERS_FILE in text for text in _non_docstring_strings(tree)):
            naming.append(mod)
        if mod not in (WORLD_READER, *WORLD_WRITERS):
            parsing += [f"{mod} imports {a.name}" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                        for a in node.names if a.name in WRITER_NAMES]
    assert not naming, f"{MARKERS_FILE} named outside {WORLD_READER}: {naming}"
    assert not parsing, "world markers parsed outside the reader and the writers:\n" + "\n".join(parsing)
    readers = [m for m, deps in import_graph(top_level=False).items() if WORLD_READER in deps]
    assert {"a4d_edge.train.pretrain", "a4d_edge.train.trainer", "a4d_edge.train.foundation", "a4d_edge.train.probe",
            "a4d_edge.world.oracle"} <= set(readers)
