"""The package's architecture as a test: no import cycle (imports inside functions included), and imports flow
one way, cli -> collection -> registration -> assignment, sampling, io."""

import ast
from pathlib import Path

import networkx as nx

PACKAGE = Path(__file__).resolve().parent.parent / "morphoalign"

#: Layers, top first: a module may import only from its own layer or the layers below it.
LAYERS = [
    {"morphoalign.cli", "morphoalign.__main__", "morphoalign"},
    {"morphoalign.report"},
    {"morphoalign.collection"},
    {"morphoalign.synthetic"},
    {"morphoalign.registration"},
    {"morphoalign.sampling"},
    {"morphoalign.assignment", "morphoalign.io"},
    {"morphoalign.errors"},
]


def _module(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, modules: set[str]) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for name in names:
            if name.startswith("morphoalign"):
                # the longest module the name is (or is inside)
                while name not in modules and "." in name:
                    name = name.rsplit(".", 1)[0]
                if name in modules:
                    found.add(name)
    return found


def _graph() -> nx.DiGraph:
    files = {_module(p): p for p in PACKAGE.rglob("*.py")}
    graph = nx.DiGraph()
    for module, path in files.items():
        graph.add_node(module)
        for target in _imports(path, set(files)):
            # a package's __init__ is imported with every module inside it: not an edge of its own
            if target != module and not module.startswith(target + "."):
                graph.add_edge(module, target)
    return graph


def _layer(module: str) -> int:
    for rank, layer in enumerate(LAYERS):
        if module in layer or any(module.startswith(top + ".") for top in layer if top != "morphoalign"):
            return rank
    raise AssertionError(f"{module} is in no layer")


def test_no_import_cycle():
    cycles = list(nx.simple_cycles(_graph()))
    assert cycles == [], cycles[:5]


def test_imports_flow_down_the_layers():
    upward = [(a, b) for a, b in _graph().edges if _layer(a) > _layer(b)]
    assert upward == []
