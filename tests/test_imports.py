"""The layering of the project, checked on the source: no import circle, no upward import.

Every ``import`` statement anywhere in a module counts (also inside functions and under
``TYPE_CHECKING``): a lazy import that dodges a circle is still a circle in the design.

Layers, lowest first: ``backend`` (the library) < ``app.viewer`` (the 3D view and its palette)
< ``app.services`` (the dashboard's state, no web code) < ``app.server`` (routes) and the CLI.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("backend", "app")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(p)] = p
    return out


def _resolve(mod: str, is_pkg: bool, level: int, name: str | None) -> str:
    if level == 0:
        return name or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (a ``from pkg import sub`` counts as importing pkg.sub)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(mod, is_pkg, node.level, node.module)
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                # the longest project module that the name denotes (a.b.c -> a.b when c is a function)
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    deps.add(t)
        graph[mod] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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


def _in(mod: str, pkg: str) -> bool:
    return mod == pkg or mod.startswith(pkg + ".")


FORBIDDEN = [
    ("backend", "app", "the library never imports the application"),
    ("app.viewer", "app.services", "the viewer is below the services"),
    ("app.viewer", "app.server", "the viewer never imports web code"),
    ("app.services", "app.server", "services never import the server"),
    ("app.services", "app.commands", "services never import the CLI"),
]


def test_graph_sees_the_project():
    g = import_graph()
    assert "backend" in g and "app.cli" in g
    assert any(_in(d, "backend") for d in g["app.cli"] | set().union(*(g[m] for m in g if _in(m, "app.commands"))))


def test_no_import_circle():
    cycles = _cycles(import_graph())
    assert not cycles, "import circles: " + "; ".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("lower,upper,why", FORBIDDEN)
def test_no_upward_import(lower, upper, why):
    bad = sorted(f"{m} imports {d}" for m, deps in import_graph().items() if _in(m, lower)
                 for d in deps if _in(d, upper))
    assert not bad, f"{why}: " + ", ".join(bad)


def test_checker_finds_a_circle_and_an_upward_import(tmp_path):
    """The checks above can fail: a two-module circle and a backend -> app edge are found."""
    g = {"backend.a": {"backend.b"}, "backend.b": {"backend.a", "app.x"}, "app.x": set()}
    assert _cycles(g) == [["backend.a", "backend.b"]]
    assert [d for m, deps in g.items() if _in(m, "backend") for d in deps if _in(d, "app")] == ["app.x"]
