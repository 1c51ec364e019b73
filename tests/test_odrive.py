"""The ODrive CANSimple profile (firmware 0.6) against its simulated axes.

Expected bytes come from the CANSimple tables (ids ``node << 5 | cmd``, little-endian
float32 and uint32 payloads) worked by hand; the run from the CAN-free closed loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
import threading
import time
from functools import partial

import can
import numpy as np
import pytest
from can_helpers import (
    ROOT,
    by_joint,
    host_and_twin,
    inject_at,
    reference_run,
    rig_config,
    run_figures,
    run_recorded,
    until,
    wire_reference,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.odrive_node import OdriveNode
from hil.config import load_section
from hil.drives.odrive import OdriveIO
from hil.errors import ConfigError, ProtocolError, StartupError
from hil.protocols import odrive as od
from hil.protocols.state import DriveState
from hil.runconfig import load_run_config
from hil.safety import FaultReason

CONFIG = ROOT / "config/sim_odrive.toml"
_CHANNELS = itertools.count()


def odrive_config(**overrides):
    return rig_config("config/sim_odrive.toml", **overrides)


def f32(x: float) -> float:
    return float(np.float32(x))


# --------------------------------------------------------------------------- the codec


def test_ids_and_golden_payloads():
    assert od.frame_id(1, od.Cmd.SET_INPUT_TORQUE) == 0x2E  # 1 << 5 | 0x0E
    assert od.frame_id(3, od.Cmd.HEARTBEAT) == 0x61
    assert od.frame_id(0x3F, od.Cmd.CLEAR_ERRORS) == 0x7F8
    assert od.split_id(0x69) == (3, 0x09)
    assert od.encode_u32(od.AxisState.CLOSED_LOOP_CONTROL).hex() == "08000000"
    assert od.encode_modes(od.ControlMode.TORQUE_CONTROL, od.InputMode.PASSTHROUGH).hex() == (
        "0100000001000000"
    )
    assert od.encode_torque(1.5).hex() == "0000c03f"  # 1.5 = 0x3FC00000
    assert od.encode_estimates(1.0, -0.5).hex() == "0000803f000000bf"
    hb = od.Heartbeat(od.WATCHDOG_TIMER_EXPIRED, od.AxisState.IDLE, 0, True)
    assert od.encode_heartbeat(hb).hex() == "0000000101000100"
    assert od.decode_heartbeat(bytes.fromhex("2000000008000000")) == od.Heartbeat(0x20, 8, 0, False)
    assert od.errors_text(0x2020) == "DRV_FAULT|MOTOR_OVER_TEMP"


@settings(deadline=None)
@given(
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    st.floats(width=32, allow_nan=False, allow_infinity=False),
)
def test_float32_payloads_round_trip(a, b):
    assert od.decode_torque(od.encode_torque(a)) == a
    assert od.decode_estimates(od.encode_estimates(a, b)) == (a, b)


def test_short_and_non_finite_payloads_are_refused():
    with pytest.raises(ProtocolError, match="at least 4 bytes"):
        od.decode_torque(b"\x00\x00")
    with pytest.raises(ProtocolError, match="at least 8 bytes"):
        od.decode_estimates(bytes(4))
    with pytest.raises(ProtocolError, match="non-finite"):
        od.decode_torque(struct.pack("<f", math.nan))
    with pytest.raises(ProtocolError, match="non-finite"):
        od.encode_torque(math.inf)
    with pytest.raises(ConfigError, match=r"0\.\.63"):
        load_section(od.OdriveConfig, {"node_ids": [64]}, "t", "odrive")


# --------------------------------------------------------------------------- a run


def odrive_reference(cfg, steps):
    """The closed loop with the wire's float32 fields: positions in turns at the motor,
    torques in N m at the motor, sampled by RTR as each cycle starts (no delay)."""
    ratios = list(cfg.transmission.ratio)
    turn = 2 * math.pi

    def pos(j: int, v: float) -> float:
        r = ratios[j]
        return f32(v * r / turn) * turn / r

    def torque(j: int, u: float) -> float:
        k = 1.0 / ratios[j]
        return f32(u * k) / k

    return wire_reference(cfg, steps, by_joint(pos), by_joint(torque), delay=0)


def test_lockstep_run_is_the_closed_loop_sampled_as_each_cycle_starts(capsys):
    cfg = odrive_config(run={"duration_s": 10.0})
    rec = reference_run(cfg, odrive_reference, 4000)
    settle, _ = run_figures(capsys, "ODrive", cfg, rec)
    assert settle is not None


def test_dry_run_reads_the_axes_by_rtr_and_keeps_them_idle():
    cfg = odrive_config(run={"dry_run": True, "duration_s": 0.25})
    box = {}
    rep, rec = run_recorded(cfg, sim_hook=lambda node: box.setdefault("node", node))
    node = box["node"]
    assert rep.stats.stale_cycles == 0 and not rep.stats.fault
    assert all(a.state == od.AxisState.IDLE for a in node.axes)
    assert node.counters.torques == 0 and node.counters.ignored_torques == 0
    assert np.all(rec["tau"] == 0.0)


def test_an_axis_error_trips_the_host_and_zeroes_torque():
    cfg = odrive_config()
    box = {}
    arb = od.frame_id(0, od.Cmd.SET_INPUT_TORQUE)
    hook = inject_at(box, arb, 200, lambda node: node.inject_fault(0, 0x20))  # DRV_FAULT
    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT, s.fault
    assert "node 0" in s.fault and "0x0020" in s.fault, s.fault
    node = box["node"]
    assert all(a.state == od.AxisState.IDLE for a in node.axes)
    assert node.plant.tau == [0.0, 0.0]
    assert np.all(rec["tau"][rec["cycle"] > s.fault_cycle] == 0.0)


# --------------------------------------------------------------------------- by hand


@pytest.fixture
def rig():
    """An OdriveIO and an OdriveNode (real time, its thread) on a private virtual channel;
    the plant is the bare arm (motor units are joint units)."""
    cfg = odrive_config()
    timing = NodeTiming(0.0025, TimeMode.REALTIME, 1.0, 0.1, 0.02)
    twin = partial(OdriveNode, cfg=cfg.odrive, timing=timing)
    with host_and_twin(cfg, twin, partial(OdriveIO, cfg=cfg.odrive)) as r:
        yield r


def test_torque_only_in_closed_loop_and_the_axis_watchdog(rig):
    io, node, _ = rig
    io.startup(1.0, enable=False)
    assert all(a.control == od.ControlMode.TORQUE_CONTROL for a in node.axes)
    io.send_torques([2.0, 1.0], 0)
    assert until(lambda: node.counters.ignored_torques == 2)
    assert node.plant.tau == [0.0, 0.0]
    io.enable(1.0)
    io.send_torques([2.0, 1.0], 1)
    assert until(lambda: node.plant.tau == [2.0, 1.0])
    # > 0.1 s without Set_Input_Torque: the heartbeat that says so, however late it runs
    assert io.wait_until(lambda: io.drive_fault is not None, 10.0)
    assert io.drive_fault.state is DriveState.TIMEOUT
    assert until(lambda: all(a.error & od.WATCHDOG_TIMER_EXPIRED for a in node.axes))
    assert node.plant.tau == [0.0, 0.0]
    with pytest.raises(StartupError, match="WATCHDOG_TIMER_EXPIRED"):
        io.enable(0.3)  # refused while the error stands
    assert until(lambda: node.counters.refused_states == 2)
    io.reset(1.0)
    io.enable(1.0)
    assert all(a.state == od.AxisState.CLOSED_LOOP_CONTROL for a in node.axes)
    io.send_torques([0.0, 0.0], 2)  # feed the watchdog
    io.disable(1.0)
    assert io.drive_state == [DriveState.DISABLED] * 2


def test_startup_refuses_an_axis_in_error_and_names_it(rig):
    io, node, _ = rig
    node.inject_fault(1, 0x2000)
    with pytest.raises(StartupError, match=r"joint 2 \(axis 1\): IDLE, error MOTOR_OVER_TEMP"):
        io.startup(1.0, enable=True)


def test_bad_frames_are_not_obeyed_by_the_axis(rig):
    io, node, other = rig
    io.startup(1.0, enable=True)
    io.send_torques([0.5, 0.5], 0)
    assert until(lambda: node.plant.tau == [0.5, 0.5])
    arb = od.frame_id(1, od.Cmd.SET_INPUT_TORQUE)
    for msg in (
        can.Message(arbitration_id=arb, data=b"\x00\x00", is_extended_id=False),
        can.Message(arbitration_id=arb, data=struct.pack("<f", math.nan), is_extended_id=False),
        can.Message(arbitration_id=arb, data=od.encode_torque(5.0), is_extended_id=True),
        can.Message(
            arbitration_id=od.frame_id(1, od.Cmd.SET_CONTROLLER_MODE),
            data=struct.pack("<II", 9, 1),  # control mode 9: none
            is_extended_id=False,
        ),
    ):
        other.send(msg)
    assert until(lambda: node.counters.bad_frames == 3)
    time.sleep(0.05)  # and nothing more comes of them
    assert node.plant.tau[1] == 0.5 and node.axes[1].control == od.ControlMode.TORQUE_CONTROL


def test_a_one_byte_set_axis_state_is_obeyed_as_the_open_firmware_reads_it(rig):
    """pyodrivecan sends Set_Axis_State in 1 byte; ODrive's open 0.5.x firmware reads the
    32-bit state from a zeroed 8-byte buffer, so it obeys: closed loop (8), then idle (1)."""
    assert [od.decode_requested_state(d) for d in (b"\x08", b"\x01\x00", b"", bytes(8))] == [
        8, 1, 0, 0,
    ]  # fmt: skip
    io, node, other = rig
    io.startup(1.0, enable=False)
    arb = od.frame_id(1, od.Cmd.SET_AXIS_STATE)
    other.send(can.Message(arbitration_id=arb, data=b"\x08", is_extended_id=False))
    assert until(lambda: node.axes[1].state == od.AxisState.CLOSED_LOOP_CONTROL)
    assert node.axes[0].state == od.AxisState.IDLE and node.counters.bad_frames == 0
    other.send(can.Message(arbitration_id=arb, data=b"\x01", is_extended_id=False))
    assert until(lambda: node.axes[1].state == od.AxisState.IDLE)


def test_the_host_flags_another_master_and_bad_estimates(rig):
    io, _, other = rig
    io.startup(1.0, enable=False)
    other.send(can.Message(arbitration_id=od.frame_id(0, od.Cmd.GET_ENCODER_ESTIMATES),
                           data=bytes(4), is_extended_id=False))  # fmt: skip
    assert io.wait_until(lambda: io.counters.bad_frames == 1, 0.5)
    other.send(can.Message(arbitration_id=od.frame_id(0, od.Cmd.SET_INPUT_TORQUE),
                           data=od.encode_torque(1.0), is_extended_id=False))  # fmt: skip
    assert io.wait_until(lambda: io.bus_fault is not None, 0.5)
    assert io.bus_fault.reason is FaultReason.FOREIGN_MASTER


def test_a_second_different_estimate_for_one_rtr_is_another_nodes(rig):
    """One estimate answers each RTR (encoder_msg_rate_ms = 0): a copy is counted, a
    different one is SPOOFED_FEEDBACK. The last to arrive was once the joint's position:
    a replayed estimate held the host at 1.85° while the arm ran 569° past its soft limit."""
    io, _, other = rig
    io.startup(1.0, enable=False)  # its RTR answered: the position the axis gave
    q0 = io._next_q[0] if io._arrived[0] else io.q[0]
    genuine = io._answered[0]
    assert genuine is not None
    arb = od.frame_id(0, od.Cmd.GET_ENCODER_ESTIMATES)
    other.send(can.Message(arbitration_id=arb, data=genuine, is_extended_id=False))
    assert io.wait_until(lambda: io.counters.duplicate_frames == 1, 0.5)
    assert io.bus_fault is None  # a copy of the answer changes nothing
    forged = od.encode_estimates(12.0, 0.0)  # twelve turns away
    other.send(can.Message(arbitration_id=arb, data=forged, is_extended_id=False))
    assert io.wait_until(lambda: io.bus_fault is not None, 0.5)
    assert io.bus_fault.reason is FaultReason.SPOOFED_FEEDBACK and "axis 0" in io.bus_fault.text
    assert (io._next_q[0] if io._arrived[0] else io.q[0]) == q0  # never taken as the joint's


def test_startup_names_a_silent_axis(rig):
    io, node, _ = rig  # node: kept silent for axis 5
    node.stop()
    io2 = OdriveIO(io.bus, od.OdriveConfig(node_ids=(5,)))
    with pytest.raises(StartupError, match=r"joint 1 \(axis 5\): silent"):
        io2.startup(0.2, enable=False)


def test_two_buses_two_profiles_in_one_loop():
    """Joint 1 on an ODrive axis on [bus], joint 2 on an MIT motor on [buses.can1]: the
    lockstep run equals the closed loop with each joint's wire (float32 turns at 40:1,
    sampled by RTR as the cycle starts; the 16/12-bit MIT fields, the reply of the
    previous cycle's command) and every torque acting at once."""
    from test_mit import decoded_torques

    cfg = load_run_config(ROOT / "config/sim_two_buses.toml")
    tag = f"{next(_CHANNELS)}-{threading.get_ident()}"
    cfg = cfg.with_overrides(
        run={"lockstep": True, "duration_s": 3.0, "status_period_s": 0.05},
        bus={"channel": f"two-a-{tag}"},
        log={"enabled": False},
        telemetry={"enabled": False},
    )
    cfg = dataclasses.replace(
        cfg, buses={"can1": dataclasses.replace(cfg.buses["can1"], channel=f"two-b-{tag}")}
    )
    rep, rec = run_recorded(cfg)
    assert rep.stats.cycles == 1200 and rep.stats.stale_cycles == 0 and not rep.stats.fault
    table = decoded_torques(18.0)
    turn = 2 * math.pi
    F = np.float32

    def pos1(v):
        return f32(v * 40.0 / turn) * turn / 40.0

    def pos2(v):
        code = int((F(v) - F(-12.5)) * F(65535) / F(25))
        return float(F(code) * F(25) / F(65535) + F(-12.5))

    def tq1(u):
        return f32(u * 0.025) / 0.025

    def tq2(u):
        ok = table[(table > 0) & (table <= u)] if u >= 0 else table[(table < 0) & (table >= u)]
        if not ok.size:  # below the smallest magnitude: the code nearest zero
            return float(table[2048 if u >= 0 else 2047])
        return float(ok.max() if u >= 0 else ok.min())

    last: list[float] = []

    def pos2_late(v):  # the MIT reply read at cycle k answered command k-1
        last.append(pos2(v))
        return last[-2] if len(last) > 1 else last[-1]

    pj, tj = itertools.cycle((pos1, pos2_late)), itertools.cycle((tq1, tq2))
    ref = wire_reference(cfg, 1200, lambda v: next(pj)(v), lambda v: next(tj)(v), delay=0)
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-9
    assert np.max(np.abs(rec["u"] - ref.u)) < 1e-6
