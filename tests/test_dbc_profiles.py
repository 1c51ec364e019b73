"""`hil dbc --config` for every drive profile: the DBC decodes the rig's own frames.

Each shipped sim config is run in lockstep with its twins on a virtual bus and every
frame either side sent is tapped; each one whose id the DBC has is decoded by cantools
and by the project's codec, and the two agree within one quantization step (the
signal's scale). The expected scales come from the vendors' formulas (MIT's and
Robstride's ``raw · (max − min) / (2^bits − 1) + min``, CiA 402's counts per revolution
and per mille of the rated torque), not from the layouts under test. Before, ``hil dbc``
refused every config but the default protocol's ("CiA 402 drives are described by their
EDS", for ODrive and MIT too).
"""

from __future__ import annotations

import math
import struct
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from can_helpers import ROOT, SIM_CONFIGS, tapped_run

from hil.protocols import default, mit, moteus, odrive, robstride

CONFIGS = {k: v for k, v in SIM_CONFIGS.items() if k != "mixed"}

#: Message and signal names of ODrive's own DBC (odriverobotics/ODrive,
#: tools/odrive-cansimple.dbc, VERSION "0.5.6"): "BO_ 1 Axis0_Heartbeat: 8 ODrive_Axis0"
#: with "SG_ Axis_State : 32|8@1+" and "SG_ Axis_Error : 0|32@1+"; "BO_ 7
#: Axis0_Set_Axis_State" with "SG_ Axis_Requested_State : 0|32@1+"; "BO_ 9
#: Axis0_Get_Encoder_Estimates" with "SG_ Vel_Estimate : 32|32@1+" and "SG_ Pos_Estimate :
#: 0|32@1+", both "SIG_VALTYPE_ 9 ... : 1" (IEEE float); "BO_ 11 Axis0_Set_Controller_Mode"
#: with "SG_ Input_Mode : 32|32@1+" and "SG_ Control_Mode : 0|32@1+"; "BO_ 14
#: Axis0_Set_Input_Torque" with "SG_ Input_Torque : 0|32@1+" (float); "BO_ 24
#: Axis0_Clear_Errors". Message ids are ``node << 5 | cmd`` (Axis1_Heartbeat is BO_ 33).
ODRIVE_DBC = {
    "Heartbeat": (1, {"Axis_Error": (0, 32), "Axis_State": (32, 8)}),
    "Set_Axis_State": (7, {"Axis_Requested_State": (0, 32)}),
    "Get_Encoder_Estimates": (9, {"Pos_Estimate": (0, 32), "Vel_Estimate": (32, 32)}),
    "Set_Controller_Mode": (11, {"Control_Mode": (0, 32), "Input_Mode": (32, 32)}),
    "Set_Input_Torque": (14, {"Input_Torque": (0, 32)}),
    "Clear_Errors": (24, {}),
}
ODRIVE_FLOATS = {"Pos_Estimate", "Vel_Estimate", "Input_Torque"}


def _dbc(config: str, tmp_path: Path) -> Any:
    """``hil dbc --config``, as a user runs it."""
    out = tmp_path / "rig.dbc"
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "dbc", "--config", str(ROOT / config), "--out", str(out)],
        capture_output=True, text=True, timeout=120, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    return cantools.database.load_file(out, strict=True)


def _tap(config: str) -> tuple[Any, list[can.Message]]:
    """A short lockstep run, every frame on the wire tapped (:func:`can_helpers.tapped_run`)."""
    cfg, rep, frames = tapped_run(config)
    assert not rep.faulted, rep.stats.fault
    return cfg, frames


# ------------------------------------------------------------ each codec's reading


