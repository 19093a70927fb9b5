"""The import graph of the project's own modules: no cycle.

Every ``.py`` file under ``rfac_gym/``, ``policies/`` and ``eval/`` is parsed with :mod:`ast` (never imported) and
every import statement in it is an edge of the graph, wherever it is: at the top of the module, inside a function
(a lazy import is still an import) or inside a ``try``. ``importlib.import_module("name")`` and
``__import__("name")`` with a literal name count too. Only imports under ``if TYPE_CHECKING:`` are left out
(they never run).

How an import statement names a module:

* ``import a.b.c`` -> ``a.b.c`` (the deepest part that is one of the project's modules);
* ``from a.b import n`` -> ``a.b.n`` if that is a module (a submodule), else ``a.b`` (``n`` is an attribute of
  ``a.b``, so ``a.b`` runs: for a package that is its ``__init__``);
* relative imports are resolved against the importing module's package (``from . import x`` in
  ``policies/residual.py`` is ``policies.x`` or ``policies``);
* ``import policies`` is the package ``policies``, i.e. ``policies/__init__.py``.

The parent packages Python runs before a submodule (``eval`` before ``eval.harness``) are not edges: that is
how packages work, and a package's ``__init__`` importing its own submodules would otherwise always be a cycle.
A submodule importing its own package's ``__init__`` (``import policies`` in ``policies/residual.py``) *is*
an edge, and a cycle if that ``__init__`` imports the submodule back.

The layers (``rfac_gym`` <- ``policies`` <- ``eval``, nothing imports upward) are import-linter's ``layers``
contract in ``pyproject.toml`` (``[tool.importlinter]``), checked by ``.venv/bin/lint-imports`` in ``.ci/run``.
import-linter's own cycle contract (``acyclic_siblings``) does not see a cycle through a package's ``__init__``
(``rfac_gym`` <-> ``rfac_gym.model`` below), so the cycles are checked here.

The functions take the repository root, so the same check runs on any checkout.
"""

from __future__ import annotations

import ast
from pathlib import Path

#: The project's top-level packages.
LAYERS: tuple[str, ...] = ("rfac_gym", "policies", "eval")

ROOT = Path(__file__).resolve().parents[1]

#: (importing module, imported module) -> line numbers of the statements.
Graph = dict[str, dict[str, list[int]]]


def project_modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """Module name -> (file, is a package ``__init__``) for every ``.py`` file under the layer folders."""
    modules: dict[str, tuple[Path, bool]] = {}
    for top in LAYERS:
        base = root / top
        if not base.is_dir():
            continue
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(root)
            if any(part.startswith(".") or part == "__pycache__" for part in rel.parts):
                continue
            parts = list(rel.with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            name = ".".join(parts)
            # a package (folder with __init__.py) wins over a module of the same name, as in Python's finder
            if name in modules and modules[name][1] and not is_pkg:
                continue
            modules[name] = (path, is_pkg)
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST) -> list[ast.AST]:
    """Every import statement and literal ``import_module``/``__import__`` call, except under TYPE_CHECKING."""
    out: list[ast.AST] = []
    stack: list[ast.AST] = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            out.append(node)
        elif (
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else (f.id if isinstance(f, ast.Name) else "")
            if fname in ("import_module", "__import__") and not node.args[0].value.startswith("."):
                out.append(node)
        stack.extend(ast.iter_child_nodes(node))
    return out


def _deepest(name: str, modules: dict[str, tuple[Path, bool]]) -> str | None:
    """``name`` or its longest prefix that is a project module (None: not the project's)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def module_imports(name: str, modules: dict[str, tuple[Path, bool]]) -> dict[str, list[int]]:
    """Project modules imported by module ``name`` -> line numbers (self-references left out)."""
    path, is_pkg = modules[name]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = name if is_pkg else name.rpartition(".")[0]
    found: dict[str, list[int]] = {}

    def add(target: str | None, line: int) -> None:
        if target is not None and target != name:
            lines = found.setdefault(target, [])
            if line not in lines:
                lines.append(line)

    for node in _import_nodes(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(_deepest(alias.name, modules), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                pkg_parts = package.split(".") if package else []
                keep = len(pkg_parts) - (node.level - 1)
                if keep <= 0:
                    continue  # beyond the top-level package: not resolvable, not ours
                base = ".".join(pkg_parts[:keep] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                add(sub if alias.name != "*" and sub in modules else _deepest(base, modules), node.lineno)
        else:  # import_module("x.y") / __import__("x.y")
            add(_deepest(node.args[0].value, modules), node.lineno)
    return found


def import_graph(root: Path = ROOT) -> Graph:
    """The import graph of every project module under ``root``."""
    modules = project_modules(root)
    return {name: module_imports(name, modules) for name in modules}


def _shortest_cycle(graph: Graph, start: str, members: set[str]) -> list[str]:
    """The shortest path ``start -> ... -> start`` inside ``members`` (breadth first)."""
    prev: dict[str, str] = {}
    frontier = [start]
    last = None
    while frontier and last is None:
        nxt = []
        for v in frontier:
            if start in graph[v]:
                last = v
                break
            for w in sorted(graph[v]):
                if w in members and w != start and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    path = [start]
    v = last
    while v is not None and v != start:
        path.append(v)
        v = prev[v]
    return [start] + path[1:][::-1] + [start]


def find_cycles(graph: Graph) -> list[list[str]]:
    """The import cycles (``[a, b, ..., a]``): for every strongly connected component of more than one module,
    the shortest cycle through each of its modules (each cycle listed once, starting at its smallest name)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    components: list[list[str]] = []
    counter = 0
    for start in sorted(graph):  # iterative Tarjan
        if start in index:
            continue
        work = [(start, iter(sorted(graph.get(start, {}))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            advanced = False
            for w in it:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, {})))))
                    advanced = True
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    components.append(sorted(comp))
    cycles: set[tuple[str, ...]] = set()
    for comp in components:
        members = set(comp)
        for start in comp:  # the shortest cycle through every module of the component
            cycle = _shortest_cycle(graph, start, members)
            k = cycle.index(min(cycle[:-1]))  # the same cycle found from another start: one entry
            cycles.add(tuple(cycle[k:-1] + cycle[:k] + [cycle[k]]))
    return sorted(list(c) for c in cycles)


