"""moteus over CAN-FD: the codec against mjbots' published example and the ``moteus``
package, the simulated servo's strictness, fault paths, and lockstep runs against the
CAN-free closed loop (:func:`hil.experiment.closed_loop`)."""

from __future__ import annotations

import math
import struct
import time
from functools import partial

import can
import numpy as np
import pytest
from can_helpers import (
    ROOT,
    by_joint,
    hand_cycle,
    host_and_twin,
    inject_at,
    reference_run,
    rig_config,
    run_figures,
    run_recorded,
    until,
    wire_reference,
)
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.moteus_node import KD, KP, Command, MoteusNode, Servo
from hil.drives.moteus import MoteusIO
from hil.errors import ConfigError, ProtocolError, StartupError
from hil.plugins import load_simulator
from hil.protocols import moteus as mp
from hil.protocols.state import DriveState
from hil.runconfig import load_run_config
from hil.safety import FaultReason

F = np.float32


def moteus_config(**overrides):
    return rig_config("config/sim_moteus.toml", **overrides)


# --------------------------------------------------------------------------- codec


def test_the_published_example_frame_and_reply_decode_to_their_annotations():
    """docs/protocol/can.md's example: the command's fields and the servo's reply."""
    cmd = bytes.fromhex("01000a07206000200150ff140400130d")
    assert mp.parse(cmd) == [
        ("write", 0x000, mp.INT8, 10),
        ("write", 0x020, mp.INT16, 0x0060),
        ("write", 0x021, mp.INT16, 0x0120),
        ("write", 0x022, mp.INT16, -176),
        ("read", 0x000, mp.INT16, 4),
        ("read", 0x00D, mp.INT8, 3),
    ]
    # "position = 96 = 3.456 degrees", "velocity = 288 = 25.92 dps", "torque = -1.76 N*m"
    assert math.degrees(2 * math.pi * mp.scaled(0x020, mp.INT16, 96)) == pytest.approx(3.456)
    assert 360 * mp.scaled(0x021, mp.INT16, 288) == pytest.approx(25.92)
    assert mp.scaled(0x022, mp.INT16, -176) == pytest.approx(-1.76)
    r = mp.decode_reply(bytes.fromhex("2404000a005000000170ff230d181400"))
    assert r.mode == 10 and r.fault == 0
    assert 360 * r.position == pytest.approx(2.88) and 360 * r.velocity == pytest.approx(23.04)
    assert r.torque == pytest.approx(-1.44) and r.voltage == 12 and r.temperature == 20
    assert mp.split_id(0x8001) == (0, 1, True) and mp.split_id(0x100) == (1, 0, False)


#: the moteus package 1.1.1's frames (Controller(id=1).make_position(feedforward_torque=
#: -2.5, kp_scale=0, kd_scale=0, maximum_torque=15, query=True), make_stop(query=True),
#: make_query()) and, by its Transport, the id 0x8001, extended, FD, BRS
PACKAGE = {
    "position": "01000a0c0422000020c000000000000000000000704111001f01130d",
    "stop": "01000011001f01130d",
    "query": "11001f01130d",
}


def test_frames_equal_the_moteus_packages_bytes_padded_with_nop():
    ours = {
        "position": mp.encode_position(-2.5, 15.0),
        "stop": mp.encode_stop(),
        "query": mp.encode_query(),
    }
    for name, hexdata in PACKAGE.items():
        raw = bytes.fromhex(hexdata)
        assert ours[name] == raw + b"\x50" * (mp.fd_length(len(raw)) - len(raw)), name
        assert len(ours[name]) in mp.FD_LENGTHS
    assert mp.arbitration_id(0, 1, True) == 0x8001 and mp.arbitration_id(3, 5, False) == 0x305


@given(
    st.floats(-100, 100, allow_nan=False, width=32),
    st.floats(0.125, 100, allow_nan=False, width=32),
)
def test_our_command_is_the_packages_for_any_torque(tau, limit):
    moteus = pytest.importorskip("moteus")
    c = moteus.Controller(id=1)
    pkg = c.make_position(
        feedforward_torque=tau, kp_scale=0.0, kd_scale=0.0, maximum_torque=limit, query=True
    ).data
    assert mp.encode_position(tau, limit) == mp.pad(pkg)


