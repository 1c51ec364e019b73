"""The MIT-protocol profile (T-Motor AK, CubeMars) against its simulated firmware.

Expected bytes and values come from Katz's ``unpack_cmd``/``pack_reply`` and
``float_to_uint``/``uint_to_float`` worked by hand or recomputed here in numpy float32,
the run from the CAN-free closed loop (:func:`hil.experiment.closed_loop`).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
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
    inject_at,
    reference_run,
    rig_config,
    run_figures,
    run_recorded,
    toward_zero,
    until,
    wire_reference,
)
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.mit_node import MitNode
from hil.budget import FrameSpec, cycle_time_s, frame_time_s
from hil.config import load_section
from hil.drives import mit as mit_profile
from hil.drives.mit import MitIO
from hil.errors import ConfigError, ProtocolError, StartupError
from hil.plugins import DriveContext
from hil.protocols.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    MODELS,
    SET_ZERO,
    Codec,
    Command,
    MitConfig,
    Reply,
)
from hil.protocols.state import DriveState
from hil.runconfig import load_run_config
from hil.safety import FaultReason

CONFIG = ROOT / "config/sim_mit.toml"
F = np.float32


def mit_config(**overrides):
    return rig_config("config/sim_mit.toml", **overrides)


def decoded_torques(t_max: float) -> np.ndarray:
    """Every 12-bit code's torque as the firmware computes it: ``x * span / 4095 + lo``,
    each operation in float32 (C ``float``)."""
    x = np.arange(4096, dtype=F)
    return (x * F(2 * t_max)) / F(4095) + F(-t_max)


# --------------------------------------------------------------------------- the codec


def test_mode_frames_are_the_firmwares_magic_words():
    assert ENTER_MOTOR_MODE.hex() == "fffffffffffffffc"
    assert EXIT_MOTOR_MODE.hex() == "fffffffffffffffd"
    assert SET_ZERO.hex() == "fffffffffffffffe"


def test_command_golden_bytes():
    """AK80-9 (±12.5 rad, ±50 rad/s, kp ≤ 500, kd ≤ 5, ±18 N m): p = 0 → trunc(12.5 ·
    65535 / 25) = 32767 = 0x7FFF; v = 0 → trunc(50 · 4095 / 100) = 2047 = 0x7FF; kp = 250
    → 2047; kd = 5 → 4095; t = 18 → 4095; packed big-endian 16|12|12|12|12."""
    c = Codec(MODELS["AK80-9"])
    assert c.encode_command(Command(0.0, 0.0, 250.0, 5.0, 18.0)).hex() == "7fff7ff7ffffffff"
    # p = -12.5 → 0; v = 50 → 4095; kp = 0; kd = 0; t = -18 → 0
    assert c.encode_command(Command(-12.5, 50.0, 0.0, 0.0, -18.0)).hex() == "0000fff000000000"
    # torque only: kp = kd = 0, p and v at their mid codes, t = 9 N m: the largest code
    # whose value is ≤ 9: trunc(27 · 4095 / 36) = 3071 (→ 8.9978 N m) = 0xBFF
    assert c.encode_torque(9.0).hex() == "7fff7ff000000bff"


def test_reply_golden_bytes_and_decode():
    """``pack_reply``: id, p 16, v 12, t 12 (6 bytes); CubeMars adds temperature, error."""
    c = Codec(MODELS["AK80-9"])
    assert c.encode_reply(Reply(2, 0.0, 0.0, 0.0)).hex() == "027fff7ff7ff"
    assert c.encode_reply(Reply(2, 0.0, 0.0, 0.0, 41, 1), 8).hex() == "027fff7ff7ff2901"
    r = c.decode_reply(bytes.fromhex("03ffff000fff"))
    assert (r.motor, r.p, r.v, r.t) == (3, 12.5, -50.0, 18.0)
    r8 = c.decode_reply(bytes.fromhex("0300000000002902"), 8)
    assert (r8.p, r8.t, r8.temperature, r8.error) == (-12.5, -18.0, 41, 2)


def test_a_reply_beyond_its_range_spills_as_the_firmware_packs_it():
    """No range check in ``pack_reply``: 13 rad on a ±12.5 rad field wraps to about
    −12 rad (the code's low 16 bits), which the host's unwrapping then follows."""
    c = Codec(MODELS["AK80-9"])
    r = c.decode_reply(c.encode_reply(Reply(1, 13.0, 0.0, 0.0)))
    assert r.p == pytest.approx(13.0 - 25.0, abs=2e-3)


def test_values_out_of_range_and_bad_lengths_are_refused():
    c = Codec(MODELS["AK80-9"])
    for cmd in (
        Command(12.6, 0, 0, 0, 0),
        Command(0, -50.1, 0, 0, 0),
        Command(0, 0, 501.0, 0, 0),
        Command(0, 0, 0, -0.1, 0),
        Command(0, 0, 0, 0, 18.01),
        Command(0, 0, 0, 0, math.nan),
    ):
        with pytest.raises(ProtocolError):
            c.encode_command(cmd)
    with pytest.raises(ProtocolError, match="8 bytes"):
        c.decode_command(bytes(7))
    with pytest.raises(ProtocolError, match="6 bytes"):
        c.decode_reply(bytes(8))
    with pytest.raises(ProtocolError, match="8 bytes"):
        c.decode_reply(bytes(6), 8)


@settings(max_examples=400, deadline=None)
@given(
    model=st.sampled_from(sorted(MODELS)),
    share=st.floats(0.0, 1.0),
    frac=st.floats(-1.0, 1.0),
)
def test_a_sent_torque_never_exceeds_the_request_nor_tau_max(model, share, frac):
    """|decoded| ≤ |requested| ≤ tau_max, with the sign kept, and the code is the best
    one that does so; below the field's smallest magnitude (T/4095, codes 2047/2048: no
    code is 0) the smallest magnitude of the request's sign goes out."""
    m = MODELS[model]
    codec = Codec(m)
    table = decoded_torques(m.t_max)
    floor = float(table[2048])
    assert float(table[2047]) == -floor  # the mid codes straddle zero
    tau_max = 10 * floor + share * (m.t_max - 10 * floor)
    req = frac * tau_max
    data = codec.encode_torque(req)
    code = (data[6] & 0xF) << 8 | data[7]
    dec = float(table[code])
    assert abs(dec) <= tau_max
    if abs(req) >= floor:
        assert abs(dec) <= abs(req) and dec * req > 0
        nxt = code + 1 if req > 0 else code - 1  # the next code away from zero
        assert not 0 <= nxt <= 4095 or abs(float(table[nxt])) > abs(req)
    else:
        assert abs(dec) == floor and (dec > 0) == (req >= 0)


