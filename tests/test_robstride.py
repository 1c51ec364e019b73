"""The Robstride profile (hil/drives/robstride.py) against its twin (firmware_sim/robstride_node).

Golden frames are built from the vendor's sample driver's formulas (``RS/Robstride01.cpp``:
``ExtId = type << 24 | data area 2 << 8 | target``, ``float_to_uint`` clamps and
truncates, ``uint16_to_float = span · x / 65535 + min``), recomputed here in numpy float32,
not by the codec under test.
"""

from __future__ import annotations

import itertools
import json
import math
import shutil
from functools import partial

import can
import numpy as np
import pytest
from can_helpers import (
    ROOT,
    by_joint,
    check_set_zero,
    hand_cycle,
    host_and_twin,
    reference_run,
    rig_config,
    run_figures,
    run_recorded,
    toward_zero,
    until,
    wire_reference,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.robstride_node import RobstrideNode
from hil.budget import FrameSpec, cycle_time_s, frame_time_s
from hil.cli import _sim_report
from hil.config import load_section
from hil.drives import robstride as rs_profile
from hil.drives.robstride import RobstrideIO
from hil.errors import ConfigError, ProtocolError, StartupError
from hil.plugins import DriveContext
from hil.protocols.robstride import (
    FAULT_OVER_TEMPERATURE,
    MODE_RESET,
    MODE_RUN,
    MODELS,
    Codec,
    Command,
    Feedback,
    RobstrideConfig,
    mode_frame,
)
from hil.protocols.state import DriveState
from hil.runconfig import load_run_config
from hil.safety import FaultReason

F = np.float32
FOUR_PI = 4 * math.pi


def rs_config(**overrides):
    return rig_config("config/sim_robstride.toml", **overrides)


def vendor_code(x: float, lo: float, hi: float) -> int:
    """The sample's ``float_to_uint(x, lo, hi, 16)``: clamp, then truncate, in float32."""
    x = min(max(x, lo), hi)
    return int((F(x) - F(lo)) * F(65535) / (F(hi) - F(lo)))


def vendor_value(code: int, lo: float, hi: float) -> float:
    """The firmware's decode: ``x · span / 65535 + lo`` in float32."""
    return float(F(code) * (F(hi) - F(lo)) / F(65535) + F(lo))


def decoded_torques(t_max: float) -> np.ndarray:
    x = np.arange(65536, dtype=F)
    return (x * F(2 * t_max)) / F(65535) + F(-t_max)


# --------------------------------------------------------------------------- the codec


def test_mode_frames_golden():
    """Enable, stop (and clear), set zero of motor 1 from host 0xFD: type << 24 | host << 8
    | motor, 8 data bytes."""
    assert mode_frame(3, 0xFD, 1) == (0x0300FD01, bytes(8))
    assert mode_frame(4, 0xFD, 1, 1) == (0x0400FD01, bytes([1, 0, 0, 0, 0, 0, 0, 0]))
    assert mode_frame(6, 0xFD, 0x7F, 1) == (0x06_00FD_7F, bytes([1] + [0] * 7))


def test_operation_control_golden():
    """The 16-bit torque rides in the id, the rest big-endian in the data; a positive
    torque truncates as the vendor encodes it, a negative one goes one code toward zero
    (the vendor's truncation would exceed the request)."""
    c = Codec(MODELS["RS01"])
    arb, data = c.encode_command(2, Command(5.0, 1.0, 2.0, 10.0, 0.5))
    t = vendor_code(5.0, -17, 17)
    assert arb == 1 << 24 | t << 8 | 2
    words = [
        vendor_code(1.0, -FOUR_PI, FOUR_PI),
        vendor_code(2.0, -44, 44),
        vendor_code(10.0, 0, 500),
        vendor_code(0.5, 0, 5),
    ]
    assert data == b"".join(w.to_bytes(2, "big") for w in words)
    arb, _ = c.encode_command(2, Command(-5.0, 0.0, 0.0, 0.0, 0.0))
    code = arb >> 8 & 0xFFFF
    assert vendor_value(code, -17, 17) >= -5.0 > vendor_value(code - 1, -17, 17)
    # torque only: kp = kd = 0, and 0 N m is the smallest positive code 0x8000
    arb, data = c.encode_torque(1, 0.0)
    assert arb == 0x0180_0001 and data == bytes((0x7F, 0xFF, 0x7F, 0xFF, 0, 0, 0, 0))


def test_feedback_golden_and_decode():
    """Mode in bits 23-22, faults in 21-16, the motor id in 15-8, the host id in 7-0."""
    c = Codec(MODELS["RS03"])
    arb = 2 << 24 | MODE_RUN << 22 | 0b000100 << 16 | 5 << 8 | 0xFD
    data = bytes((0x80, 0x00, 0x40, 0x00, 0xC0, 0x00, 0x01, 0x36))
    fb = c.decode_feedback(arb, data)
    assert (fb.motor, fb.host, fb.mode, fb.faults) == (5, 0xFD, MODE_RUN, FAULT_OVER_TEMPERATURE)
    assert fb.p == pytest.approx(vendor_value(0x8000, -FOUR_PI, FOUR_PI), abs=1e-7)
    assert fb.v == pytest.approx(vendor_value(0x4000, -20, 20), abs=1e-6)
    assert fb.t == pytest.approx(vendor_value(0xC000, -60, 60), abs=1e-5)
    assert fb.temp_c == pytest.approx(31.0)
    again = c.encode_feedback(fb)
    assert again == (arb, data)


def test_bad_lengths_and_out_of_range_are_refused():
    c = Codec(MODELS["RS01"])
    with pytest.raises(ProtocolError, match="8 bytes"):
        c.decode_feedback(0x02000100, bytes(6))
    with pytest.raises(ProtocolError, match="torque"):
        c.encode_torque(1, 17.5)
    with pytest.raises(ProtocolError, match="torque"):
        c.encode_torque(1, math.nan)
    with pytest.raises(ProtocolError, match="kp"):
        c.encode_command(1, Command(0.0, 0.0, 0.0, 600.0, 0.0))


@settings(max_examples=300, deadline=None)
@given(
    model=st.sampled_from(sorted(MODELS)),
    frac=st.floats(-1.0, 1.0, allow_nan=False),
)
def test_a_sent_torque_never_exceeds_the_request(model, frac):
    """Decoded by the firmware's float32 arithmetic, the sent torque has the request's
    sign, is not larger in magnitude, and is within one step of it."""
    t_max = MODELS[model].t_max
    tau = frac * t_max
    table = decoded_torques(t_max)
    code = Codec(MODELS[model]).torque_code(tau)
    sent = float(table[code])
    step = 2 * t_max / 65535
    if abs(tau) >= step:
        assert abs(sent) <= abs(tau) + 1e-12 and math.copysign(1, sent) == math.copysign(1, tau)
        assert abs(sent - tau) <= step * 1.001
    assert abs(sent) <= t_max


def test_config_table_refuses_nonsense():
    for bad, what in (
        ({"node_ids": [1, 1]}, "unique"),
        ({"node_ids": [0, 2]}, "1..253"),
        ({"host_id": 2}, "host_id"),
        ({"models": ["RS01"]}, "one entry per node"),
        ({"models": ["RS01", "RS09"]}, "unknown motor model"),
    ):
        with pytest.raises(ConfigError, match=what):
            load_section(RobstrideConfig, bad, "robstride")


def test_a_tau_max_beyond_the_motors_range_is_refused_at_load(tmp_path):
    """An RS01 in place of the RS04 on joint 1: 75 N m at its motor, beyond ±17 N m."""
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        shutil.copy(ROOT / "config" / f, tmp_path / f)
    text = (ROOT / "config/sim_robstride.toml").read_text()
    (tmp_path / "run.toml").write_text(text.replace('["RS04", "RS01"]', '["RS01", "RS01"]'))
    with pytest.raises(ConfigError, match=r"tau_max\[0\] is 75 N m .* RS01's ±17 N m"):
        load_run_config(tmp_path / "run.toml")


def test_the_bus_budget_of_a_six_dof_robstride_arm(capsys):
    """Two 29-bit 8-byte frames per motor and cycle: 160 bits each worst case (Davis et
    al. 2007: 54 + 64 + 13 + floor(117 / 4)); six motors at 1 Mbit/s fill 1.92 ms."""
    cfg = load_run_config(ROOT / "config/sim_robstride.toml")
    section = RobstrideConfig(node_ids=tuple(range(1, 7)), models=("RS03",) * 6)
    ctx = DriveContext(cfg, section, tuple(range(6)), (10.0,) * 6, (60.0,) * 6)
    frames = rs_profile.frames(ctx)
    assert frame_time_s(FrameSpec(8, extended=True), 1_000_000) == pytest.approx(160e-6)
    wire = cycle_time_s(frames, 1_000_000, None)
    assert wire == pytest.approx(6 * 320e-6)
    with capsys.disabled():
        print(
            f"\n  6 Robstride motors on 1 Mbit/s: {wire * 1e6:.0f} us per cycle, "
            f"{100 * wire * 400:.0f} % at 400 Hz, within 70 % up to {0.7 / wire:.0f} Hz"
        )
    assert math.floor(0.7 / wire) == 364


# --------------------------------------------------------------------------- a run


def rs_reference(cfg, steps):
    """The CAN-free closed loop with the Robstride wire: angles through the clamped,
    truncating 16-bit field over ±4π and torques through the 16-bit one toward zero, both
    at the motor (ratio 2 on joint 1), the torque of sample k acting one period later."""
    ratios = list(cfg.transmission.ratio)
    models = [MODELS[m] for m in cfg.robstride.models]
    # compared in float64: against a float32 array NumPy would round the request to float32
    tables = [decoded_torques(m.t_max).astype(np.float64) for m in models]
    w = FOUR_PI  # the simulated encoder wraps at ±4π as the field does (motor_wrap_rad)

    def pos(j: int, q: float) -> float:
        code = vendor_code((q * ratios[j] + w) % (2 * w) - w, -FOUR_PI, FOUR_PI)
        return vendor_value(code, -FOUR_PI, FOUR_PI) / ratios[j]

    def torque(j: int, u: float) -> float:
        return toward_zero(tables[j], u / ratios[j], 32768) * ratios[j]

    return wire_reference(cfg, steps, by_joint(pos), by_joint(torque))


def test_lockstep_run_is_the_closed_loop_one_period_late_and_the_paper_figures(capsys):
    """The paper's regulation (q_d = 45°, 45°) through the Robstride motors in lockstep
    equals the closed loop with the wire's quantizers and one period of delay; settles."""
    cfg = rs_config(run={"duration_s": 10.0})
    rec = reference_run(cfg, rs_reference, 4000)
    settle, umax = run_figures(capsys, "Robstride", cfg, rec)
    assert settle is not None
    assert np.all(umax <= np.asarray(cfg.safety.tau_max))


def test_feedback_beyond_position_reaches_the_loop_in_joint_space():
    """Velocity and torque of the last feedback, through the 2:1 stage into joint space,
    equal the plant's (to the fields' resolution); the temperature is the motors'."""
    from hil.rig import run

    box = {}
    cfg = rs_config(run={"duration_s": 0.5})
    rep = run(
        cfg,
        with_sim=True,
        quiet=True,
        record=False,
        sim_hook=lambda node: box.setdefault("node", node),
        on_loop=lambda loop: box.setdefault("loop", loop),
    )
    assert not rep.stats.fault
    io, plant = box["loop"].io, box["node"].plant.plant  # the whole arm behind the motors
    # after the run the motors are stopped: the last feedback answered the stop, at rest
    # torque 0; its velocity is the arm's (one 16-bit step: 30 rad/s over 2:1 for joint 1)
    assert io.dq[0] == pytest.approx(plant.dq[0], abs=2 * 15 / 65535 + 1e-9)
    assert io.dq[1] == pytest.approx(plant.dq[1], abs=2 * 44 / 65535 + 1e-9)
    assert io.tau_meas == pytest.approx([0.0, 0.0], abs=2 * 120 / 65535)
    assert io.temp_c == [30.0, 30.0]


def test_dry_run_sends_no_torque_frame_at_all():
    """A dry run polls with stop frames: the motors never leave reset mode and not one
    operation-control frame goes out; every cycle has fresh positions."""
    cfg = rs_config(run={"dry_run": True, "duration_s": 0.5})
    box = {}
    rep, _ = run_recorded(cfg, sim_hook=lambda node: box.setdefault("node", node))
    node = box["node"]
    assert rep.stats.stale_cycles == 0 and not rep.stats.fault
    assert all(m.mode == MODE_RESET for m in node.motors)
    assert node.counters.commands == 0 and node.counters.ignored_commands == 0
    assert node.counters.frames >= 2 * 199


def at_command(box, count, act):
    """A ``sim_hook`` calling ``act(node)`` before the ``count``-th operation-control frame
    to motor 1 (its id carries the torque, so it is matched by type and target)."""

    def hook(node):
        box["node"] = node
        handle, seen = node.handle, itertools.count()

        def wrapped(msg):
            arb = msg.arbitration_id
            if arb >> 24 == 1 and arb & 0xFF == 1 and next(seen) == count:
                act(node)
            handle(msg)

        node.handle = wrapped

    return hook


def test_a_motor_fault_trips_the_host_and_zeroes_torque():
    cfg = rs_config()
    box = {}
    over_current = at_command(box, 200, lambda node: node.inject_fault(0, 1 << 1))
    rep, rec = run_recorded(cfg, sim_hook=over_current)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT
    assert "node 1" in s.fault and "0x0002" in s.fault, s.fault
    node = box["node"]
    assert node.motors[0].mode == MODE_RESET and node.plant.tau[0] == 0.0
    assert node.motors[1].mode == MODE_RESET  # the host's stop reached the other one
    assert np.all(rec["tau"][rec["cycle"] > s.fault_cycle] == 0.0)


def _temperature_at(box, cycle, joint, temp_c):
    return at_command(box, cycle, lambda node: node.set_temperature(joint, temp_c))


def test_a_reported_over_temperature_trips_the_host_in_lockstep():
    """95 °C on joint 2's motor, below its own fault threshold, above the host's
    safety.max_temperature_c (90): OVER_TEMPERATURE names the joint and the temperature."""
    cfg = rs_config()
    box = {}
    rep, rec = run_recorded(cfg, sim_hook=_temperature_at(box, 200, 1, 95.0))
    s = rep.stats
    assert s.fault_reason is FaultReason.OVER_TEMPERATURE
    assert "joint 2" in s.fault and "95.0 °C" in s.fault and "90" in s.fault, s.fault
    assert 200 <= s.fault_cycle <= 202
    assert np.all(rec["tau"][rec["cycle"] > s.fault_cycle] == 0.0)


def test_the_motors_own_over_temperature_fault_trips_the_host():
    cfg = rs_config(safety={"max_temperature_c": 0.0})  # the host's limit off
    box = {}
    rep, _ = run_recorded(cfg, sim_hook=_temperature_at(box, 100, 0, 150.0))
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT and "over-temperature" in s.fault


def test_the_host_limit_off_lets_a_warm_motor_run():
    cfg = rs_config(safety={"max_temperature_c": 0.0})
    rep, _ = run_recorded(cfg, sim_hook=_temperature_at({}, 100, 1, 120.0))
    assert not rep.stats.fault


# --------------------------------------------------------------------------- host and twin by hand


@pytest.fixture
def rig():
    """A RobstrideIO and a RobstrideNode (real time, its own thread) on a private channel;
    the bare arm (no transmission)."""
    with _host_and_twin(TimeMode.REALTIME, 1.0, 0.2) as r:
        yield r


def _host_and_twin(mode, silence_s, can_timeout_s):
    """The two motors of the bare arm, an RS04 and an RS01, and their host."""
    cfg = rs_config()
    section = RobstrideConfig(node_ids=(1, 2), models=("RS04", "RS01"))
    timing = NodeTiming(cfg.run.period_s, mode, silence_s, can_timeout_s)
    twin = partial(RobstrideNode, cfg=section, timing=timing)
    return host_and_twin(cfg, twin, partial(RobstrideIO, cfg=section))


def test_enable_torque_and_the_can_timeout(rig):
    """Torque only in run mode; silence past the CAN timeout drops the motor to reset
    mode, which the next feedback reports (the host's DRIVE_STATE check)."""
    io, node, _ = rig
    io.startup(1.0, enable=True)
    assert io.drive_state == [DriveState.ENABLED] * 2
    hand_cycle(io, [5.0, 1.0], 0)
    assert until(lambda: node.counters.commands >= 2)
    assert node.plant.tau[0] == pytest.approx(5.0, abs=2 * 120 / 65535)
    # no command for > 0.2 s: both time out (the twin's thread checks when it next runs)
    assert until(lambda: node.counters.timeouts == 2 and node.plant.tau == [0.0, 0.0])
    hand_cycle(io, [5.0, 1.0], 1)
    io.begin_cycle(2)
    assert io.collect(2, 0.5)
    assert io.drive_state == [DriveState.DISABLED] * 2  # the feedback says reset mode
    assert node.counters.ignored_commands == 2


def test_enable_is_refused_while_a_fault_stands_and_reset_clears_it(rig):
    io, node, _ = rig
    io.startup(1.0, enable=False)
    node.inject_fault(1, 1 << 3)  # magnetic encoder fault
    assert until(lambda: (io.receive(0.05), io.drive_fault)[1] is not None)
    io.clear_fault()
    with pytest.raises(StartupError, match="magnetic encoder fault"):
        io.enable(0.5)
    assert node.counters.refused_enables == 1 and node.motors[1].mode == MODE_RESET
    io.reset(0.5)
    assert io.drive_fault is None and node.motors[1].faults == 0
    io.enable(0.5)
    assert all(m.mode == MODE_RUN for m in node.motors)


def test_bad_frames_are_not_obeyed(rig):
    """A standard-id frame, a 7-byte one, a remote frame and an unknown type addressed to
    motor 1 are refused unanswered; nothing moves."""
    io, node, other = rig
    io.startup(1.0, enable=True)
    arb, data = Codec(MODELS["RS04"]).encode_torque(1, 50.0)
    other.send(can.Message(arbitration_id=arb & 0x7FF, is_extended_id=False, data=data))
    other.send(can.Message(arbitration_id=arb, is_extended_id=True, data=data[:7]))
    other.send(can.Message(arbitration_id=arb, is_extended_id=True, is_remote_frame=True, dlc=8))
    other.send(can.Message(arbitration_id=9 << 24 | 0xFD << 8 | 1, is_extended_id=True, data=data))
    assert until(lambda: node.counters.bad_frames == 3 and node.counters.foreign_frames >= 1)
    assert node.counters.commands == 0 and node.plant.tau == [0.0, 0.0]


def test_the_host_flags_another_master_and_a_spoofed_feedback(rig):
    io, _, other = rig
    io.startup(1.0, enable=False)
    other.send(can.Message(arbitration_id=0x0300FD01, is_extended_id=True, data=bytes(8)))
    assert until(lambda: (io.receive(0.01), io.bus_fault)[1] is not None)
    assert io.bus_fault.reason is FaultReason.FOREIGN_MASTER
    io.clear_fault()
    while io.receive(0.05):  # the motor's answer to the other master: stale here
        pass
    fb = Feedback(1, 0xFD, MODE_RESET, 0, 1.0, 0.0, 0.0, 30.0)
    arb, data = Codec(MODELS["RS04"]).encode_feedback(fb)
    other.send(can.Message(arbitration_id=arb, is_extended_id=True, data=data))
    assert until(lambda: (io.receive(0.01), io.bus_fault)[1] is not None)
    assert io.bus_fault.reason is FaultReason.SPOOFED_FEEDBACK


def test_a_get_id_to_our_motor_is_another_masters(rig):
    """This host sends no type 0 (GET_ID): one to its motors is another master's, which
    also keeps the motor's CAN timeout fed (a silent host's motor once ran on at 5 N m)."""
    from hil.protocols.robstride import GET_ID, make_id

    io, _, other = rig
    io.startup(1.0, enable=False)
    other.send(can.Message(arbitration_id=make_id(GET_ID, 0xAA, 1), is_extended_id=True,
                           data=bytes(8)))  # fmt: skip
    assert until(lambda: (io.receive(0.01), io.bus_fault)[1] is not None)
    assert io.bus_fault.reason is FaultReason.FOREIGN_MASTER and "type 0" in io.bus_fault.text


@pytest.mark.parametrize("kind", [22, 23, 24, 25])
def test_save_baud_active_report_and_protocol_frames_are_another_masters(rig, kind):
    """Types 22 (save the parameters), 23 (baud rate), 24 (active reporting) and 25
    (protocol change, to MIT or CANopen) only come from a host, and this one sends none:
    one to its motors is another master's (a motor told to report on its own, or to speak
    another protocol, is no longer this host's)."""
    from hil.protocols.robstride import make_id

    io, _, other = rig
    io.startup(1.0, enable=False)
    other.send(can.Message(arbitration_id=make_id(kind, 0xAA, 2), is_extended_id=True,
                           data=bytes(8)))  # fmt: skip
    assert until(lambda: (io.receive(0.01), io.bus_fault)[1] is not None)
    assert io.bus_fault.reason is FaultReason.FOREIGN_MASTER
    assert f"type {kind} to motor 2" in io.bus_fault.text
    assert io.counters.master_frames == 1


def test_startup_names_a_silent_motor(rig):
    io = rig[0]
    io2 = RobstrideIO(io.bus, RobstrideConfig(node_ids=(1, 9), models=("RS04", "RS01")))
    with pytest.raises(StartupError, match=r"joint 2 \(motor 9\): silent"):
        io2.startup(0.3, enable=False)


def test_a_silent_host_stops_the_lockstep_motors():
    """In lockstep time stands still while the host is silent: after silence_timeout_s of
    wall time without a frame the motors drop to reset mode (the host vanished)."""
    with _host_and_twin(TimeMode.LOCKSTEP, 0.3, 0.25) as (io, node, _):
        io.startup(1.0, enable=True)
        hand_cycle(io, [5.0, 1.0], 0)
        assert until(lambda: node.counters.commands == 2)
        assert all(m.mode == MODE_RUN for m in node.motors)
        assert until(lambda: node.counters.timeouts == 2, 2.0)
        assert all(m.mode == MODE_RESET for m in node.motors) and node.plant.tau == [0.0, 0.0]
        # hil sim's final report (the vcan stage reads it) names the states and torques
        report = json.loads(_sim_report(node))
        assert [(d["state"], d["torque"]) for d in report["drives"]] == [("TIMED_OUT", 0.0)] * 2
        io.disable(1.0)
        assert [d["state"] for d in json.loads(_sim_report(node))["drives"]] == ["RESET"] * 2


def test_set_zero_is_answered_when_stopped_and_refused_in_run_mode(rig):
    check_set_zero(*rig[:2], "run mode")  # type 6