@given(
    st.sampled_from([0, 1, 10, 11]),
    st.floats(-1000, 1000, width=32),
    st.floats(-100, 100, width=32),
    st.floats(-50, 50, width=32),
    st.integers(0, 127),
)
def test_reply_round_trip_and_the_packages_parser(mode, p, v, t, fault):
    moteus = pytest.importorskip("moteus")
    r = mp.Reply(mode, p, v, t, 24.0, 35.0, fault)
    data = mp.encode_reply(r)
    assert mp.decode_reply(data) == r
    assert mp.decode_reply(data[: mp.REPLY_LEN]) == r  # unpadded
    regs = moteus.protocol.parse_registers(data).response
    assert regs[0x000] == mode and regs[0x00F] == fault
    assert (regs[0x001], regs[0x002], regs[0x003]) == (p, v, t)
    assert regs[0x00D] == 24.0 and regs[0x00E] == 35.0


@given(st.floats(-1e6, 1e6, allow_nan=False))
def test_a_torque_on_the_wire_is_never_larger_than_asked(x):
    y = mp.f32_toward_zero(x)
    assert abs(y) <= abs(x) and float(F(y)) == y
    assert abs(x - y) <= abs(float(np.spacing(F(x)))) + 1e-45


def test_fd_lengths_parser_errors_and_config():
    assert [mp.fd_length(n) for n in (0, 8, 9, 13, 22, 28, 33, 49, 64)] == [
        0, 8, 12, 16, 24, 32, 48, 64, 64,
    ]  # fmt: skip
    with pytest.raises(ProtocolError):
        mp.fd_length(65)
    with pytest.raises(ProtocolError, match="cut short") as e:
        mp.parse(bytes.fromhex("01000a0c04220000"))  # the float cut after 2 bytes
    assert e.value.args[1] == [("write", 0, 0, 10)]  # what came before it stands
    with pytest.raises(ProtocolError, match="unknown subframe type 0x60"):
        mp.parse(b"\x60")
    with pytest.raises(ProtocolError, match="varuint"):
        mp.parse(b"\x0c")
    with pytest.raises(ProtocolError, match="read error 1 on register 0x00e"):
        mp.decode_reply(b"\x21\x00\x0a\x31\x0e\x01")
    for bad in ({"node_ids": [0]}, {"node_ids": [127]}, {"node_ids": [1, 1]},
                {"source_id": 1, "node_ids": [1]}):  # fmt: skip
        with pytest.raises(ConfigError):
            rig_config("config/sim_moteus.toml", moteus=bad)


def test_a_moteus_group_on_a_classic_bus_is_refused_at_load(tmp_path):
    text = (ROOT / "config/sim_moteus.toml").read_text()
    text = text.replace("fd = true", "fd = false").replace("data_bitrate = 5000000", "")
    path = tmp_path / "classic.toml"
    path.write_text(text.replace('"robot_arm2dof.toml"', f'"{ROOT}/config/robot_arm2dof.toml"')
                    .replace('"spsdc_ga.toml"', f'"{ROOT}/config/spsdc_ga.toml"'))  # fmt: skip
    with pytest.raises(ConfigError, match=r"\[bus\]: moteus servos need CAN-FD: set fd = true"):
        load_run_config(path)


def test_an_fd_bus_on_a_classic_socketcan_channel_is_one_clear_error(tmp_path, monkeypatch):
    """Linux shows each interface's mtu in sysfs: 16 is classic CAN, 72 CAN FD."""
    from hil import bus as hil_bus
    from hil.bus import BusConfig, open_bus
    from hil.errors import BusError

    for name, mtu in (("vcan7", 16), ("vcan8", 72)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "mtu").write_text(f"{mtu}\n")
    monkeypatch.setattr(hil_bus, "SYSFS_NET", tmp_path)
    cfg = BusConfig(interface="socketcan", channel="vcan7", fd=True)
    with pytest.raises(BusError, match=r"'vcan7' carries classic CAN only \(mtu 16\).*mtu 72"):
        open_bus(cfg)
    fd72 = BusConfig(interface="socketcan", channel="vcan8", fd=True)
    classic = BusConfig(interface="socketcan", channel="vcan7")
    assert hil_bus.fd_mtu_problem(fd72) is None and hil_bus.fd_mtu_problem(classic) is None


