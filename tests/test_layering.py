"""The import layering of ``engine/`` and ``hpso_addon/``, read statically from the source.

Every ``import``, anywhere in a file (function bodies included), counts, and so do imports
by name: ``importlib.import_module("a.b")`` / ``__import__("a.b")``, the add-on's
``engine_module("x")`` (= ``engine.x``), and any other string literal that is exactly the
dotted name of one of our modules (``engine/__main__.py``'s command table).  Only imports
under ``if TYPE_CHECKING:`` are left out: they never run.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("engine", "hpso_addon")
STDLIB = frozenset(sys.stdlib_module_names)

# What the Blender add-on may import from the engine (it starts the rest as a subprocess).
ADDON_ENGINE_API = frozenset({
    "engine.skeleton", "engine.wire", "engine.errors",
    "engine.fitting.smooth", "engine.fitting.model",
    "engine.io",  # the cloud readers (numpy only; plyfile optional)
})
ADDON_FORBIDDEN = ("numba", "mpi4py", "scipy")
CONTRACT = ("engine.skeleton", "engine.wire", "engine.errors")  # standard library only


# ----------------------------------------------------------------------------- the graph
def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every .py under the packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _walk(node: ast.AST):
    """ast.walk without the bodies of ``if TYPE_CHECKING:``."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for sub in child.orelse:
                yield sub
                yield from _walk(sub)
            continue
        yield child
        yield from _walk(child)


