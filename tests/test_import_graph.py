"""The import graph of ``eventsae`` has no cycle.

Every import counts, the ones inside functions too (a deferred import hides a cycle from Python, not from a reader),
except those under ``if TYPE_CHECKING:``, which never run. A package's ``__init__`` importing its own submodules is
no cycle: Python imports a package before its submodules, so the edge from a submodule to its own packages is not
drawn; an import of ``a.b.c`` from outside ``a`` is an edge to ``a`` and ``a.b`` as well (their ``__init__`` runs).
A registry row's ``"package.module:name"`` reference (:mod:`eventsae.refs`: a built-in world, policy family or report
builder named by its registry) is not an import and not an edge: the registry lists its plugins without depending on
them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import eventsae

SRC = Path(eventsae.__file__).resolve().parent.parent


def modules(src: Path = SRC) -> dict[str, Path]:
    """{dotted module name: file} of every module of the package under ``src``."""
    out = {}
    for p in sorted((src / "eventsae").rglob("*.py")):
        parts = list(p.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imported_names(tree: ast.AST, name: str, is_package: bool) -> set[str]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip |= {id(n) for stmt in node.body for n in ast.walk(stmt)}
    names = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg = name.split(".") if is_package else name.split(".")[:-1]
                pkg = pkg[:len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names |= {base} | {f"{base}.{a.name}" for a in node.names}
    return names


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """{module: the package modules it imports} (an import of a name resolves to the longest module prefix)."""
    mods = modules(src)
    graph = {}
    for name, path in mods.items():
        targets = set()
        for imported in _imported_names(ast.parse(path.read_text()), name, path.name == "__init__.py"):
            while imported and imported not in mods:
                imported = imported.rpartition(".")[0]
            while imported:  # importing a.b.c runs a's and a.b's __init__ first, except the importer's own packages
                if imported != name and not name.startswith(imported + "."):
                    targets.add(imported)
                imported = imported.rpartition(".")[0]
        graph[name] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as [a, b, ..., a], or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    for start in sorted(graph):
        if state.get(start):
            continue
        stack = [(start, iter(sorted(graph[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
                continue
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if not state.get(nxt) and nxt in graph:
                state[nxt] = 1
                stack.append((nxt, iter(sorted(graph[nxt]))))
                path.append(nxt)
    return None


def test_the_import_graph_has_no_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_check_finds_a_planted_cycle(tmp_path):
    """The graph sees deferred imports and skips TYPE_CHECKING ones: a planted a -> b -> a through a function-local
    import is found; the same through a TYPE_CHECKING import is not."""
    pkg = tmp_path / "eventsae"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from eventsae import a\n")
    (pkg / "a.py").write_text("from eventsae.b import f\n")
    (pkg / "b.py").write_text("def f():\n    from eventsae.a import g\n")
    assert find_cycle(import_graph(tmp_path)) == ["eventsae.a", "eventsae.b", "eventsae.a"]
    (pkg / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from eventsae.a import g\n")
    assert find_cycle(import_graph(tmp_path)) is None
