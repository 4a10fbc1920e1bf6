"""The package layers of the README's layout: no module imports from a layer above its own,
and the modules' import graph has no circle.

Every ``import`` and ``from ... import`` is read from the source (including imports inside
functions, which run later but still make the dependency), so an upward import fails here
before it becomes a cycle. The circle test reads the same imports twice: those that run when
the module is imported (its top level, ``if``/``try``/``with`` blocks included, ``if
TYPE_CHECKING:`` left out), and every import of the file, functions' lazy ones included; a
lazy import cannot fail half-way through an import, but a circle it closes is a circle all
the same, so neither graph may have one.
"""

from __future__ import annotations

import ast
from collections.abc import Collection, Iterable, Iterator, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Bottom first; a package may import its own layer's modules and anything below it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("tdarc_hil.base",),
    ("drivers",),
    ("tdarc_hil.model",),
    ("tdarc_hil.control", "sim_joints"),
    ("tdarc_hil.loop",),
    ("tdarc_hil.analysis",),
    ("tdarc_hil.telemetry",),
    ("tdarc_hil.service",),
    ("tdarc_hil.bench",),
    ("tdarc_hil.studies",),
    ("tdarc_hil.cli",),
)
_LAYER_OF = {pkg: i for i, pkgs in enumerate(LAYERS) for pkg in pkgs}
_TOP = {"tdarc_hil", "drivers", "sim_joints"}


def _package(module: str) -> str | None:
    """The layered package ``module`` belongs to (None for the top-level ``tdarc_hil``)."""
    for pkg in sorted(_LAYER_OF, key=len, reverse=True):
        if module == pkg or module.startswith(pkg + "."):
            return pkg
    return None


def _modules() -> list[tuple[str, Path]]:
    paths = [*ROOT.glob("tdarc_hil/**/*.py"), *ROOT.glob("drivers/**/*.py"),
             *ROOT.glob("sim_joints/**/*.py")]
    out = []
    for path in sorted(paths):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        out.append((name, path))
    return out


def _imports(path: Path) -> set[str]:
    return {m for m in _all_imports(path) if m.split(".")[0] in _TOP}


def _all_imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


def test_every_module_belongs_to_a_layer() -> None:
    loose = [name for name, _ in _modules()
             if _package(name) is None and name not in {"tdarc_hil", "tdarc_hil.__main__"}]
    assert loose == [], f"modules outside every layer of the README's layout: {loose}"


@pytest.mark.parametrize(("name", "path"), _modules(), ids=[n for n, _ in _modules()])
def test_no_import_from_a_layer_above(name: str, path: Path) -> None:
    own = _package(name)
    if own is None:
        return  # tdarc_hil/__init__.py and __main__.py sit outside the layers
    upward = sorted(m for m in _imports(path)
                    if (pkg := _package(m)) is not None and _LAYER_OF[pkg] > _LAYER_OF[own])
    assert upward == [], f"{name} (layer {_LAYER_OF[own]}) imports from above: {upward}"


@pytest.mark.parametrize(("top", "allowed"), [
    ("drivers", {"tdarc_hil.base", "drivers"}),
    ("sim_joints", {"tdarc_hil.base", "tdarc_hil.model", "drivers", "sim_joints"}),
])
def test_drivers_and_the_emulator_use_nothing_of_the_daemon(top: str, allowed: set[str]) -> None:
    for name, path in _modules():
        if name.split(".")[0] != top:
            continue
        used = {pkg for m in _imports(path) if (pkg := _package(m)) is not None}
        assert used <= allowed, f"{name} imports {sorted(used - allowed)}"


def _is_type_checking(test: ast.expr) -> bool:
    return ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
            or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _top_level(body: list[ast.stmt]) -> Iterator[ast.stmt]:
    """The statements that run when the module is imported (not in functions or classes'
    methods, not under ``if TYPE_CHECKING:``)."""
    for node in body:
        if isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                yield from _top_level(node.body)
                yield from _top_level(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody,
                          *(h.body for h in node.handlers)):
                yield from _top_level(block)
        elif isinstance(node, ast.With):
            yield from _top_level(node.body)
        else:
            yield node


def import_graph(lazy: bool) -> dict[str, set[str]]:
    """Each project module -> the project modules it imports (``from pkg import mod`` names
    ``pkg.mod`` where that is a module, else ``pkg``); only the top level unless ``lazy``."""
    modules = dict(_modules())
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        nodes: Iterable[ast.AST] = ast.walk(tree) if lazy else _top_level(tree.body)
        found: set[str] = set()
        for node in nodes:
            if isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.update(f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}"
                             in modules else node.module for alias in node.names)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def circles(graph: Mapping[str, Collection[str]]) -> list[list[str]]:
    """The import circles of ``graph``: its strongly connected parts of two or more modules
    (Tarjan's algorithm), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = [stack.pop()]
            while part[-1] != v:
                part.append(stack.pop())
            if len(part) > 1:
                found.append(sorted(part))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_circle_finder_finds_a_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": {"e"}}
    assert circles(graph) == [["a", "b", "c"], ["e", "e2"]]
    assert circles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("lazy", [False, True], ids=["module-level", "with-lazy-imports"])
def test_the_import_graph_has_no_circle(lazy: bool) -> None:
    graph = import_graph(lazy)
    assert len(graph) > 90 and sum(map(len, graph.values())) > 250  # it read the tree
    assert circles(graph) == []


def _test_modules() -> list[Path]:
    return sorted(p for p in (ROOT / "tests").rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("path", _test_modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_test_module_is_imported_by_another(path: Path) -> None:
    """What tests share lives in ``tests.helpers``; a test module is nobody's library."""
    borrowed = sorted(m for m in _all_imports(path)
                      if m.startswith("tests.") and m.rpartition(".")[2].startswith("test_"))
    assert borrowed == [], f"{path.relative_to(ROOT)} imports test module(s) {borrowed}"