def _hil(section: Any, m: can.Message) -> dict[str, float]:
    msg = default.Codec(section).decode(m.arbitration_id, m.data)
    lsb, turn = section.torque_lsb, 2 * math.pi / section.counts_per_rev
    if isinstance(msg, default.JointState):
        return {"position": msg.counts * turn, "cycle": msg.cycle, "state": msg.state,
                "flags": msg.flags}  # fmt: skip
    if isinstance(msg, default.TorqueCommand):
        return {"torque": msg.raw * lsb, "cycle": msg.cycle}
    if isinstance(msg, default.Sync):
        return {"cycle": msg.cycle}
    if isinstance(msg, default.Heartbeat):
        return {"state": msg.state, "fault": msg.fault, "counter": msg.counter}
    if isinstance(msg, default.DriveCommand):
        return {"command": msg.command, "node": msg.node}
    if isinstance(msg, default.TorqueLimit | default.TorqueLimitAck):
        return {"limit": msg.raw * lsb}
    assert isinstance(msg, default.Emergency)
    return {"code": msg.code, "state": msg.state, "data": msg.data}


def _cia402(section: Any, m: can.Message) -> dict[str, float]:
    base, n = m.arbitration_id & 0x780, m.arbitration_id & 0x7F
    if base == 0x180 and n:
        counts, sw = struct.unpack("<iH", m.data)
        return {"position": counts * 2 * math.pi / section.counts_per_rev, "statusword": sw}
    if base == 0x200:
        raw, cw = struct.unpack("<hH", m.data)
        rated = section.rated_torque_nm[section.node_ids.index(n)]
        return {"target_torque": raw * rated / 1000, "controlword": cw}  # per mille of 0x6076
    if base == 0x700:
        return {"nmt_state": m.data[0] & 0x7F}
    return {}  # NMT, SYNC, EMCY, SDO: decoded, not compared


def _mit(section: Any, m: can.Message) -> dict[str, float]:
    if m.arbitration_id == section.master_id:
        n = m.data[0]
        model = mit.MODELS[section.models[section.node_ids.index(n)]]
        r = mit.Codec(model).decode_reply(m.data, section.reply_bytes)
        return {"motor": n, f"p_{n}": r.p, f"v_{n}": r.v, f"t_{n}": r.t,
                f"temperature_{n}": r.temperature or 0, f"error_{n}": r.error}  # fmt: skip
    model = mit.MODELS[section.models[section.node_ids.index(m.arbitration_id)]]
    c = mit.Codec(model).decode_command(m.data)
    return {"p_des": c.p, "v_des": c.v, "kp": c.kp, "kd": c.kd, "t_ff": c.t_ff}


def _odrive(section: Any, m: can.Message) -> dict[str, float]:
    _, cmd = odrive.split_id(m.arbitration_id)
    if cmd == odrive.Cmd.HEARTBEAT:
        hb = odrive.decode_heartbeat(m.data)
        return {"Axis_Error": hb.error, "Axis_State": hb.state,
                "Procedure_Result": hb.procedure_result,
                "Trajectory_Done_Flag": hb.trajectory_done}  # fmt: skip
    if cmd == odrive.Cmd.GET_ENCODER_ESTIMATES:
        pos, vel = odrive.decode_estimates(m.data)
        return {"Pos_Estimate": pos, "Vel_Estimate": vel}
    if cmd == odrive.Cmd.SET_INPUT_TORQUE:
        return {"Input_Torque": odrive.decode_torque(m.data)}
    if cmd == odrive.Cmd.SET_AXIS_STATE:
        return {"Axis_Requested_State": odrive.decode_u32(m.data, "Set_Axis_State")}
    if cmd == odrive.Cmd.SET_CONTROLLER_MODE:
        control, input_mode = odrive.decode_modes(m.data)
        return {"Control_Mode": control, "Input_Mode": input_mode}
    return {"Identify": m.data[0]}