@settings(max_examples=200, deadline=None)
@given(
    p=st.floats(-12.5, 12.5),
    v=st.floats(-50.0, 50.0),
    kp=st.floats(0.0, 500.0),
    kd=st.floats(0.0, 5.0),
)
@example(p=0.0, v=-43.748, kp=0.0, kd=0.0)
@example(p=0.0, v=-43.7484755, kp=0.0, kd=0.0)  # rounds up to a code's float32 value
def test_command_round_trip_truncates_by_less_than_one_step(p, v, kp, kd):
    """Truncation loses less than one step, give or take the float32 rounding of the
    request and of the firmware's arithmetic (``float_to_uint`` takes a C ``float``): a
    request just below a code's value rounds to it in float32 yet truncates to the code
    below. The bound is in float64 (Python floats), against the field's float32 unit."""
    c = Codec(MODELS["AK80-9"])
    got = c.decode_command(c.encode_command(Command(p, v, kp, kd, 0.0)))
    for x, y, span, bits in ((p, got.p, 25, 16), (v, got.v, 100, 12), (kp, got.kp, 500, 12),
                             (kd, got.kd, 5, 12)):  # fmt: skip
        step = span / ((1 << bits) - 1)
        ulp = 2 * float(np.spacing(np.float32(span)))  # two float32 units at the span
        assert -ulp <= float(x) - float(y) <= step + ulp, (x, y, step)


