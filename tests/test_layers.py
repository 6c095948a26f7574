"""The rooms' import rules, read from every module's AST (function-level imports included).

Layers, lowest first: a module may import its own package and any lower layer, never a higher
one, and packages of one layer do not import each other. ``config``, ``errors``, ``faults`` and
``registry`` import nothing of the library. No module-level import cycle, except a package
importing its own submodules (a registry's ``__init__`` loading the modules that register).
"""

import ast
from pathlib import Path

import pytest

import crest_train

ROOT = Path(crest_train.__file__).parent

LAYERS = [
    {"errors", "registry", "config", "faults"},
    {"envs"},
    {"tasks"},
    {"states"},
    {"policies"},
    {"datasets"},
    {"audit"},
    {"algos"},
    {"plugins", "provenance", "taskrun", "logging_wandb"},
    {"app", "compare", "train_offline"},
    {"cli"},
    {"__main__"},
]
RANK = {room: i for i, rooms in enumerate(LAYERS) for room in rooms}
STANDALONE = {"errors", "registry", "config", "faults"}


def _module(path: Path) -> str:
    parts = ("crest_train", *path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The crest_train modules a file imports (``from a import b``: ``a.b`` if it is one)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module.split(".")[0] == "crest_train":
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "crest_train")
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module(p): p for p in ROOT.rglob("*.py")}
    return {m: {i for i in _imports(p) if i in files and i != m} for m, p in files.items()}


GRAPH = _graph()


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_the_graph_sees_the_package():
    assert len(GRAPH) > 80 and "crest_train.app" in GRAPH
    assert "crest_train.taskrun" in GRAPH["crest_train.app"]  # edges are found
    assert all(_room(m) in RANK or _room(m) == "__init__" for m in GRAPH), sorted(
        {_room(m) for m in GRAPH} - set(RANK)
    )


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_import_from_a_higher_layer(module):
    mine = _room(module)
    if mine == "__init__":
        return
    bad = []
    for imported in GRAPH[module]:
        theirs = _room(imported)
        if theirs == "__init__" or theirs == mine:
            continue
        if mine in STANDALONE or RANK[theirs] >= RANK[mine]:
            bad.append(imported)
    assert not bad, f"{module} ({mine}, layer {RANK[mine]}) imports {sorted(bad)}"


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles():
    # A package importing its own submodules (registration) is not a cycle of rooms.
    graph = {m: {i for i in deps if not i.startswith(m + ".")} for m, deps in GRAPH.items()}
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]