def _moteus(section: Any, m: can.Message) -> dict[str, float]:
    _, dest, _ = moteus.split_id(m.arbitration_id)
    if dest == section.source_id:  # a servo's reply
        r = moteus.decode_reply(m.data)
        return {"mode": r.mode, "position": r.position, "velocity": r.velocity,
                "torque": r.torque, "voltage": r.voltage, "temperature": r.temperature,
                "fault": r.fault}  # fmt: skip
    writes = {reg: v for kind, reg, _, v in moteus.parse(m.data) if kind == "write"}
    if writes.get(moteus.Reg.MODE) != moteus.Mode.POSITION:
        return {}
    return {"feedforward_torque": moteus.command_torque(m.data),
            "kp_scale": writes[moteus.Reg.COMMAND_KP_SCALE],
            "kd_scale": writes[moteus.Reg.COMMAND_KD_SCALE],
            "maximum_torque": writes[moteus.Reg.COMMAND_MAX_TORQUE]}  # fmt: skip


def _robstride(section: Any, m: can.Message) -> dict[str, float]:
    kind, area2, _ = robstride.split_id(m.arbitration_id)
    if kind == robstride.FEEDBACK:
        n = area2 & 0xFF
        model = robstride.MODELS[section.models[section.node_ids.index(n)]]
        fb = robstride.Codec(model).decode_feedback(m.arbitration_id, m.data)
        return {"angle": fb.p, "velocity": fb.v, "torque": fb.t, "temperature": fb.temp_c}
    if kind == robstride.FAULT_FEEDBACK:
        fault, warning = robstride.decode_fault_frame(m.data)
        return {"fault": fault, "warning": warning}
    arg = {robstride.ENABLE: "data0", robstride.STOP: "clear_faults",
           robstride.SET_ZERO: "set_zero"}[kind]  # fmt: skip
    return {arg: m.data[0]}


CODECS: dict[str, Callable[[Any, can.Message], dict[str, float]]] = {
    "hil": _hil, "cia402": _cia402, "mit": _mit, "odrive": _odrive, "moteus": _moteus,
    "robstride": _robstride,
}  # fmt: skip
#: The frames that must be among the decoded: each profile's position and set-point.
MUST = {
    "hil": {"JOINT_STATE_1", "TORQUE_CMD_2"},
    "cia402": {"TPDO1_1", "RPDO1_2", "CANOPEN_HEARTBEAT_1"},
    "mit": {"MIT_REPLY", "MIT_CMD_1", "MIT_CMD_2"},
    "odrive": {"Axis0_Get_Encoder_Estimates", "Axis1_Set_Input_Torque", "Axis0_Heartbeat"},
    "moteus": {"MOTEUS_CMD_1", "MOTEUS_REPLY_2"},
    "robstride": {"RS_FEEDBACK_RUN_1", "RS_FEEDBACK_RUN_2", "RS_ENABLE_1"},
}


def _step(sig: Any) -> float:
    """One quantization step of a signal: its scale (floats: none)."""
    return 0.0 if sig.is_float else abs(sig.scale)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_dbc_decodes_every_frame_of_a_run_as_the_codec_does(name: str, tmp_path: Path) -> None:
    db = _dbc(CONFIGS[name], tmp_path)
    by_id = {(msg.frame_id, msg.is_extended_frame): msg for msg in db.messages}
    cfg, frames = _tap(CONFIGS[name])
    section = cfg.contexts()[0][1].section
    decoded: Counter[str] = Counter()
    for m in frames:
        msg = by_id.get((m.arbitration_id, m.is_extended_id))
        if msg is None or m.is_remote_frame:  # ODrive's RTR poll: no data to decode
            continue
        assert m.is_fd == msg.is_fd, msg.name
        got = msg.decode(bytes(m.data), decode_choices=False, allow_truncated=True)
        for signal, want in CODECS[name](section, m).items():
            sig = msg.get_signal_by_name(signal)
            assert abs(got[signal] - want) <= _step(sig) * 1.0001 + 1e-12, (
                msg.name, signal, got[signal], want)  # fmt: skip
        decoded[msg.name] += 1
    assert MUST[name] <= set(decoded), (sorted(decoded), len(frames))


