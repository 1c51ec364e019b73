"""The packages' import structure: no cycle, and a simulator that needs no host driver.

A cycle among module-level imports makes a module's meaning depend on which one is
imported first (a half-initialised module, a missing name, depending on the entry
point); ``firmware_sim`` importing a host driver module would let the twin share the
host's mistakes instead of checking them. Both are read from the source with
:mod:`ast`, so the test sees every import, including those never executed here.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import ROOT

PACKAGES = ("hil", "firmware_sim")

#: What of ``hil`` the simulator may import: the protocol layer, and the public
#: interfaces it validates or is handed. Type-only names must stay under TYPE_CHECKING.
SIM_MAY_IMPORT = (
    "hil.protocols",
    "hil.errors",
    "hil.config",
    "hil.plugins",
    "hil.transmission",  # the joint <-> motor mapping, pure math both sides share
)
SIM_MAY_IMPORT_FOR_TYPES = ("hil.runconfig", "hil.faults")


@dataclass(frozen=True)
class Import:
    importer: str
    target: str  # a module of the scanned packages
    line: int
    module_level: bool  # executed when the importer is imported
    type_only: bool  # under ``if TYPE_CHECKING:``


def module_names(root: Path, packages: Iterable[str]) -> dict[str, Path]:
    """Every module of ``packages`` under ``root``, by dotted name."""
    out: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _walk(
    nodes: list[ast.stmt], module_level: bool, type_only: bool
) -> Iterator[tuple[ast.Import | ast.ImportFrom, bool, bool]]:
    """Import statements with where they sit: function bodies run later, not at import."""
    for node in nodes:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, module_level, type_only
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield from _walk(node.body, False, type_only)
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            yield from _walk(node.body, module_level, True)
            yield from _walk(node.orelse, module_level, type_only)
        else:
            for field in ("body", "orelse", "finalbody", "handlers"):
                block = getattr(node, field, None)
                if isinstance(block, list):
                    inner = [s for s in block if isinstance(s, ast.stmt)]
                    inner += [s for h in block if isinstance(h, ast.excepthandler) for s in h.body]
                    yield from _walk(inner, module_level, type_only)


def _ancestors(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> list[Import]:
    """The scanned modules ``name`` imports, with the packages whose ``__init__`` that runs.

    Importing ``a.b.c`` first runs ``a`` and ``a.b``; the importer's own ancestors are
    already initialising when it runs, so they are not new edges.
    """
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    own = set(_ancestors(name))
    out: list[Import] = []
    for node, module_level, type_only in _walk(tree.body, True, False):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                stem = ".".join([*base, node.module] if node.module else base)
            else:
                stem = node.module or ""
            targets = [stem]
            targets += [f"{stem}.{a.name}" for a in node.names if f"{stem}.{a.name}" in modules]
        for t in targets:
            for m in [*_ancestors(t), t]:
                if m in modules and m != name and m not in own:
                    out.append(Import(name, m, node.lineno, module_level, type_only))
    return out


def import_graph(modules: dict[str, Path]) -> list[Import]:
    return [imp for name, path in modules.items() for imp in imports_of(name, path, modules)]


def cycles(edges: Iterable[Import]) -> list[list[str]]:
    """Each strongly connected set of modules (size > 1), as one cycle through it.

    Only imports that run at import time count: one under ``if TYPE_CHECKING:`` never
    runs, and one inside a function runs once every module is initialised. Those two are
    the sanctioned ways to break a cycle, so they are excluded here on purpose.
    """
    graph: dict[str, set[str]] = {}
    for e in edges:
        if e.module_level and not e.type_only:
            graph.setdefault(e.importer, set()).add(e.target)
            graph.setdefault(e.target, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strongconnect(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                found.append(_cycle_through(graph, set(scc)))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return found


def _cycle_through(graph: dict[str, set[str]], scc: set[str]) -> list[str]:
    """A shortest cycle from the first module of ``scc`` back to itself (breadth first)."""
    start = min(scc)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & scc):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError("a strongly connected set always has a cycle")


def forbidden_sim_imports(edges: Iterable[Import]) -> list[Import]:
    """``firmware_sim``'s imports of ``hil`` outside the allow-list (all of them count)."""

    def within(target: str, allowed: tuple[str, ...]) -> bool:
        return any(target == a or target.startswith(a + ".") for a in allowed)

    bad = []
    for e in edges:
        if e.importer.split(".")[0] != "firmware_sim" or e.target.split(".")[0] != "hil":
            continue
        if e.target == "hil" or within(e.target, SIM_MAY_IMPORT):
            continue  # "hil" itself: the package __init__ run on the way to hil.<x>
        if e.type_only and within(e.target, SIM_MAY_IMPORT_FOR_TYPES):
            continue
        bad.append(e)
    return bad


# --------------------------------------------------------------------------- the packages


@pytest.fixture(scope="module")
def edges() -> list[Import]:
    return import_graph(module_names(ROOT, PACKAGES))


def test_no_import_cycle(edges):
    found = cycles(edges)
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


