"""The simulated drives as a host sees them on the bus: state machine, watchdog, obedience."""

from __future__ import annotations

import itertools
import time

import can
import pytest
from can_helpers import demo_config, until

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.drive import TRANSITIONS, Drive, Event, Setpoint
from firmware_sim.node import SimNode
from firmware_sim.plant import Arm2DofPlant
from hil.protocols.default import (
    Codec,
    Command,
    DriveCommand,
    DriveState,
    FaultCode,
    Heartbeat,
    JointState,
    Sync,
    TorqueCommand,
    WireConfig,
)

ALLOWED = {
    (DriveState.BOOT, Event.BOOTED),
    (DriveState.DISABLED, Event.ENABLE),
    (DriveState.ENABLED, Event.DISABLE),
    (DriveState.ENABLED, Event.WATCHDOG),
    (DriveState.FAULT, Event.RESET),
    (DriveState.TIMEOUT, Event.RESET),
}


@pytest.mark.parametrize(("state", "event"), list(itertools.product(DriveState, Event)))
def test_state_machine_table(state, event):
    d = Drive(1, 15.0, 0.02)
    d.state = state
    d.torque = 3.0 if state is DriveState.ENABLED else 0.0
    d.handle(event, now=0.0, code=FaultCode.INTERNAL)
    expected = TRANSITIONS.get((state, event), state)
    assert d.state is expected
    # Nothing but ENABLED ever leaves a torque applied.
    if d.state is not DriveState.ENABLED:
        assert d.torque == 0.0
    # No way out of FAULT or TIMEOUT except RESET (and TIMEOUT -> FAULT on a real fault).
    if state in (DriveState.FAULT, DriveState.TIMEOUT) and event is not Event.RESET:
        assert d.state in (DriveState.FAULT, DriveState.TIMEOUT)
    if (state, event) in ALLOWED:
        assert d.state is not state


def test_setpoint_rules():
    d = Drive(1, 15.0, 0.02)
    d.handle(Event.BOOTED, 0.0)
    assert d.setpoint(1.0, 0, 0.0) is Setpoint.REFUSED  # disabled
    d.handle(Event.ENABLE, 0.0)
    d.on_sync(6)
    d.on_sync(7)
    assert d.setpoint(1.0, 6, 0.0) is Setpoint.LATE  # answers the SYNC before
    assert d.setpoint(1.0, 5, 0.0) is Setpoint.REFUSED  # answers no recent SYNC
    assert d.setpoint(20.0, 7, 0.0) is Setpoint.APPLIED and d.torque == 15.0  # limited at T_i
    assert d.limited
    assert d.setpoint(20.0, 7, 0.0) is Setpoint.DUPLICATE  # a copy: ignored
    assert d.setpoint(1.0, 7, 0.0) is Setpoint.CONFLICT  # another set-point for cycle 7
    assert d.torque == 15.0
    d.on_sync(7)  # the same counter again does not reopen cycle 7
    assert d.setpoint(1.0, 7, 0.0) is Setpoint.CONFLICT