def test_config_table_refuses_nonsense():
    ok = load_section(MitConfig, {"node_ids": [1, 2], "models": ["AK60-6", "AK70-10"]}, "t")
    assert ok.models == ("AK60-6", "AK70-10")
    for table, msg in (
        ({"node_ids": [1, 1], "models": ["AK80-9"] * 2}, "unique"),
        ({"node_ids": [1], "models": ["AK99"]}, "unknown motor model"),
        ({"node_ids": [1, 2], "models": ["AK80-9"]}, "one entry per node"),
        ({"node_ids": [1], "models": ["AK80-9"], "master_id": 1}, "master_id"),
        ({"node_ids": [1], "models": ["AK80-9"], "reply_bytes": 7}, "reply_bytes"),
        ({"node_ids": [300], "models": ["AK80-9"]}, "255"),
    ):
        with pytest.raises(ConfigError, match=msg):
            load_section(MitConfig, table, "t", "mit")


def test_a_tau_max_beyond_the_motors_range_is_refused_at_load(tmp_path):
    """A 4:1 stage puts 150 N m at 37.5 N m on the AK70-10 (±25 N m): refused, named."""
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        shutil.copy(ROOT / "config" / f, tmp_path / f)
    text = CONFIG.read_text().replace("ratio = [8.0, 1.0]", "ratio = [4.0, 1.0]")
    (tmp_path / "run.toml").write_text(text)
    with pytest.raises(ConfigError, match=r"tau_max\[0\] is 37.5 N m .* AK70-10's ±25"):
        load_run_config(tmp_path / "run.toml")


def test_the_bus_budget_of_a_six_dof_mit_arm_on_one_bus(capsys):
    """Davis et al. (2007) eq. (1), 11-bit ids: an 8-byte command is 34 + 64 + 13 +
    ⌊97/4⌋ = 135 bits, a 6-byte reply 34 + 48 + 13 + ⌊81/4⌋ = 115 bits: 250 µs per motor
    at 1 Mbit/s, 1.5 ms for six, so 70 % of the bus holds up to 466 Hz."""
    cfg = mit_config()
    section = MitConfig(node_ids=tuple(range(1, 7)), models=("AK80-9",) * 6)
    ctx = DriveContext(cfg, section, tuple(range(6)), (10.0,) * 6, (18.0,) * 6)
    frames = mit_profile.frames(ctx)
    assert frame_time_s(FrameSpec(8), 1_000_000) == pytest.approx(135e-6)
    assert frame_time_s(FrameSpec(6), 1_000_000) == pytest.approx(115e-6)
    wire = cycle_time_s(frames, 1_000_000, None)
    assert wire == pytest.approx(6 * 250e-6)
    cube = MitConfig(node_ids=section.node_ids, models=section.models, reply_bytes=8)
    ctx8 = dataclasses.replace(ctx, section=cube)
    wire8 = cycle_time_s(mit_profile.frames(ctx8), 1_000_000, None)
    with capsys.disabled():
        print(
            f"\n  6 MIT motors on 1 Mbit/s: {wire * 1e6:.0f} us per cycle (6-byte replies), "
            f"{wire8 * 1e6:.0f} us (8-byte); within 70 %: up to {0.7 / wire:.0f} Hz / "
            f"{0.7 / wire8:.0f} Hz; at 400 Hz {100 * wire * 400:.0f} % / {100 * wire8 * 400:.0f} %"
        )
    assert math.floor(0.7 / wire) == 466


# --------------------------------------------------------------------------- a run


def mit_reference(cfg, steps):
    """The CAN-free closed loop with what the MIT wire does: positions through the 16-bit
    field (float32, truncating), torques through the 12-bit one toward zero, both at the
    motor (ratio 8 on joint 1), and the torque of sample k acting one period later (the
    reply to command k is the sample of cycle k + 1)."""
    ratios = list(cfg.transmission.ratio)
    models = [MODELS[m] for m in cfg.mit.models]
    tables = [decoded_torques(m.t_max) for m in models]

    def pos(j: int, q: float) -> float:
        p = F(q * ratios[j])
        code = int((p - F(-12.5)) * F(65535) / F(25))
        return float(F(code) * F(25) / F(65535) + F(-12.5)) / ratios[j]

    def torque(j: int, u: float) -> float:
        return toward_zero(tables[j], u / ratios[j], 2048) * ratios[j]

    return wire_reference(cfg, steps, by_joint(pos), by_joint(torque))