@pytest.mark.parametrize("interface", ["virtual", "hil_inproc"])
def test_the_buses_carry_fd_frames(interface):
    """A 64-byte FD frame with bit rate switch arrives as sent, on both test buses."""
    ch = f"fd-{interface}-{time.monotonic_ns()}"
    a = can.Bus(interface=interface, channel=ch)
    b = can.Bus(interface=interface, channel=ch)
    try:
        data = bytes(range(64))
        a.send(can.Message(arbitration_id=0x8001, is_extended_id=True, data=data, is_fd=True,
                           bitrate_switch=True))  # fmt: skip
        m = b.recv(1.0)
        assert m is not None and m.is_fd and m.bitrate_switch and bytes(m.data) == data
        assert m.arbitration_id == 0x8001 and m.is_extended_id
    finally:
        a.shutdown()
        b.shutdown()


# --------------------------------------------------------------------------- host and twin


@pytest.fixture
def rig():
    """A MoteusIO and a MoteusNode (real time, its own thread) on a private virtual
    channel; the plant is the bare arm (no transmission): servo units are joint units."""
    cfg = moteus_config()
    timing = NodeTiming(cfg.run.period_s, TimeMode.REALTIME, 1.0, 0.1)
    twin = partial(MoteusNode, cfg=cfg.moteus, timing=timing)
    with host_and_twin(cfg, twin, partial(MoteusIO, cfg=cfg.moteus, max_torque=[15.0] * 2)) as r:
        yield r


def _ask(other, data, dest=1, reply=True):
    """Send ``data`` to servo ``dest`` from source 5; the servo's answer, or None."""
    arb = mp.arbitration_id(5, dest, reply)
    other.send(can.Message(arbitration_id=arb, is_extended_id=arb > 0x7FF, data=mp.pad(data),
                           is_fd=True, bitrate_switch=True))  # fmt: skip
    end = time.monotonic() + (0.5 if reply else 0.15)
    while time.monotonic() < end:
        m = other.recv(0.05)
        if m is not None and m.arbitration_id == (dest << 8 | 5):
            return m
    return None


def test_torque_in_position_mode_and_the_watchdog_latches_timeout(rig):
    """The feed-forward torque is what the servo applies (kp = kd scale 0); no command for
    servo.default_timeout_s latches mode 11 with no torque, which a position command does
    not leave and a stop does."""
    io, node, _ = rig
    io.startup(1.0, enable=False)
    assert io.drive_state == [DriveState.DISABLED] * 2
    io.enable(1.0)
    assert io.drive_state == [DriveState.ENABLED] * 2
    hand_cycle(io, [1.25, -0.5], 0)
    assert until(lambda: node.plant.tau == [1.25, -0.5])
    hand_cycle(io, [1.25, -0.5], 1)
    hand_cycle(io, [1.25, -0.5], 2)  # a reply reports the servo as the frame found it
    assert io.tau_meas == [1.25, -0.5] and io.temp_c == [30.0, 30.0]
    assert until(lambda: node.counters.timeouts == 2)  # 100 ms without a command
    assert node.plant.tau == [0.0, 0.0]
    hand_cycle(io, [1.0, 1.0], 3)  # answered (mode 11), not obeyed
    io.begin_cycle(4)
    io.collect(4, 0.5)
    assert io.drive_state == [DriveState.TIMEOUT] * 2 and node.plant.tau == [0.0, 0.0]
    assert "position timeout (mode 11" in io.drive_fault.text
    io.reset(1.0)  # stop mode: out of timeout
    io.enable(1.0)
    hand_cycle(io, [0.75, 0.75], 5)
    assert until(lambda: node.plant.tau == [0.75, 0.75])
    io.disable(1.0)
    assert until(lambda: node.plant.tau == [0.0, 0.0])