def test_robstride_s_torque_frames_are_the_ones_a_dbc_cannot_name(tmp_path: Path) -> None:
    """Operation control (type 1) carries the torque in its id: each torque its own id,
    so none is in the DBC, while every feedback of the run (run or reset mode, no fault)
    is."""
    db = _dbc(CONFIGS["robstride"], tmp_path)
    ids = {msg.frame_id for msg in db.messages if msg.is_extended_frame}
    _, frames = _tap(CONFIGS["robstride"])
    kinds = {robstride.split_id(m.arbitration_id)[0]: m for m in frames}
    assert robstride.CONTROL in kinds and robstride.FEEDBACK in kinds
    for m in frames:
        kind = robstride.split_id(m.arbitration_id)[0]
        if kind == robstride.CONTROL:
            assert m.arbitration_id not in ids
        if kind == robstride.FEEDBACK:
            assert m.arbitration_id in ids
    stop = db.get_message_by_name("RS_STOP_1")
    assert stop.encode({"clear_faults": 0}) == robstride.mode_frame(robstride.STOP, 0xFD, 1)[1]


def test_cantools_encodes_each_set_point_as_the_codec_does(tmp_path: Path) -> None:
    """A torque set-point written by cantools from the DBC is the host's own bytes."""
    dbs = {}
    for name, path in CONFIGS.items():
        (tmp_path / name).mkdir()
        dbs[name] = _dbc(path, tmp_path / name)
    # default protocol (torque_lsb 1e-4 N m in config/demo.toml): raw 12344 is 1.2344 N m
    wire = default.WireConfig(torque_lsb=1e-4)
    tau = 12344 * 1e-4
    sent = default.Codec(wire).encode_torque(2, tau, 7)
    assert struct.unpack_from("<i", sent)[0] == 12344
    enc = dbs["hil"].get_message_by_name("TORQUE_CMD_2").encode({"torque": tau, "cycle": 7})
    assert enc == sent
    # CiA 402 node 2, rated 5 N m: 0x6071 = 123 per mille is 0.615 N m
    rpdo = dbs["cia402"].get_message_by_name("RPDO1_2")
    enc = rpdo.encode({"target_torque": 0.615, "controlword": 0x000F})
    assert enc == struct.pack("<hH", 123, 0x000F)
    # MIT motor 2 (AK80-9, ±18 N m): the torque-only command the host sends for 5 N m
    codec = mit.Codec(mit.MODELS["AK80-9"])
    c = codec.decode_command(codec.encode_torque(5.0))
    cmd = dbs["mit"].get_message_by_name("MIT_CMD_2")
    enc = cmd.encode({"p_des": c.p, "v_des": c.v, "kp": c.kp, "kd": c.kd, "t_ff": c.t_ff})
    assert enc == codec.encode_torque(5.0)
    # ODrive axis 1: Set_Input_Torque as an IEEE float
    enc = dbs["odrive"].get_message_by_name("Axis1_Set_Input_Torque").encode({"Input_Torque": 0.75})
    assert enc == odrive.encode_torque(0.75)
    # moteus servo 1: the whole 32-byte position command, query and padding included
    msg = dbs["moteus"].get_message_by_name("MOTEUS_CMD_1")
    frame = moteus.encode_position(1.5, 20.0)
    values = msg.decode(frame, decode_choices=False)
    assert values["feedforward_torque"] == 1.5 and values["maximum_torque"] == 20.0
    assert msg.encode(values) == frame


def test_odrive_s_dbc_uses_odrive_s_names(tmp_path: Path) -> None:
    db = _dbc(CONFIGS["odrive"], tmp_path)
    for k in (0, 1):  # config/sim_odrive.toml: node_ids = [0, 1]
        for message, (cmd, signals) in ODRIVE_DBC.items():
            msg = db.get_message_by_name(f"Axis{k}_{message}")
            assert msg.frame_id == k << 5 | cmd
            assert msg.senders == ([f"ODrive_Axis{k}"] if cmd in (1, 9) else ["HOST"])
            for signal, (start, length) in signals.items():
                sig = msg.get_signal_by_name(signal)
                assert (sig.start, sig.length, sig.byte_order) == (start, length, "little_endian")
                assert sig.is_float == (signal in ODRIVE_FLOATS)