def test_lockstep_run_is_the_closed_loop_one_period_late_and_the_paper_figures(capsys):
    """The paper's regulation (q_d = 45°, 45°) through the MIT motors in lockstep equals
    the closed loop with the wire's quantizers and one period of delay; beside the default
    (SYNC) profile's run, settle time and max |u|."""
    cfg = mit_config(run={"duration_s": 10.0})
    rec = reference_run(cfg, mit_reference, 4000)
    from can_helpers import demo_config

    dcfg = demo_config(run={"duration_s": 10.0})
    _, drec = run_recorded(dcfg)
    settle, umax = run_figures(capsys, "    MIT", cfg, rec)
    run_figures(capsys, "default", dcfg, drec)
    assert settle is not None
    assert np.all(umax <= np.asarray(cfg.safety.tau_max))


def test_dry_run_polls_the_motors_in_rest_mode_and_sends_no_torque():
    cfg = mit_config(run={"dry_run": True, "duration_s": 0.5})
    box = {}
    rep, rec = run_recorded(cfg, sim_hook=lambda node: box.setdefault("node", node))
    node = box["node"]
    assert rep.stats.stale_cycles == 0 and not rep.stats.fault
    assert not any(m.motor_mode for m in node.motors)
    # 200 cycles: the first reads the start-up replies, each other one polls both motors
    assert node.counters.commands == 0 and node.counters.ignored_commands == 2 * 199
    assert np.all(rec["tau"] == 0.0)


def test_a_motor_error_code_trips_the_host_and_zeroes_torque():
    cfg = mit_config()
    box = {}
    hook = inject_at(box, 1, 200, lambda node: node.inject_fault(0, 2))  # over-current
    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT
    assert "node 1" in s.fault and "0x0002" in s.fault, s.fault
    node = box["node"]
    assert not node.motors[0].motor_mode and node.plant.tau[0] == 0.0
    assert not node.motors[1].motor_mode  # the host's disable reached the other one
    k = s.fault_cycle
    assert np.all(rec["tau"][rec["cycle"] > k] == 0.0)


# --------------------------------------------------------------------------- host and twin by hand


@pytest.fixture
def rig():
    """A MitIO and a MitNode (real time, its own thread) on a private virtual channel;
    the plant is the bare arm (no transmission): motor units are joint units."""
    cfg = mit_config(sim={"watchdog_timeout_s": 0.2})
    timing = NodeTiming(cfg.run.period_s, TimeMode.REALTIME, 1.0, 0.2)
    twin = partial(MitNode, cfg=cfg.mit, timing=timing)
    with host_and_twin(cfg, twin, partial(MitIO, cfg=cfg.mit)) as r:
        yield r


def test_enable_command_and_the_firmwares_can_timeout(rig):
    """Torque only in motor mode; no frame for the CAN timeout zeroes it (motor mode kept,
    nothing latched), and the next command drives again."""
    io, node, _ = rig
    io.startup(1.0, enable=False)
    assert io.drive_state == [DriveState.DISABLED] * 2
    io.send_torques([1.0, 1.0], 0)  # rest mode: ignored, answered
    io.begin_cycle(1)
    assert io.collect(1, 0.5)
    assert node.counters.ignored_commands == 2 and node.plant.tau == [0.0, 0.0]
    io.enable(1.0)
    assert all(m.motor_mode for m in node.motors)
    hand_cycle(io, [1.0, 0.5], 2)
    assert until(lambda: node.plant.tau[1] != 0.0)
    assert node.plant.tau[0] == pytest.approx(1.0, abs=0.013)  # one 12-bit step of ±25 N m
    assert until(lambda: node.counters.timeouts == 2)  # after 200 ms of silence
    assert node.plant.tau == [0.0, 0.0]
    assert all(m.motor_mode for m in node.motors)
    hand_cycle(io, [1.0, 0.5], 3)
    assert until(lambda: node.plant.tau[1] != 0.0)
    assert node.plant.tau[1] == pytest.approx(0.5, abs=0.01)
    io.disable(1.0)
    assert io.drive_state == [DriveState.DISABLED] * 2 and node.plant.tau == [0.0, 0.0]