def test_the_servo_refuses_what_the_firmware_refuses(rig):
    """Unknown and read-only registers are errors in the reply; a subframe cut short is
    not obeyed; without the reply bit nothing is answered; a reply subframe ends a frame."""
    io, node, other = rig
    node.watchdog_s = 60.0  # the frames below come slower than the loop's
    io.startup(1.0, enable=True)
    hand_cycle(io, [0.5, 0.5], 0)
    assert until(lambda: node.plant.tau[0] == 0.5)
    m = _ask(other, b"\x01\x77\x00" + b"\x01\x01\x00" + b"\x11\x55")  # write 0x077, 0x001; read
    assert m is not None and m.is_fd and len(m.data) in mp.FD_LENGTHS
    assert mp.parse(m.data) == [("write_error", 0x77, 0, 1), ("write_error", 0x01, 0, 2),
                                ("read_error", 0x55, 0, 1)]  # fmt: skip
    # position mode with a torque of 9 N m whose float is cut short: the torque not obeyed
    m = _ask(other, b"\x01\x00\x0a\x0d\x22" + struct.pack("<f", 9.0)[:3])
    assert node.counters.malformed == 1 and m is not None
    assert node.servos[0].cmd.ff == 0.0 and abs(node.plant.tau[0]) < 9.0
    # a frame cut before its mode value changes nothing, and no reply bit: no answer
    node.servos[0].cmd.ff = 0.5
    assert _ask(other, b"\x01\x00", reply=False) is None
    assert node.counters.malformed == 2 and node.servos[0].cmd.ff == 0.5
    # a reply subframe from a host ends the frame: the position command after it not obeyed
    before = node.counters.commands
    _ask(other, b"\x21\x00\x0a" + mp.encode_position(7.0, 15.0))
    assert node.counters.malformed == 3 and node.counters.commands == before
    # mode 16 does not exist: unknown-register error, nothing changes
    m = _ask(other, b"\x01\x00\x10")
    assert mp.parse(m.data)[0] == ("write_error", 0, 0, 1) and node.servos[0].mode == 10


def test_a_nan_position_holds_the_control_position_and_a_nan_velocity_is_zero():
    """registers.md 0x020: NaN (or the most negative integer) is "use the current position
    value": entering position mode, the measured one; in it, the control position the
    last command left, advanced at its velocity. 0x021: NaN velocity is 0.0."""
    s = Servo(1, 15.0)
    s.take(Command(position=math.nan, velocity=math.nan), 0.25, 1.0)
    assert s.control == 0.25 and s.cmd.velocity == 0.0
    assert s.compute(0.25, 0.0, 1.5) == 0.0  # where it was: no torque
    assert s.compute(0.20, 0.1, 1.5) == pytest.approx(KP * 0.05 - KD * 0.1)  # pulled back
    s.take(Command(position=0.5, velocity=0.1), 0.2, 2.0)  # a position sets it, and it moves
    assert s.control_position(2.5) == pytest.approx(0.55)
    s.take(Command(position=math.nan), 0.9, 3.0)  # NaN in position mode: kept, not measured
    assert s.control == pytest.approx(0.6) and s.control_position(4.0) == pytest.approx(0.6)


@pytest.mark.parametrize("data", [
    struct.pack("<ff", math.nan, math.nan), struct.pack("<hh", -32768, -32768),
], ids=["float NaN", "int16 most negative"])  # fmt: skip
def test_a_position_left_out_on_the_wire_holds_the_servo_where_it_is(rig, data):
    """A position command with position and velocity "unset" (as mjbots' client sends a
    position left out) holds the servo where it is: a finite torque, the arm finite."""
    typ = b"\x0e" if len(data) == 8 else b"\x06"  # write 2 floats / 2 int16 from 0x020
    _held_where_it_was(rig, b"\x01\x00\x0a" + typ + b"\x20" + data + b"\x11\x00")


def test_the_moteus_clients_position_left_out_holds_the_servo(rig):
    """mjbots' own client: ``make_position()`` with position and velocity left out, its
    frame as the package builds it, sent to the twin."""
    moteus = pytest.importorskip("moteus")
    pkg = moteus.Controller(id=1).make_position(position=math.nan, velocity=math.nan, query=True)
    _held_where_it_was(rig, pkg.data)


