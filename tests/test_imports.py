"""Import hygiene of training/: no import cycle (module-level or inside functions), no private names across modules."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(package: Path) -> dict[str, set[str]]:
    """{module: the modules of ``package`` it imports}, from every import statement in it (module level, in
    functions, in classes), relative imports resolved; ``from pkg import name`` counts ``pkg.name`` when that is a
    module of the package, else ``pkg``."""
    root = package.parent
    paths = {_module_name(p, root): p for p in package.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in paths.items():
        here = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        edges: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in paths}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = here[: len(here) - (node.level - 1)]
                    base = ".".join([*parent, *([base] if base else [])])
                for a in node.names:
                    if f"{base}.{a.name}" in paths:
                        edges.add(f"{base}.{a.name}")
                    elif base in paths:
                        edges.add(base)
        edges.discard(module)
        graph[module] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (each holds an import cycle), sorted."""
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
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_cycle_finder_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text("def f():\n    from .. import a\n")  # back to a, inside a function
    (pkg / "c.py").write_text("import pkg.a\n")  # into the cycle, not part of it
    (pkg / "d.py").write_text("from . import c\nfrom pkg import e\n")
    (pkg / "e.py").write_text("class K:\n    def g(self):\n        import pkg.d\n")
    graph = import_graph(pkg)
    assert graph["pkg.sub.b"] == {"pkg.a"} and graph["pkg.d"] == {"pkg.c", "pkg.e"}
    assert cycles(graph) == [["pkg.a", "pkg.sub.b"], ["pkg.d", "pkg.e"]]


def test_training_has_no_import_cycle():
    graph = import_graph(ROOT / "training")
    assert "training.evaluation.evaluate" in graph and "training.__main__" in graph  # the package was found
    found = cycles(graph)
    assert found == [], f"import cycles in training/: {found}"


def test_evaluation_modules_import_no_private_names():
    bad = []
    for path in sorted((ROOT / "training" / "evaluation").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                bad += [f"{path.name}: {node.module}.{a.name}" for a in node.names if a.name.startswith("_")]
    assert bad == []