class Host:
    """A hand-driven host: raw frames on a virtual bus next to a SimNode thread."""

    # A lockstep host silent for silence_s of wall time is taken for gone: only a test of
    # that silence may set it short enough for a descheduled test thread to reach.
    def __init__(self, mode: TimeMode, watchdog_s: float = 0.02, silence_s: float = 30.0):
        cfg = demo_config()
        self.codec = Codec(WireConfig())
        self.plant = Arm2DofPlant(cfg.robot.plant, cfg.robot.torque_bounds)
        self.sim_bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
        self.bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
        timing = NodeTiming(0.0025, mode, silence_s, watchdog_s, heartbeat_period_s=0.05)
        self.node = SimNode(self.sim_bus, self.codec, self.plant, timing)
        self.thread = self.node.start_thread()
        self.heard: list = []

    def send(self, msg) -> None:
        arb, data = self.codec.encode(msg)
        self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def pump(self, seconds: float) -> list:
        end = time.monotonic() + seconds
        out = []
        while time.monotonic() < end:
            m = self.bus.recv(timeout=0.005)
            if m is not None:
                out.append(self.codec.decode(m.arbitration_id, m.data))
        self.heard += out
        return out

    def wait_state(self, state: DriveState, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for m in self.pump(0.02):
                if isinstance(m, Heartbeat | JointState) and m.state is state and m.node == 1:
                    return True
        return False

    def no_watchdog(self) -> None:
        """For tests whose point is not the watchdog: in real time a descheduled test
        thread must not trip it."""
        for d in self.node.drives:
            d.watchdog_s = 1e9

    def close(self) -> None:
        self.node.stop()
        self.thread.join(2)
        self.bus.shutdown()
        self.sim_bus.shutdown()


@pytest.fixture(params=[TimeMode.LOCKSTEP, TimeMode.REALTIME], ids=["lockstep", "realtime"])
def host(request):
    # Real time needs a watchdog long enough for this hand-driven host to look in between,
    # also while the machine is loaded and the test thread descheduled.
    h = Host(request.param, watchdog_s=0.02 if request.param is TimeMode.LOCKSTEP else 1.0)
    yield h
    h.close()


def test_boot_heartbeat_enable_and_torque(host):
    host.no_watchdog()
    assert host.wait_state(DriveState.DISABLED)
    host.send(DriveCommand(Command.ENABLE, 0))
    assert host.wait_state(DriveState.ENABLED)
    host.send(Sync(1))
    host.send(TorqueCommand(1, host.codec.torque_to_raw(5.0), 1))
    host.send(TorqueCommand(2, host.codec.torque_to_raw(-99.0), 1))
    assert until(lambda: host.plant.tau == pytest.approx([5.0, -15.0]))  # joint 2 limited at T_2
    assert host.node.drives[1].limited


def test_watchdog_zeroes_torque_and_latches_timeout(host):
    assert host.wait_state(DriveState.DISABLED)
    host.send(DriveCommand(Command.ENABLE, 0))
    assert host.wait_state(DriveState.ENABLED)
    for k in range(1, 20):  # a healthy host: SYNC then a fresh set-point, every period
        host.send(Sync(k))
        host.send(TorqueCommand(1, host.codec.torque_to_raw(2.0), k))
        host.send(TorqueCommand(2, host.codec.torque_to_raw(1.0), k))
        if host.node.mode is TimeMode.REALTIME:
            time.sleep(0.0025)
    assert until(lambda: host.plant.tau == pytest.approx([2.0, 1.0]))
    # The host keeps sending SYNC (lockstep time advances) but no torque, or goes silent.
    if host.node.mode is TimeMode.LOCKSTEP:
        for k in range(20, 40):  # 20 periods = 50 ms of simulated time > 20 ms
            host.send(Sync(k))
    assert host.wait_state(DriveState.TIMEOUT)
    assert host.plant.tau == [0.0, 0.0]
    assert any(getattr(m, "code", None) is FaultCode.WATCHDOG_TIMEOUT for m in host.heard)
    # Latched: set-points and ENABLE are refused until RESET.
    refused = host.node.counters.rejected_setpoints
    host.send(DriveCommand(Command.ENABLE, 0))
    host.send(Sync(50))
    host.send(TorqueCommand(1, host.codec.torque_to_raw(2.0), 50))
    assert until(lambda: host.node.counters.rejected_setpoints > refused)  # all three handled
    assert host.node.drives[0].state is DriveState.TIMEOUT and host.plant.tau[0] == 0.0
    host.send(DriveCommand(Command.RESET, 0))
    assert host.wait_state(DriveState.DISABLED)


def test_lockstep_silence_trips_the_watchdog():
    h = Host(TimeMode.LOCKSTEP, watchdog_s=10.0, silence_s=0.2)
    try:
        assert h.wait_state(DriveState.DISABLED)
        h.send(DriveCommand(Command.ENABLE, 0))
        assert h.wait_state(DriveState.ENABLED)
        assert h.wait_state(DriveState.TIMEOUT)  # no SYNC at all for 0.2 s
    finally:
        h.close()


def test_foreign_and_garbage_frames_are_not_obeyed(host):
    host.no_watchdog()
    assert host.wait_state(DriveState.DISABLED)
    host.send(DriveCommand(Command.ENABLE, 0))
    assert host.wait_state(DriveState.ENABLED)
    host.send(Sync(3))
    raw = host.codec.torque_to_raw(4.0)
    host.bus.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
    host.bus.send(can.Message(arbitration_id=0x203, data=b"\x00" * 8, is_extended_id=False))
    host.bus.send(
        can.Message(
            arbitration_id=0x201,
            data=raw.to_bytes(4, "little", signed=True) + (2).to_bytes(2, "little") + b"\0\0",
            is_extended_id=False,
        )
    )
    assert until(lambda: host.node.counters.rejected_setpoints >= 1)  # the last frame handled
    assert host.plant.tau == [0.0, 0.0]
    assert host.node.counters.bad_frames >= 1  # 0x201 with 2 bytes
    assert host.node.counters.foreign_frames >= 1  # 0x203: node 3 is another device
    assert host.node.counters.rejected_setpoints >= 1  # answers cycle 2, not SYNC 3