def _held_where_it_was(rig, frame):
    """``frame`` enters position mode at servo 1 with the position left out: the control
    position is where the servo was, the velocity 0, the torque and the arm finite."""
    _, node, other = rig
    node.watchdog_s = 60.0
    before = node.plant.q[0] / (2 * math.pi)
    assert _ask(other, frame) is not None
    assert until(lambda: node.servos[0].mode == 10)
    time.sleep(0.2)
    assert all(math.isfinite(v) for v in [*node.plant.q, *node.plant.tau])
    assert abs(node.servos[0].control - before) < 0.01 and node.servos[0].cmd.velocity == 0.0
    assert abs(node.plant.tau[0]) <= 15.0


def test_a_fault_refuses_enable_with_its_code_and_a_stop_clears_it(rig):
    io, node, _ = rig
    node.inject_fault(1, 38)  # over temperature
    with pytest.raises(StartupError, match=r"servo 2 of joint 2: fault 38 \(over temperature\)"):
        io.startup(1.0, enable=True)  # the stop's reply reports the fault; the stop clears it
    assert node.servos[1].mode == mp.Mode.STOPPED
    io.clear_fault()
    with pytest.raises(StartupError, match=r"did not enter position mode: .*fault 38"):
        io.enable(1.0)  # the cause stands: the position command faults the servo again
    assert node.servos[1].mode == mp.Mode.FAULT and node.plant.tau[1] == 0.0
    node.inject_fault(1, 0)  # the cause is gone
    io.reset(1.0)  # a stop
    io.startup(1.0, enable=True)
    assert [s.mode for s in node.servos] == [10, 10]


def _silent_twin_cycle(io, node):
    """Start-up, then the twin stopped and cycle 1 begun: every reply after is another's."""
    io.startup(1.0, enable=False)
    node.stop()
    io.send_torques([0.0, 0.0], 0)
    io.begin_cycle(1)


def test_the_host_flags_another_master_and_a_spoofed_reply(rig):
    io, node, other = rig
    _silent_twin_cycle(io, node)
    for p in (0.25, 0.5):
        data = mp.encode_reply(mp.Reply(0, p, 0.0, 0.0, 24.0, 30.0, 0))
        other.send(can.Message(arbitration_id=0x200, data=data, is_fd=True, is_extended_id=False))
    io.collect(1, 0.2)
    assert io.fresh[1] and io.q[1] == pytest.approx(0.25 * 2 * math.pi)
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.SPOOFED_FEEDBACK
    io.clear_fault()
    arb = mp.arbitration_id(9, 1, True)
    other.send(can.Message(arbitration_id=arb, data=mp.encode_position(5.0, 15.0), is_fd=True))
    io.receive(0.2)
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.FOREIGN_MASTER


def test_a_reply_in_classic_can_or_under_another_prefix_is_not_a_servos(rig):
    """A servo answers our CAN-FD frames in CAN-FD, under our prefix (0): a classic frame
    or a prefixed one on a reply id is another node's, counted, never a position (each
    was once taken as joint 1's, an 11° jump)."""
    io, node, other = rig
    _silent_twin_cycle(io, node)
    data = mp.encode_reply(mp.Reply(0, 0.25, 0.0, 0.0, 24.0, 30.0, 0))
    foreign = io.counters.foreign_frames
    other.send(can.Message(arbitration_id=0x100, data=data[:8], is_extended_id=False))
    other.send(can.Message(arbitration_id=0x10100, data=data, is_fd=True, is_extended_id=True))
    assert not io.collect(1, 0.1)  # neither answered for servo 1
    assert not io.fresh[0] and io.counters.foreign_frames == foreign + 2
    assert io.bus_fault is None


# --------------------------------------------------------------------------- runs


def moteus_reference(cfg, steps):
    """The CAN-free closed loop with the moteus wire: positions as float32 revolutions at
    the servo, torques float32 toward zero at the servo (ratio 10, direction -1 on joint
    2), and the torque of sample k acting one period later (the reply to command k is the
    sample of cycle k + 1)."""
    ratio = list(cfg.transmission.ratio)
    sign = list(cfg.transmission.direction)
    turn = 2 * math.pi

    def pos(j: int, q: float) -> float:
        return float(F(sign[j] * q * ratio[j] / turn)) * turn * sign[j] / ratio[j]

    def torque(j: int, u: float) -> float:
        t = sign[j] * u / ratio[j]
        return sign[j] * mp.f32_toward_zero(t) * ratio[j]

    return wire_reference(cfg, steps, by_joint(pos), by_joint(torque))


