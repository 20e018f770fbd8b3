"""The package's import graph has no cycles: module-level and function-level imports alike,
read with ``ast`` (no arrow runs back up)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in sorted((SRC / "stdloc").rglob("*.py"))}


def _imports(name: str, path: Path) -> set[str]:
    """The stdloc modules ``name`` imports anywhere in its file (packages count as their
    ``__init__``; ``from pkg import mod`` counts as ``pkg.mod`` when that is a module)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "stdloc")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "stdloc":
                continue
            subs = {f"{mod}.{a.name}" for a in node.names} & set(MODULES)
            out.update(subs or {mod})
            if subs and len(subs) < len(node.names):
                out.add(mod)
    return {m for m in out if m in MODULES and m != name}


def _graph() -> dict[str, set[str]]:
    return {name: _imports(name, path) for name, path in MODULES.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_cycles() -> None:
    graph = _graph()
    assert len(graph) > 50 and graph["stdloc.localize.localizer"]
    assert _cycles(graph) == []


def test_the_cycle_check_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_localization_does_not_import_training_code() -> None:
    """A map's user (the localizer, the service) needs none of the mapping stages."""
    graph = _graph()
    for user in ("stdloc.localize", "stdloc.service"):
        for name, deps in graph.items():
            if name == user or name.startswith(user + "."):
                assert not {d for d in deps if d.startswith("stdloc.mapping")}, (name, deps)