def describe_cycle(cycle: list[str], graph: Graph) -> str:
    """``a -> b (a line 12) -> a (b line 40)``."""
    out = cycle[0]
    for a, b in zip(cycle, cycle[1:]):
        lines = ", ".join(str(n) for n in graph[a][b])
        out += f" -> {b} ({a} line {lines})"
    return out


# -- tests -------------------------------------------------------------------------------------------------
def test_graph_covers_every_layer():
    graph = import_graph()
    for top in LAYERS:
        assert top in graph, f"{top}/__init__.py not found under {ROOT}"
    assert "eval.harness" in graph
    assert "policies" in graph["policies.classic"] or "policies.base" in graph["policies.classic"]


def test_no_import_cycle():
    graph = import_graph()
    cycles = find_cycles(graph)
    assert not cycles, "import cycle(s) among the project's modules:\n" + "\n".join(
        "  " + describe_cycle(c, graph) for c in cycles
    )


def test_resolution_and_cycle_detection(tmp_path):
    """The resolver on a small synthetic tree: lazy, relative, package and literal dynamic imports."""

    def write(rel: str, text: str) -> None:
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")

    write("rfac_gym/__init__.py", "from .model import M\n")
    write("rfac_gym/model.py", "import math\nM = 1\n")
    write("policies/__init__.py", "from .a import A\n")
    write("policies/a.py", "from rfac_gym import model\nA = 1\n")
    write("policies/b.py", "def f():\n    import policies\n")  # package import -> policies/__init__
    write("eval/__init__.py", "")
    write("eval/x.py", "from . import y\n")
    write("eval/y.py", "def g():\n    from .x import thing\n")  # lazy, relative: x <-> y
    write(
        "eval/z.py",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .x import T\n"
        "import importlib\nm = importlib.import_module('eval.sub.deep')\n",
    )
    write("eval/sub/__init__.py", "from ..y import g\n")
    write("eval/sub/deep.py", "from .. import x\n")
    graph = import_graph(tmp_path)
    assert set(graph["rfac_gym"]) == {"rfac_gym.model"}
    assert set(graph["policies.a"]) == {"rfac_gym.model"}
    assert set(graph["policies.b"]) == {"policies"}
    assert set(graph["eval.x"]) == {"eval.y"}
    assert set(graph["eval.y"]) == {"eval.x"}
    assert set(graph["eval.z"]) == {"eval.sub.deep"}  # TYPE_CHECKING left out
    assert set(graph["eval.sub"]) == {"eval.y"}
    assert set(graph["eval.sub.deep"]) == {"eval.x"}
    assert find_cycles(graph) == [["eval.x", "eval.y", "eval.x"]]
    assert "eval.x -> eval.y (eval.x line 1) -> eval.x (eval.y line 2)" == describe_cycle(
        ["eval.x", "eval.y", "eval.x"], graph
    )
    write("rfac_gym/model.py", "def f():\n    import rfac_gym\n")  # rfac_gym/__init__ <-> rfac_gym.model
    assert ["rfac_gym", "rfac_gym.model", "rfac_gym"] in find_cycles(import_graph(tmp_path))
