"""The import rules of the package, read from the source (no import runs; issue 27): no import
cycle among proin_pyg's modules; the backends (``proin_pyg.nn.kernels``) are chosen in one place:
within ``proin_pyg.nn`` only ``proin_pyg.nn.proin`` imports them; nothing in ``proin_pyg.data``
imports ``proin_pyg.memory`` (how a run executes is handed to the data module, not imported by it)."""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
KERNELS = "proin_pyg.nn.kernels"
SELECTION_POINT = "proin_pyg.nn.proin"  #: the one module of nn/ outside nn/kernels/ that imports it


def _modules() -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package)."""
    out = {}
    for path in sorted((SRC / "proin_pyg").rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imports(name: str, modules: dict[str, tuple[Path, bool]]) -> set[str]:
    """The proin_pyg modules ``name`` imports anywhere in its file (function bodies and
    ``TYPE_CHECKING`` blocks included). ``from package import name`` counts as an import of the
    submodule where one of that name exists, else of the package; the parent packages that Python
    imports on the way are not counted."""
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


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, modules) for m in modules}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), or with a self-loop."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_import_graph_is_read():
    graph = _graph()
    assert {"proin_pyg.nn.interaction", "proin_pyg.nn.kernels.interaction", SELECTION_POINT} <= set(graph)
    assert "proin_pyg.nn.interaction" in graph["proin_pyg.nn.kernels.interaction"]  # twin -> layer
    assert KERNELS in graph[SELECTION_POINT]


def test_no_import_cycle_among_proin_pyg_modules():
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_nn_kernels_is_imported_within_nn_only_by_the_selection_point():
    graph = _graph()
    importers = {m for m, deps in graph.items()
                 if m.startswith("proin_pyg.nn") and not (m == KERNELS or m.startswith(KERNELS + "."))
                 and any(d == KERNELS or d.startswith(KERNELS + ".") for d in deps)}
    assert importers == {SELECTION_POINT}


def test_the_reference_layers_import_no_backend():
    graph = _graph()
    for layer in ("proin_pyg.nn.interaction", "proin_pyg.nn.laneconv", "proin_pyg.nn.encoders",
                  "proin_pyg.nn.heads", "proin_pyg.nn.mlp"):
        assert not any(d.startswith(KERNELS) for d in graph[layer]), layer


def test_the_data_modules_are_read():
    graph = _graph()
    assert "proin_pyg.data.scene_builder" in graph["proin_pyg.data.av1"]  # its builder uses the shared one
    assert "proin_pyg.files" in graph["proin_pyg.data.storage"]


def test_data_imports_nothing_from_memory():
    importers = sorted(m for m, deps in _graph().items()
                       if m.startswith("proin_pyg.data") and "proin_pyg.memory" in deps)
    assert importers == []
