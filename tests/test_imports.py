"""Import rules of ``proin_pyg.data``, read from the source (no import runs; issue 27): nothing in
data/ imports ``proin_pyg.memory`` (how a run executes is handed to the data module, not imported
by it), and the modules of data/ import each other without a cycle."""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
DATA = "proin_pyg.data"


def _package_modules() -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package), for every module of proin_pyg."""
    out = {}
    for path in sorted((SRC / "proin_pyg").rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imported(name: str, modules: dict[str, tuple[Path, bool]]) -> set[str]:
    """The proin_pyg modules ``name`` imports anywhere in its file (function bodies and
    ``TYPE_CHECKING`` blocks included). ``from package import name`` counts as an import of the
    submodule of that name where one exists, else of the package."""
    path, is_pkg = modules[name]
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
            for a in node.names:
                found.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
    return {m for m in found if m in modules and m != name}


def _in_data(name: str) -> bool:
    return name == DATA or name.startswith(DATA + ".")


def _data_graph() -> dict[str, set[str]]:
    """{module of data/: the proin_pyg modules it imports}."""
    modules = _package_modules()
    return {m: _imported(m, modules) for m in modules if _in_data(m)}


def _data_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle among the modules of ``graph`` (their imports outside it ignored), as
    the path [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        path.append(v)
        for w in sorted(graph[v] & graph.keys()):
            if state.get(w) == 1:
                return path[path.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        path.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_data_import_graph_is_read() -> None:
    graph = _data_graph()
    assert {"proin_pyg.data.datamodule", "proin_pyg.data.av1", "proin_pyg.data.scene_builder"} <= set(graph)
    assert "proin_pyg.data.scene_builder" in graph["proin_pyg.data.av1"]  # its builder uses the shared one
    assert "proin_pyg.files" in graph["proin_pyg.data.storage"]


def test_data_imports_nothing_from_memory() -> None:
    importers = sorted(m for m, deps in _data_graph().items() if "proin_pyg.memory" in deps)
    assert importers == []


def test_no_import_cycle_inside_data() -> None:
    assert _data_cycle(_data_graph()) is None


def test_the_data_cycle_finder_finds_a_cycle() -> None:
    graph = {"a": {"b"}, "b": {"c", "x"}, "c": {"a"}, "d": {"a"}}
    assert _data_cycle(graph) == ["a", "b", "c", "a"]
    assert _data_cycle({"a": {"b"}, "b": set()}) is None
