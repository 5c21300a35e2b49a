"""The package's modules import each other without cycles, deferred imports included.

A cycle hidden behind an import inside a function still ties the two modules together (each
needs the other to be understood, tested or replaced); the layering is: readers and physics
(config_reader, sizes, appearance, power, ...) below the model (mill), the model below the
solvers and jobs (steady_state, simulation, ocp, estimation), and the CLI on top.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("gtmms_casadi", "ocp", "estimation")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = path
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Modules of this project that ``name`` imports anywhere in its body."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = (".".join(package[:len(package) - node.level + 1]
                             + ([node.module] if node.module else []))
                    if node.level else (node.module or ""))
            candidates = [base] + [f"{base}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            candidates = [a.name for a in node.names]
        else:
            continue
        out.update(c for c in candidates if c in mods and c != name)
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_cycles():
    mods = _modules()
    graph = {name: _imports(name, path, mods) for name, path in mods.items()}
    cycles = _cycles(graph)
    described = ["; ".join(f"{m} -> {sorted(graph[m] & set(c))}" for m in c) for c in cycles]
    assert not cycles, "import cycles: " + " | ".join(described)


def test_the_check_sees_a_deferred_import(tmp_path):
    # the analysis must find an import inside a function (the kind that hid the old cycles)
    mods = _modules()
    path = tmp_path / "deferred.py"
    path.write_text("def f():\n    from .units.flowsheet import FlowsheetAssembly\n")
    deps = _imports("gtmms_casadi.deferred", path, mods)
    assert "gtmms_casadi.units.flowsheet" in deps
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]


#: The layers, lowest first: a module may import its own layer and those below, never above.
LAYERS = ("gtmms_casadi", "estimation", "ocp", "online")


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def _upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} -> {d}" for m, deps in graph.items() for d in deps
                  if _layer(d) > _layer(m))


def test_no_import_from_a_lower_to_a_higher_layer():
    """gtmms_casadi < estimation < ocp < online (issue 22).  A lower layer names the higher
    packages' modules (never imports them) in two places: the CLI's command modules
    (gtmms_casadi/cli.py, build_parser) and the sweep's job providers
    (gtmms_casadi/sweep/jobs.py, PROVIDERS), both loaded by name with importlib on use."""
    mods = {}
    for pkg in LAYERS:
        if (ROOT / pkg).is_dir():
            for path in (ROOT / pkg).rglob("*.py"):
                parts = path.relative_to(ROOT).with_suffix("").parts
                mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph = {name: _imports(name, path, mods) for name, path in mods.items()}
    bad = _upward_imports(graph)
    assert not bad, "imports from a lower to a higher layer: " + "; ".join(bad)


def test_the_layer_check_fails_on_an_upward_import():
    assert _upward_imports({"gtmms_casadi.x": {"ocp.y"}, "ocp.y": {"gtmms_casadi.x"}}) == [
        "gtmms_casadi.x -> ocp.y"]