def test_lockstep_run_is_the_closed_loop_one_period_late_and_settles(capsys):
    """The paper's regulation (q_d = 45°, 45°) through moteus servos in lockstep: the
    closed loop with float32 fields and one period of delay; it settles."""
    cfg = moteus_config(run={"duration_s": 10.0})
    rec = reference_run(cfg, moteus_reference, 4000)
    settle, umax = run_figures(capsys, "moteus", cfg, rec)
    assert settle is not None and np.all(umax <= np.asarray(cfg.safety.tau_max))


def test_the_torques_on_the_wire_are_the_records():
    """A listener on the in-process bus decodes every command: after the enable's zero,
    one per cycle, its torque geared back to the joint the recorded one, never more, then
    the shutdown's zero before the stop."""
    cfg = moteus_config(run={"duration_s": 0.5})
    tap = can.Bus(interface="hil_inproc", channel=cfg.bus.channel)
    try:
        rep, rec = run_recorded(cfg)
        frames = []
        while (m := tap.recv(0.1)) is not None:
            frames.append(m)
    finally:
        tap.shutdown()
    assert not rep.stats.fault
    ratio, sign = cfg.transmission.ratio, cfg.transmission.direction
    for j, servo in enumerate(cfg.moteus.node_ids):
        wire = [t for m in frames if m.arbitration_id == 0x8000 | servo
                and (t := mp.command_torque(m.data)) is not None]  # fmt: skip
        assert all(m.is_fd and m.bitrate_switch for m in frames)
        assert wire[0] == 0.0 and wire[-1] == 0.0 and len(wire) == 1 + 200 + 1
        joint = np.array(wire[1:-1]) * ratio[j] * sign[j]
        tol = np.abs(np.spacing(F(rec["tau"][:, j] / ratio[j]))) * ratio[j]
        assert np.all(np.abs(joint - rec["tau"][:, j]) <= tol)
        assert np.all(np.abs(joint) <= np.abs(rec["tau"][:, j]) * (1 + 1e-12))
        assert np.any(joint != 0.0)


def test_a_servo_fault_trips_the_run_naming_the_code():
    cfg = moteus_config()
    box = {}
    hook = inject_at(box, 0x8001, 200, lambda node: node.inject_fault(0, 33))
    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT
    assert "fault 33 (motor driver fault)" in s.fault, s.fault
    node = box["node"]
    assert node.plant.tau[0] == 0.0 and node.servos[1].mode == mp.Mode.STOPPED
    assert np.all(rec["tau"][rec["cycle"] > s.fault_cycle] == 0.0)


def test_a_silent_host_times_the_servos_out():
    """Lockstep: no frame for [sim] silence_timeout_s of wall time is the host gone; the
    servos latch timeout mode (the watchdog on a clock that does not stand still)."""
    cfg = moteus_config(sim={"silence_timeout_s": 0.05})
    node = load_simulator().make_nodes(cfg, [can.Bus(interface="virtual", channel="x-silent")],
                                       lockstep=True)[0]  # fmt: skip
    node.boot()
    for s in node.servos:
        s.mode = mp.Mode.POSITION
    node.timers(time.monotonic(), True)
    node.timers(time.monotonic() + 0.1, False)
    assert [s.mode for s in node.servos] == [11, 11] and node.counters.timeouts == 2
    node.bus.shutdown()


def test_dry_run_polls_without_a_command():
    cfg = moteus_config(run={"dry_run": True, "duration_s": 0.5})
    box = {}
    rep, rec = run_recorded(cfg, sim_hook=lambda node: box.setdefault("node", node))
    node = box["node"]
    assert rep.stats.stale_cycles == 0 and not rep.stats.fault
    assert node.counters.commands == 0 and all(s.mode == 0 for s in node.servos)
    assert np.all(rec["tau"] == 0.0)
    # start-up's stop, a query per servo in each cycle after the first (which takes the
    # stop's replies), the final stop; each query to the first servo is a period
    assert node.counters.frames == 2 * (1 + 199 + 1)
    assert node.now() == pytest.approx(199 * cfg.run.period_s)
