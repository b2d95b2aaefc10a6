"""The layering as a checked rule: the import graph of ``app/``, ``engine/`` and ``plugins/``.

The graph is read from the source with :mod:`ast` (nothing is imported): every ``import`` and
``from ... import`` statement, at module level or inside a function, except those under
``if TYPE_CHECKING:`` (they never run). Relative imports and absolute ``intus.`` imports are
resolved to the module files of the checkout (``app/`` is ``intus.app``, and so on). The rules:

* no import cycle among engine modules;
* ``app`` never imports ``plugins`` (predictors reach the GUI through their declarations only);
* ``engine`` never imports ``app`` or ``plugins``, nor Qt or VTK rendering;
* ``app/model`` (the application state) imports no Qt, no VTK and no widget module;
* nothing imports the bare top-level ``engine`` / ``app`` / ``plugins`` (always ``intus.``).
"""
from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "engine", "plugins")
BARE = ("engine", "app", "plugins")  # top-level names that must always be spelled intus.<name>
# Modules the engine must not import (a prefix match on the dotted name).
ENGINE_FORBIDDEN = ("PySide6", "shiboken6", "PyQt5", "PyQt6", "vtkmodules.vtkRendering",
                    "vtkmodules.vtkInteraction", "vtkmodules.qt")


@dataclass(frozen=True)
class Import:
    """One import statement's target: ``target`` the dotted module name as written and resolved
    (``intus.engine.x`` for intus modules), ``line`` where it is."""
    source: str
    target: str
    line: int