def _call_name(func: ast.expr) -> str:
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute):
        return func.attr
    return ""


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """Everything module ``name`` imports: our modules by dotted name, others by top name."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]

    def resolve(target: str) -> str:
        """A dotted name -> the longest known module prefix, or the external top name."""
        parts = target.split(".")
        if parts[0] not in PACKAGES:
            return parts[0]
        for k in range(len(parts), 0, -1):
            cand = ".".join(parts[:k])
            if cand in known:
                return cand
        return target  # one of ours that does not exist: keep it visible

    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                docstrings.add(id(body[0].value))
    out: set[str] = set()
    for node in _walk(tree):
        if isinstance(node, ast.Import):
            out.update(resolve(a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                up = node.level - 1
                if up > len(base) - 1:
                    out.add("<relative import above the top package>")
                    continue
                base = base[: len(base) - up]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                out.add(resolve(sub) if sub in known else resolve(mod))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            fn, lit = _call_name(node.func), node.args[0].value
            if fn in ("import_module", "__import__"):
                out.add(resolve(lit))
            elif fn == "engine_module":
                out.add(resolve(f"engine.{lit}"))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and id(node) not in docstrings and "." in node.value and node.value in known:
            out.add(node.value)
    out.discard(name)
    out.discard("__future__")
    return out


def build_graph() -> dict[str, set[str]]:
    files = module_files()
    known = set(files)
    return {name: imports_of(name, path, known) for name, path in files.items()}


GRAPH = build_graph()


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles: strongly connected components of more than one node (or a node
    importing itself), each sorted, among the graph's own nodes (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return sorted(out)


def edge_path(graph: dict[str, set[str]], cycle: list[str]) -> str:
    """One concrete circle through the component, 'a -> b -> ... -> a', for messages."""
    comp = set(cycle)
    start = cycle[0]
    prev = {start: None}
    todo = [start]
    while todo:
        v = todo.pop(0)
        for w in sorted(graph[v] & comp):
            if w == start:
                path = [v]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return " -> ".join(reversed(path)) + f" -> {start}"
            if w not in prev:
                prev[w] = v
                todo.append(w)
    return " -> ".join(cycle)


def loaded_by(graph: dict[str, set[str]], roots) -> set[str]:
    """Everything importing ``roots`` can load: imports, followed transitively, plus every
    parent package of a module (importing a.b.c runs a/__init__ and a/b/__init__)."""
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        v = todo.pop()
        if v in seen:
            continue
        seen.add(v)
        parts = v.split(".")
        todo += [".".join(parts[:k]) for k in range(1, len(parts))]
        todo += graph.get(v, ())
    return seen


def importers(graph, pred_target, pred_source=lambda s: True) -> list[str]:
    return sorted(f"{s} imports {t}" for s, ts in graph.items() if pred_source(s)
                  for t in ts if pred_target(t))


def under(prefix: str):
    return lambda m: m == prefix or m.startswith(prefix + ".")


# ----------------------------------------------------------------------------- self-checks
def test_cycle_finder_finds_a_made_up_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "x"}, "d": {"a"}, "e": {"e"}, "f": set()}
    assert find_cycles(graph) == [["a", "b", "c"], ["e"]]
    assert edge_path(graph, ["a", "b", "c"]) == "a -> b -> c -> a"
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) == []


def test_the_graph_reads_every_kind_of_import(tmp_path):
    src = tmp_path / "engine" / "fitting"
    src.mkdir(parents=True)
    (src / "mod.py").write_text(
        "import numpy as np\n"
        "from . import sib\n"
        "from .. import wire\n"
        "from ..io.x import thing\n"
        "def f():\n"
        "    import scipy.linalg\n"
        "    importlib.import_module('engine.cli.fit')\n"
        "TABLE = {'fit': 'engine.cli'}\n"
        "if TYPE_CHECKING:\n"
        "    import bpy\n", encoding="utf-8")
    known = {"engine", "engine.fitting", "engine.fitting.mod", "engine.fitting.sib",
             "engine.wire", "engine.io", "engine.io.x", "engine.cli", "engine.cli.fit"}
    got = imports_of("engine.fitting.mod", src / "mod.py", known)
    assert got == {"numpy", "engine.fitting.sib", "engine.wire", "engine.io.x", "scipy",
                   "engine.cli.fit", "engine.cli"}
    assert GRAPH["engine.fitting.cost"] >= {"engine.fitting.model", "numpy"}  # the real tree


# ----------------------------------------------------------------------------- the rules
def test_no_import_circles():
    cycles = find_cycles(GRAPH)
    assert not cycles, "import circles:\n" + "\n".join(edge_path(GRAPH, c) for c in cycles)


def test_engine_never_imports_blender_or_the_addon():
    bad = importers(GRAPH, lambda t: t == "bpy" or under("hpso_addon")(t), under("engine"))
    assert not bad, bad


def test_addon_imports_no_numba_mpi_or_scipy():
    bad = importers(GRAPH, lambda t: t in ADDON_FORBIDDEN, under("hpso_addon"))
    assert not bad, bad


def test_addon_imports_only_the_engine_api():
    bad = importers(GRAPH, lambda t: under("engine")(t) and t not in ADDON_ENGINE_API,
                    under("hpso_addon"))
    assert not bad, f"allowed: {sorted(ADDON_ENGINE_API)}; got {bad}"


def test_what_the_addon_loads_from_the_engine_needs_no_numba_mpi_or_scipy():
    engine_side = {t for s, ts in GRAPH.items() if under("hpso_addon")(s) for t in ts
                   if under("engine")(t)}
    loaded = loaded_by(GRAPH, engine_side)
    bad = sorted(f"{s} imports {t}" for s in loaded for t in GRAPH.get(s, ())
                 if t in ADDON_FORBIDDEN)
    assert not bad, bad


def test_contract_modules_import_only_the_standard_library():
    loaded = loaded_by(GRAPH, CONTRACT)
    bad = sorted(f"{s} imports {t}" for s in loaded for t in GRAPH.get(s, ())
                 if t not in STDLIB and t not in loaded)
    assert not bad, bad
    assert loaded & set(GRAPH) <= set(CONTRACT) | {"engine"}, sorted(loaded & set(GRAPH))


@pytest.mark.parametrize("layer, forbidden", [
    ("engine.fitting", ("engine.cli", "engine.evaluation", "engine.calibration", "engine.io")),
    ("engine.io", ("engine.fitting", "engine.evaluation", "engine.cli", "engine.calibration")),
])
def test_layers(layer, forbidden):
    bad = importers(GRAPH, lambda t: any(under(f)(t) for f in forbidden), under(layer))
    assert not bad, bad


def test_only_main_imports_the_cli():
    bad = importers(GRAPH, under("engine.cli"),
                    lambda s: s != "engine.__main__" and not under("engine.cli")(s))
    assert not bad, bad