def test_hil_sims_final_report_names_each_motors_state_and_torque(rig):
    """``hil sim`` ends with a JSON report of every drive's state and applied torque (the
    vcan stage reads it): rest mode, motor mode, and a motor cut by its CAN timeout."""
    import json

    from hil.cli import _sim_report

    io, node, _ = rig
    io.startup(1.0, enable=False)
    assert [d["state"] for d in json.loads(_sim_report(node))["drives"]] == ["REST"] * 2
    io.enable(1.0)
    hand_cycle(io, [1.0, 0.5], 0)
    assert until(lambda: node.plant.tau[1] != 0.0)
    report = json.loads(_sim_report(node))
    assert [d["state"] for d in report["drives"]] in (["MOTOR_MODE"] * 2, ["TIMED_OUT"] * 2)
    assert until(lambda: node.counters.timeouts == 2)  # after 200 ms of silence
    report = json.loads(_sim_report(node))
    assert [(d["state"], d["torque"]) for d in report["drives"]] == [("TIMED_OUT", 0.0)] * 2


def test_enable_is_refused_by_a_motor_in_error(rig):
    io, node, _ = rig
    node.inject_fault(1, 4)  # under-voltage
    with pytest.raises(StartupError, match=r"node 2\) faulted, code 0x0004"):
        io.startup(1.0, enable=True)
    node.inject_fault(1, 0)  # the condition is gone
    io.reset(1.0)
    io.startup(1.0, enable=True)
    assert all(m.motor_mode for m in node.motors)


def test_bad_frames_are_not_obeyed_by_the_motor(rig):
    io, node, other = rig
    io.startup(1.0, enable=True)
    hand_cycle(io, [0.5, 0.5], 0)
    assert until(lambda: node.plant.tau[1] != 0.0)
    before = list(node.plant.tau)
    replies = node.counters.frames
    big = Codec(MODELS["AK80-9"]).encode_torque(10.0)
    for msg in (
        can.Message(arbitration_id=2, data=big[:7], is_extended_id=False),  # short
        can.Message(arbitration_id=2, data=big, is_extended_id=True),  # 29-bit id
        can.Message(arbitration_id=2, is_remote_frame=True, dlc=8, is_extended_id=False),
    ):
        other.send(msg)
    assert until(lambda: node.counters.bad_frames == 2 and node.counters.foreign_frames >= 1)
    time.sleep(0.05)  # and nothing more comes of them
    assert node.counters.frames == replies  # none obeyed, none answered
    assert node.plant.tau[1] == pytest.approx(before[1])


def test_the_host_flags_another_master_a_spoofed_reply_and_bad_replies(rig):
    io, node, other = rig
    io.startup(1.0, enable=False)
    node.stop()  # the twin is silent from here: every reply below is someone else's
    codec = Codec(MODELS["AK80-9"])
    io.send_torques([0.0, 0.0], 0)
    io.begin_cycle(1)
    other.send(can.Message(arbitration_id=0, data=codec.encode_reply(Reply(2, 1.0, 0, 0), 8)[:6],
                           is_extended_id=False))  # fmt: skip
    other.send(can.Message(arbitration_id=0, data=codec.encode_reply(Reply(2, 1.0, 0, 0), 8),
                           is_extended_id=False))  # fmt: skip
    other.send(can.Message(arbitration_id=0, data=codec.encode_reply(Reply(2, 2.0, 0, 0), 8),
                           is_extended_id=False))  # fmt: skip
    io.collect(1, 0.2)
    assert io.counters.bad_frames == 1  # 6 bytes where 8 are configured: not used
    assert io.fresh[1] and io.q[1] == pytest.approx(1.0, abs=1e-3)
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.SPOOFED_FEEDBACK
    io.clear_fault()
    other.send(can.Message(arbitration_id=1, data=codec.encode_torque(1.0), is_extended_id=False))
    io.receive(0.2)
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.FOREIGN_MASTER


def test_startup_names_a_silent_motor(rig):
    io, node, _ = rig
    node.stop()
    with pytest.raises(StartupError, match=r"no MIT reply .* joint 1 \(motor 1\): silent"):
        io.startup(0.2, enable=False)


def test_set_zero_is_answered_at_rest_and_refused_in_motor_mode(rig):
    check_set_zero(*rig[:2], "motor mode")  # FF…FE
