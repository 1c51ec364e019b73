"""Every way out of :func:`hil.rig.run` leaves the drives disabled, the loop thread ended.

Start-up that fails or is interrupted after ENABLE went out once closed the bus with the
drives that did enable still ENABLED (the loop that disables them did not exist yet); an
exception in the main thread's wait (a status line that cannot be written) once returned
with the loop thread still sending SYNC and torque beside the shutdown.
"""

from __future__ import annotations

import io
import os
import signal
import threading
from typing import Any

import pytest
from can_helpers import demo_config

from hil.errors import StartupError
from hil.rig import preflight, run


def _watch(box: dict[str, Any], on_enable: Any, before: bool = False) -> Any:
    """A sim hook: the commands each drive node takes, its drives' states as the rig ends;
    ``on_enable(node)`` as ENABLE arrives (``before`` the node acts on it, or after)."""

    def hook(node: Any) -> None:
        box.setdefault("commands", [])
        take = node._on_command

        def on_command(data: Any) -> None:
            msg = node.codec.decode(node.codec.cfg.command_id, data)
            box["commands"].append(msg.command.name)
            enable = msg.command.name == "ENABLE"
            if enable and before:
                on_enable(node)
            take(data)
            if enable and not before:
                on_enable(node)

        node._on_command = on_command
        stop = node.stop

        def stopped() -> None:
            box["states"] = [d.state.name for d in node.drives]
            stop()

        node.stop = stopped

    return hook


def test_a_drive_that_does_not_enable_leaves_none_enabled():
    cfg = demo_config(run={"lockstep": False, "duration_s": 3.0, "startup_timeout_s": 0.3})
    box: dict[str, Any] = {}
    hook = _watch(box, lambda node: node.inject_fault(1), before=True)  # joint 2's faults
    with pytest.raises(StartupError, match=r"joint 2 \(node 2\): FAULT"):
        run(cfg, with_sim=True, quiet=True, record=False, sim_hook=hook)
    assert box["commands"] == ["ENABLE", "DISABLE"]
    assert box["states"] == ["DISABLED", "FAULT"]  # joint 1's drive enabled, then disabled


def test_ctrl_c_while_the_drives_enable_disables_them():
    cfg = demo_config(run={"lockstep": False, "duration_s": 3.0})
    box: dict[str, Any] = {}
    hook = _watch(box, lambda node: os.kill(os.getpid(), signal.SIGINT))
    with pytest.raises(KeyboardInterrupt):
        run(cfg, with_sim=True, quiet=True, record=False, sim_hook=hook)
    assert box["commands"] == ["ENABLE", "DISABLE"]
    assert box["states"] == ["DISABLED", "DISABLED"]


class _SwallowsCtrlC:
    """An object whose finalizer takes a Ctrl-C: Python runs the handler inside ``__del__``,
    prints "Exception ignored in" and drops the KeyboardInterrupt (a shared-memory ring of
    an earlier run collected during ENABLE did so in the suite)."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(1000))  # the handler runs here, between bytecodes of the finalizer


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_ctrl_c_lost_in_a_finalizer_during_enable_still_ends_the_run_before_the_loop():
    cfg = demo_config(run={"lockstep": False, "duration_s": 3.0})
    box: dict[str, Any] = {}
    loops: list[Any] = []
    hook = _watch(box, lambda node: _SwallowsCtrlC())
    with pytest.raises(KeyboardInterrupt):
        run(cfg, with_sim=True, quiet=True, record=False, sim_hook=hook, on_loop=loops.append)
    assert loops == []  # no cycle ran: the latched signal ended start-up
    assert box["commands"] == ["ENABLE", "DISABLE"]
    assert box["states"] == ["DISABLED", "DISABLED"]


def test_a_ctrl_c_during_the_shutdown_does_not_cut_the_disabling_short():
    cfg = demo_config(run={"lockstep": False, "duration_s": 0.3})
    box: dict[str, Any] = {}

    def hook(node: Any) -> None:
        take, stop = node._on_command, node.stop

        def on_command(data: Any) -> None:
            if node.codec.decode(node.codec.cfg.command_id, data).command.name == "DISABLE":
                os.kill(os.getpid(), signal.SIGINT)  # before the drive acts on it
            take(data)

        def stopped() -> None:
            box["states"] = [d.state.name for d in node.drives]
            stop()

        node._on_command, node.stop = on_command, stopped

    report = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=hook)
    assert report.interrupted == "SIGINT"  # recorded, not raised through the DISABLE
    assert box["states"] == ["DISABLED", "DISABLED"]


class _ClosedAfter(io.StringIO):
    """A standard output that breaks after a few writes (``hil demo | head``)."""

    def __init__(self, writes: int) -> None:
        super().__init__()
        self.left = writes

    def write(self, s: str) -> int:
        self.left -= 1
        if self.left < 0:
            raise BrokenPipeError(32, "Broken pipe")
        return super().write(s)


def test_a_status_line_that_cannot_be_written_stops_the_loop_before_the_shutdown():
    cfg = demo_config(run={"lockstep": False, "duration_s": 3.0, "status_period_s": 0.05})
    box: dict[str, Any] = {}
    hook = _watch(box, lambda node: None)
    loops: list[Any] = []
    with pytest.raises(BrokenPipeError):
        # the start-up's warning lines first (preflight), then three status lines
        breaks = _ClosedAfter(3 + len(preflight(cfg)))
        run(cfg, with_sim=True, out=breaks, record=False, sim_hook=hook,
            on_loop=loops.append)  # fmt: skip
    assert "control-loop" not in [t.name for t in threading.enumerate()]
    (loop,) = loops
    cycles = loop.stats.cycles
    assert 0 < cycles < 3.0 / cfg.run.period_s  # it stopped early, as on Ctrl-C
    assert loop.stats.fault == ""  # no fault from a bus closed under a running loop
    assert box["commands"] == ["ENABLE", "DISABLE"]
    assert box["states"] == ["DISABLED", "DISABLED"]
