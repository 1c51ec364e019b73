"""The plug-in API (``hil.extend``, ``firmware_sim.extend``): the example plug-in needs
nothing else, reaches no private member of what it extends, and API 0.x's names warn.

Before, the example plug-in imported from 13 internal modules and used private members
of its base classes (``_dispatch``, ``_n_fresh``, ``_sim_time``, ``_wall_last_rx``,
``_integrate_to``, ``_advance_realtime``): a plug-in author had no contract to write to.
"""

from __future__ import annotations

import ast
import inspect
import textwrap
import warnings
from pathlib import Path

import can
import pytest
from conftest import ROOT

import firmware_sim.extend
import hil.extend
from firmware_sim.extend import BusNode
from hil.extend import JointIO

EXAMPLE = ROOT / "tests" / "plugin_example" / "hil_example"
PUBLIC = ("hil.extend", "firmware_sim.extend")


def _project_imports(tree: ast.Module) -> list[str]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append(node.module)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names]
    return [m for m in out if m.split(".")[0] in ("hil", "firmware_sim")]


def _own_names(tree: ast.Module) -> set[str]:
    """Every name the module defines: functions, classes, attributes it assigns (``+=``
    on an attribute reads it first: not a definition)."""
    own: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            own.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                for sub in ast.walk(t):
                    if isinstance(sub, ast.Attribute):
                        own.add(sub.attr)
                    elif isinstance(sub, ast.Name):
                        own.add(sub.id)
    return own


def private_uses(source: str) -> list[str]:
    """Private attributes (``_x``, not dunders) read that the module does not define."""
    tree = ast.parse(source)
    own = _own_names(tree)
    return sorted(
        {
            node.attr
            for node in ast.walk(tree)
            if isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and node.attr not in own
        }
    )


@pytest.mark.parametrize("module", sorted(p.name for p in EXAMPLE.glob("*.py")))
def test_the_example_imports_only_the_plugin_api(module: str) -> None:
    tree = ast.parse((EXAMPLE / module).read_text())
    bad = [m for m in _project_imports(tree) if m not in PUBLIC]
    assert not bad, f"{module} imports internal modules: {bad}"


def privates_of(cls: type) -> set[str]:
    """The private names (``_x``) of ``cls`` and its bases in the project: methods, and
    attributes their methods assign."""
    names: set[str] = set()
    for c in cls.__mro__:
        if c.__module__.split(".")[0] in ("hil", "firmware_sim"):
            tree = ast.parse(textwrap.dedent(inspect.getsource(c)))
            names |= {n for n in _own_names(tree) if n.startswith("_")}
    return {n for n in names if not n.startswith("__")}


def _api_class(name: str) -> type | None:
    for mod in (hil.extend, firmware_sim.extend):
        obj = getattr(mod, name, None)
        if inspect.isclass(obj):
            return obj
    return None


def private_touches(source: str) -> list[str]:
    """Private members of an API base class that a class of the module (deriving from
    it) reads, overrides or assigns."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.ClassDef):
            continue
        bases = [b.id for b in node.bases if isinstance(b, ast.Name)]
        theirs = set().union(*(privates_of(c) for b in bases if (c := _api_class(b))))
        body = ast.Module(body=node.body, type_ignores=[])
        mine = _own_names(body) | {n.attr for n in ast.walk(body) if isinstance(n, ast.Attribute)}
        out |= mine & theirs
    return sorted(out)


@pytest.mark.parametrize("module", sorted(p.name for p in EXAMPLE.glob("*.py")))
def test_the_example_reaches_no_private_member(module: str) -> None:
    src = (EXAMPLE / module).read_text()
    assert private_uses(src) == []
    assert private_touches(src) == []


def test_the_scan_sees_a_private_member() -> None:
    """Guard: the scan finds what the example once used (an override, a counter it set)."""
    src = "class N(BusNode):\n    def f(self):\n        self._sim_time += 1\n"
    assert private_uses(src) == ["_sim_time"]
    src = "class IO(JointIO):\n    def _dispatch(self, m):\n        self._n_fresh = 0\n"
    assert private_touches(src) == ["_n_fresh"]
    assert "_sim_time" in privates_of(BusNode) and "_n_fresh" in privates_of(JointIO)
    assert private_uses("class N:\n    def f(self):\n        self._x = 1\n        self._x\n") == []


def test_the_api_exports_what_it_lists() -> None:
    for mod in (hil.extend, firmware_sim.extend):
        assert all(hasattr(mod, name) for name in mod.__all__)
        assert mod.API_VERSION == (1, 0)
        assert not [n for n in mod.__all__ if n.startswith("_")]


def test_a_profile_s_api_0_frame_hook_still_works_and_warns() -> None:
    with pytest.warns(DeprecationWarning, match="_dispatch is deprecated.*on_frame"):

        class Old(JointIO):
            def _dispatch(self, msg: can.Message) -> None:
                self.got = msg

            def startup(self, timeout_s: float, enable: bool) -> None: ...
            def begin_cycle(self, cycle: int) -> None: ...
            def send_torques(self, tau: object, cycle: int) -> None: ...
            def enable(self, timeout_s: float) -> None: ...
            def disable(self, timeout_s: float) -> None: ...
            def reset(self, timeout_s: float) -> None: ...

    bus = can.Bus(interface="virtual", channel="plugin-api-old")
    try:
        io = Old(bus, 1)
        msg = can.Message(arbitration_id=1)
        io.on_frame(msg)
        assert io.got is msg
    finally:
        bus.shutdown()


def test_a_twin_s_api_0_names_still_work_and_warn() -> None:
    with pytest.warns(DeprecationWarning, match="_watchdogs is deprecated.*watchdogs"):

        class Old(BusNode):
            def _watchdogs(self) -> list[tuple[float, object]]:
                return [(1.0, "drive")]

            def boot(self) -> None: ...
            def handle(self, msg: can.Message) -> None: ...
            def timers(self, wall: float, received: bool) -> None: ...
            def poll_s(self) -> float:
                return 0.01

    node = Old.__new__(Old)
    assert list(node.watchdogs()) == [(1.0, "drive")]
    with pytest.warns(DeprecationWarning, match="BusNode._integrate_to is deprecated"):
        fn = node._integrate_to
    assert fn.__func__ is BusNode.integrate_to
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AttributeError):
            node._no_such_thing  # noqa: B018


def test_the_extending_guide_names_the_api() -> None:
    text = (ROOT / "docs" / "extending.md").read_text()
    assert "hil.extend" in text and "firmware_sim.extend" in text and "API_VERSION" in text


def test_every_public_module_is_a_file() -> None:
    for name in PUBLIC:
        assert (ROOT / Path(*name.split("."))).with_suffix(".py").is_file()