#: The configuration layer: data and the generic loading, below every plug-in, model and
#: controller (their owners validate their parts, :mod:`hil.loaders`).
CONFIG_LAYER = ("hil.config", "hil.errors")


def test_the_configuration_layer_imports_nothing_above_it(edges):
    """Not even inside a function: a deferred import hid a cycle through the plug-in
    registry, the models and the controllers, back to the config they are read from."""
    bad = [
        e
        for e in edges
        if e.importer in CONFIG_LAYER and e.target not in CONFIG_LAYER and not e.type_only
    ]
    assert not bad, "; ".join(f"{e.importer} (line {e.line}) imports {e.target}" for e in bad)


def test_firmware_sim_imports_only_the_protocols_and_public_interfaces(edges):
    bad = forbidden_sim_imports(edges)
    assert not bad, "firmware_sim imports host modules: " + "; ".join(
        f"{e.importer} (line {e.line}) imports {e.target}"
        f"{' (TYPE_CHECKING)' if e.type_only else ''}"
        for e in bad
    )


def test_the_scan_sees_the_imports_it_checks(edges):
    """Guard against a scan that finds nothing and so passes: known imports are seen."""
    got = {(e.importer, e.target, e.module_level, e.type_only) for e in edges}
    assert ("firmware_sim.node", "hil.protocols.default", True, False) in got
    assert ("firmware_sim.node", "hil.plugins", True, True) in got  # under TYPE_CHECKING
    assert ("hil.drives.default", "hil.drives.base", True, False) in got  # relative import
    assert ("hil.telemetry.config", "hil.telemetry.zenoh_io", False, False) in got  # in a function


# --------------------------------------------------------------------------- the checker


def _package(tmp_path: Path, files: dict[str, str]) -> dict[str, Path]:
    for rel, text in files.items():
        p = tmp_path / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return module_names(tmp_path, {rel.split("/")[0] for rel in files})


def test_a_cycle_is_found_and_named(tmp_path):
    mods = _package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from .b import x\n",
            "pkg/b.py": "from pkg import c\nx = 1\n",
            "pkg/c.py": "import pkg.a\n",
            "pkg/d.py": "from . import a\n",  # imports into the cycle, is not in it
        },
    )
    assert cycles(import_graph(mods)) == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"]]


def test_a_cycle_through_a_package_init_is_found(tmp_path):
    """``from pkg.sub.m import x`` runs ``pkg/sub/__init__.py`` first: an edge of its own."""
    mods = _package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/core.py": "from pkg.sub.m import x\n",
            "pkg/sub/__init__.py": "from ..core import y\n",
            "pkg/sub/m.py": "x = 1\n",
        },
    )
    assert cycles(import_graph(mods)) == [["pkg.core", "pkg.sub", "pkg.core"]]


def test_deferred_imports_break_a_cycle(tmp_path):
    """Imports under TYPE_CHECKING or in a function are how cycles are broken: not counted."""
    mods = _package(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from . import b\n",
            "pkg/b.py": (
                "from typing import TYPE_CHECKING\n"
                "if TYPE_CHECKING:\n    from .a import A\n"
                "def f():\n    from . import a\n    return a\n"
            ),
            "pkg/c.py": "try:\n    from . import a\nexcept ImportError:\n    pass\n",
            "pkg/d.py": "class D:\n    from . import c\n",
        },
    )
    edges = import_graph(mods)
    assert cycles(edges) == []
    # ... but the scan saw them, and one more module-level edge closes the cycle.
    assert {(e.importer, e.target) for e in edges} >= {
        ("pkg.b", "pkg.a"),
        ("pkg.c", "pkg.a"),
        ("pkg.d", "pkg.c"),
    }
    (tmp_path / "pkg/a.py").write_text("from . import b\nfrom .d import D\n")
    (tmp_path / "pkg/c.py").write_text("from . import a\n")
    assert cycles(import_graph(mods)) == [["pkg.a", "pkg.d", "pkg.c", "pkg.a"]]


def test_a_simulator_importing_a_host_module_is_refused(tmp_path):
    mods = _package(
        tmp_path,
        {
            "hil/__init__.py": "",
            "hil/errors.py": "",
            "hil/runconfig.py": "",
            "hil/drives/__init__.py": "",
            "hil/drives/default.py": "",
            "hil/protocols/__init__.py": "",
            "hil/protocols/default.py": "",
            "firmware_sim/__init__.py": "",
            "firmware_sim/ok.py": (
                "from typing import TYPE_CHECKING\n"
                "from hil.protocols.default import X\nfrom hil.errors import E\n"
                "if TYPE_CHECKING:\n    from hil.runconfig import RunConfig\n"
            ),
            "firmware_sim/bad.py": (
                "from hil.runconfig import RunConfig\n"  # at run time: not a type-only use
                "def f():\n    from hil.drives.default import HilProtocolIO\n"
            ),
        },
    )
    bad = forbidden_sim_imports(import_graph(mods))
    assert [(e.importer, e.target, e.line) for e in bad] == [
        ("firmware_sim.bad", "hil.runconfig", 1),
        ("firmware_sim.bad", "hil.drives", 3),
        ("firmware_sim.bad", "hil.drives.default", 3),
    ]