@dataclass
class Graph:
    """Modules of a source tree (dotted name -> file) and the imports each makes."""
    modules: dict[str, Path] = field(default_factory=dict)
    imports: list[Import] = field(default_factory=list)

    def edges(self) -> dict[str, set[str]]:
        """Internal edges: module -> the modules of the tree it imports."""
        out: dict[str, set[str]] = {m: set() for m in self.modules}
        for imp in self.imports:
            if imp.target in self.modules and imp.target != imp.source:
                out[imp.source].add(imp.target)
        return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_nodes(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement of a module (functions and classes included), skipping the body
    of ``if TYPE_CHECKING:`` (its ``else`` still runs)."""
    found: list[ast.Import | ast.ImportFrom] = []

    def visit(node: ast.AST) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.append(node)
            return
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


def _module_name(root: Path, path: Path) -> tuple[str, bool]:
    """``intus.<folder>.<...>`` for a source file, and whether it is a package ``__init__``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts = parts[:-1]
    return ".".join(["intus", *parts]), is_package


def _resolve(name: str, modules: dict[str, Path]) -> str:
    """The longest prefix of ``name`` that is a module of the tree (``intus.engine.x.Y`` ->
    ``intus.engine.x``), or ``name`` itself for a module from outside."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in modules:
            return candidate
    return name


def build_graph(root: Path, packages: tuple[str, ...] = PACKAGES) -> Graph:
    """The import graph of ``root/<package>/**.py`` for each package folder."""
    graph = Graph()
    parsed: list[tuple[str, bool, ast.AST]] = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            name, is_package = _module_name(root, path)
            graph.modules[name] = path
            parsed.append((name, is_package, ast.parse(path.read_text(encoding="utf-8"), str(path))))
    for name, is_package, tree in parsed:
        here = name if is_package else name.rpartition(".")[0]
        for node in _import_nodes(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    graph.imports.append(Import(name, _resolve(alias.name, graph.modules), node.lineno))
                continue
            if node.level:
                base = here.split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            for alias in node.names:  # `from pkg import sub` imports the submodule pkg.sub
                full = f"{stem}.{alias.name}"
                target = full if full in graph.modules else _resolve(stem, graph.modules)
                graph.imports.append(Import(name, target, node.lineno))
    return graph


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (``[a, b, ..., a]``) per strongly connected component with more than one
    module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:  # recursion depth is bounded by the module count
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strongconnect(w)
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
            if len(comp) > 1:
                components.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            strongconnect(v)
    cycles = []
    for comp in components:  # a concrete cycle through the component's first module (BFS)
        members = set(comp)
        start = comp[0]
        prev: dict[str, str] = {}
        queue = [start]
        found = None
        while queue and found is None:
            v = queue.pop(0)
            for w in sorted(edges[v] & members):
                if w == start:
                    found = v
                    break
                if w not in prev:
                    prev[w] = v
                    queue.append(w)
        path = [start]
        v = found
        while v != start:
            path.append(v)
            v = prev[v]
        cycles.append([start, *reversed(path[1:]), start])
    return sorted(cycles)


def _in(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


GRAPH = build_graph(ROOT)


def _where(imp: Import) -> str:
    return f"{GRAPH.modules[imp.source].relative_to(ROOT)}:{imp.line} imports {imp.target}"


def test_no_import_cycle_among_engine_modules():
    engine = {m: {t for t in ts if _in(t, "intus.engine")}
              for m, ts in GRAPH.edges().items() if _in(m, "intus.engine")}
    cycles = find_cycles(engine)
    assert not cycles, "import cycles among engine modules:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_app_never_imports_plugins():
    bad = [_where(i) for i in GRAPH.imports if _in(i.source, "intus.app") and _in(i.target, "intus.plugins")]
    assert not bad, "app imports plugins (go through the predictor protocol):\n" + "\n".join(bad)


def test_engine_imports_neither_app_plugins_nor_gui():
    bad = [_where(i) for i in GRAPH.imports if _in(i.source, "intus.engine") and (
        _in(i.target, "intus.app") or _in(i.target, "intus.plugins")
        or any(i.target.startswith(p) for p in ENGINE_FORBIDDEN))]
    assert not bad, "the engine must stay free of app, plugins, Qt and VTK rendering:\n" + "\n".join(bad)


def test_app_model_is_qt_free():
    """``app/model/`` holds the application state without Qt: it imports neither Qt nor VTK
    nor the app's widgets (only the engine and itself)."""
    bad = [_where(i) for i in GRAPH.imports if _in(i.source, "intus.app.model") and (
        any(i.target.startswith(p) for p in ("PySide6", "shiboken6", "PyQt5", "PyQt6", "vtk"))
        or (_in(i.target, "intus.app") and not _in(i.target, "intus.app.model")))]
    assert not bad, "app/model must stay Qt-free:\n" + "\n".join(bad)


def test_no_bare_top_level_package_imports():
    """``import engine`` would find another installed package of that name (or none, from a
    wheel): Intus' own modules are always ``intus.engine`` and so on, in tests and benchmarks
    too."""
    graph = build_graph(ROOT, PACKAGES + tuple(p for p in ("tests", "benchmarks", "scripts")
                                                 if (ROOT / p).is_dir()))
    bad = [f"{graph.modules[i.source].relative_to(ROOT)}:{i.line} imports {i.target}"
           for i in graph.imports if i.target.split(".")[0] in BARE]
    assert not bad, "bare top-level imports (write intus.engine, intus.app, intus.plugins):\n" + "\n".join(bad)


def test_graph_reader_on_a_small_tree(tmp_path):
    """The reader itself: relative and absolute imports resolved, imports in functions counted,
    ``TYPE_CHECKING`` imports skipped, a cycle reported as a path."""
    pkg = tmp_path / "engine"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from . import c\n")
    (pkg / "a.py").write_text("from .sub.c import thing\n")
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n"
                              "else:\n    import os\n")
    (pkg / "sub" / "c.py").write_text("def f():\n    from intus.engine.sub import d\n    import numpy.linalg\n")
    (pkg / "sub" / "d.py").write_text("from ..a import thing\n")
    graph = build_graph(tmp_path, ("engine",))
    edges = graph.edges()
    assert edges["intus.engine.a"] == {"intus.engine.sub.c"}
    assert edges["intus.engine.b"] == set()  # TYPE_CHECKING only
    assert {i.target for i in graph.imports if i.source == "intus.engine.b"} == {"typing", "os"}
    assert edges["intus.engine.sub.c"] == {"intus.engine.sub.d"}  # inside a function
    assert edges["intus.engine.sub"] == {"intus.engine.sub.c"}
    assert edges["intus.engine.sub.d"] == {"intus.engine.a"}
    assert find_cycles(edges) == [["intus.engine.a", "intus.engine.sub.c", "intus.engine.sub.d", "intus.engine.a"]]
    edges["intus.engine.sub.d"] = set()
    assert find_cycles(edges) == []
