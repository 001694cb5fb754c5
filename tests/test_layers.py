"""The layers point down and no module imports its importer: an import graph of the library
(``sim_world``, ``policies``, ``scalecomm_ros``) read from the source, function-level imports
included (a local import is still a dependency; the cycles issue 12 removed ran through them)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim_world", "policies", "scalecomm_ros")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _import_nodes(tree: ast.Module):
    """Every import statement of a module, except those of its ``if __name__ == "__main__":``
    block (an entry point that nothing imports, so not a dependency)."""
    main_blocks = [
        n
        for n in tree.body
        if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test) and "__name__" in
        ast.unparse(n.test)
    ]  # fmt: skip
    skipped = {id(n) for block in main_blocks for n in ast.walk(block)}
    return [n for n in ast.walk(tree) if id(n) not in skipped]


def _imported(node: ast.AST, module: str, is_package: bool) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom):
        base = node.module or ""
        if node.level:
            anchor = module.split(".")
            anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
            base = ".".join([*anchor, base] if base else anchor)
        return [base] + [f"{base}.{alias.name}" for alias in node.names]
    return []


def import_graph() -> dict[str, set[str]]:
    """module -> the library modules it imports (the longest existing name of each import)."""
    modules = _modules()
    graph = {}
    for module, path in modules.items():
        deps = set()
        for node in _import_nodes(ast.parse(path.read_text())):
            for name in _imported(node, module, path.name == "__init__.py"):
                parts = name.split(".")
                while parts and ".".join(parts) not in modules:
                    parts.pop()
                if parts and ".".join(parts) != module:
                    deps.add(".".join(parts))
        graph[module] = deps
    return graph


def _reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), list(graph.get(start, ()))
    while todo:
        v = todo.pop()
        if v not in seen:
            seen.add(v)
            todo.extend(graph.get(v, ()))
    return seen


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import each other, directly or through others."""
    reach = {v: _reachable(graph, v) for v in graph}
    groups = {tuple(sorted({v} | {w for w in reach[v] if v in reach[w]})) for v in graph}
    return sorted(list(g) for g in groups if len(g) > 1)


def _third_party(package: str) -> dict[str, list[str]]:
    """Library modules of ``package`` -> the top-level third-party/library names they import."""
    out = {}
    for module, path in _modules().items():
        if not module.startswith(package):
            continue
        tops = set()
        for node in ast.walk(ast.parse(path.read_text())):
            tops |= {n.split(".")[0] for n in _imported(node, module, path.name == "__init__.py")}
        out[module] = sorted(tops)
    return out


def test_the_checker_sees_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_holds_local_imports():
    graph = import_graph()
    # policies.trainer imports the Ray rollouts only inside train
    assert "policies.rollout_workers" in graph["policies.trainer"]


def test_no_import_cycles_in_the_library():
    assert cycles(import_graph()) == []


def test_layers_point_down():
    sim = _third_party("sim_world")
    assert not [m for m, tops in sim.items() if {"torch", "rclpy", "policies"} & set(tops)]
    assert not [
        m
        for m, tops in _third_party("policies").items()
        if {"rclpy", "scalecomm_ros", "scalecomm_msgs"} & set(tops)
    ]


def test_no_code_switches_the_matplotlib_backend_or_uses_pyplot():
    """Figures are ``matplotlib.figure.Figure`` objects with their own canvas: nothing the
    library or a benchmark does changes the backend or the pyplot state of whoever imports it."""
    found = []
    for folder in (*PACKAGES, "bench", "tools"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = _imported(node, "", False)
                called = isinstance(node, ast.Call) and ast.unparse(node.func) == "matplotlib.use"
                if called or any(n.startswith("matplotlib.pyplot") for n in names):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert found == []
