"""The default wire protocol: golden frames, round trips, rejection of bad frames, and
frame-for-frame agreement with the generated DBC."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import load_section
from hil.dbc import build_dbc, write_dbc
from hil.errors import ConfigError, ProtocolError
from hil.protocols.default import (
    LAYOUTS,
    Codec,
    Command,
    DriveCommand,
    DriveState,
    Emergency,
    FaultCode,
    FrameKind,
    Heartbeat,
    JointState,
    Message,
    SetpointAck,
    Sync,
    TorqueCommand,
    TorqueLimit,
    TorqueLimitAck,
    WireConfig,
    decode_ack,
    encode_ack,
    error_register,
)

DBC_PATH = Path(__file__).resolve().parent.parent / "config" / "hil_protocol.dbc"
DEFAULT = WireConfig()
OTHER = WireConfig(
    sync_id=0x020,
    emcy_base=0x100,
    state_base=0x280,
    torque_base=0x300,
    heartbeat_base=0x780,
    command_id=0x001,
    limit_base=0x400,
    limit_ack_base=0x480,
    counts_per_rev=4096,
    torque_lsb=1e-3,
    node_ids=(3, 7, 127),
)
CONFIGS = [pytest.param(DEFAULT, id="default"), pytest.param(OTHER, id="other")]
CODEC = Codec(DEFAULT)
FAST = settings(max_examples=100, deadline=None)

U8, U16 = st.integers(0, 0xFF), st.integers(0, 0xFFFF)
U32, I32 = st.integers(0, 0xFFFFFFFF), st.integers(-(1 << 31), (1 << 31) - 1)
STATES = st.sampled_from(DriveState)

# CiA 301 error register (object 0x1001) of each code, read off the standard: bit 0 generic
# (any error), bit 1 current (0x2xxx), bit 2 voltage (0x3xxx), bit 3 temperature (0x4xxx),
# bit 4 communication (0x81xx CAN communication, 0x82xx protocol error); 0x0000 is
# "error reset / no error", register 0. 0x6xxx software and 0x7xxx additional modules
# have no bit of their own.
CIA301_REGISTER = {
    FaultCode.NONE: 0x00,
    FaultCode.OVERCURRENT: 0x03,  # 0x2310 current, device output side
    FaultCode.INTERNAL: 0x01,  # 0x6100 internal software
    FaultCode.ENCODER_FAULT: 0x01,  # 0x7305 additional modules (CiA 402: sensor)
    FaultCode.WATCHDOG_TIMEOUT: 0x11,  # 0x8130 life guard / heartbeat error
    FaultCode.COMMAND_REJECTED: 0x11,  # 0x8200 protocol error
    FaultCode.SETPOINT_CONFLICT: 0x11,  # 0x8150 CAN-ID collision
}


def messages(cfg: WireConfig) -> st.SearchStrategy[Message]:
    nodes = st.sampled_from(cfg.node_ids)
    return st.one_of(
        st.builds(Sync, cycle=U32),
        st.builds(JointState, node=nodes, counts=I32, cycle=U16, state=STATES, flags=U8),
        st.builds(TorqueCommand, node=nodes, raw=I32, cycle=U16),
        st.builds(
            Heartbeat, node=nodes, state=STATES, fault=st.sampled_from(FaultCode), counter=U8
        ),
        st.builds(Emergency, node=nodes, code=st.sampled_from(FaultCode), state=STATES, data=I32),
        st.builds(
            DriveCommand, command=st.sampled_from(Command), node=st.sampled_from((0, *cfg.node_ids))
        ),
        st.builds(TorqueLimit, node=nodes, raw=I32),
        st.builds(TorqueLimitAck, node=nodes, raw=I32),
    )


# --------------------------------------------------------------------------- golden frames

GOLDEN = [
    (Sync(cycle=0x01020304), 0x010, "04 03 02 01"),
    (Sync(cycle=0xFFFFFFFF), 0x010, "ff ff ff ff"),
    (
        JointState(node=2, counts=-2, cycle=0x1234, state=DriveState.ENABLED, flags=0x80),
        0x182,
        "fe ff ff ff 34 12 02 80",
    ),
    (
        JointState(node=1, counts=0x00100000, cycle=0, state=DriveState.BOOT, flags=0),
        0x181,
        "00 00 10 00 00 00 00 00",
    ),
    (TorqueCommand(node=1, raw=15000, cycle=7), 0x201, "98 3a 00 00 07 00 00 00"),
    (TorqueCommand(node=2, raw=-15000, cycle=0xFFFF), 0x202, "68 c5 ff ff ff ff 00 00"),
    (
        Heartbeat(node=1, state=DriveState.FAULT, fault=FaultCode.WATCHDOG_TIMEOUT, counter=0xAB),
        0x681,
        "03 30 81 ab",
    ),
    (
        Heartbeat(node=2, state=DriveState.ENABLED, fault=FaultCode.NONE, counter=0),
        0x682,
        "02 00 00 00",
    ),
    # EMCY as CiA 301 lays it out: error code, error register, 5 manufacturer bytes
    (
        Emergency(node=2, code=FaultCode.OVERCURRENT, state=DriveState.FAULT, data=1000),
        0x082,
        "10 23 03 03 e8 03 00 00",
    ),
    (
        Emergency(node=1, code=FaultCode.WATCHDOG_TIMEOUT, state=DriveState.TIMEOUT, data=-1),
        0x081,
        "30 81 11 04 ff ff ff ff",
    ),
    (
        Emergency(node=1, code=FaultCode.ENCODER_FAULT, state=DriveState.FAULT, data=0),
        0x081,
        "05 73 01 03 00 00 00 00",
    ),
    (  # "fault cleared" is CiA 301's error reset: code 0, register 0
        Emergency(node=2, code=FaultCode.NONE, state=DriveState.DISABLED, data=0),
        0x082,
        "00 00 00 01 00 00 00 00",
    ),
    (DriveCommand(command=Command.RESET, node=0), 0x011, "03 00"),
    (DriveCommand(command=Command.ENABLE, node=2), 0x011, "01 02"),
    (DriveCommand(command=Command.DISABLE, node=0), 0x011, "02 00"),
    (TorqueLimit(node=1, raw=600000), 0x301, "c0 27 09 00"),
    (TorqueLimitAck(node=2, raw=80000), 0x282, "80 38 01 00"),
    (  # CiA 301 0x8150, "collision": class 0x81xx sets the communication bit
        Emergency(node=1, code=FaultCode.SETPOINT_CONFLICT, state=DriveState.FAULT, data=0),
        0x081,
        "50 81 11 03 00 00 00 00",
    ),
]


@pytest.mark.parametrize(("msg", "arb", "hexdata"), GOLDEN)
def test_golden_frames(msg: Message, arb: int, hexdata: str) -> None:
    data = bytes.fromhex(hexdata)
    assert CODEC.encode(msg) == (arb, data)
    assert CODEC.decode(arb, data) == msg
    assert CODEC.decode(arb, bytearray(data)) == msg
    assert CODEC.decode(arb, memoryview(data)) == msg


def test_golden_fast_paths() -> None:
    assert CODEC.encode_sync(0x01020304) == bytes.fromhex("04 03 02 01")
    assert CODEC.encode_sync((1 << 32) + 5) == bytes.fromhex("05 00 00 00")
    assert CODEC.encode_torque(1, 1.5, 7) == bytes.fromhex("98 3a 00 00 07 00 00 00")
    assert CODEC.encode_torque(2, -1.5, 0x10007) == bytes.fromhex("68 c5 ff ff 07 00 00 00")
    state = CODEC.decode_state_fast(bytes.fromhex("fe ff ff ff 34 12 02 80"))
    assert state == (-2, 0x1234, DriveState.ENABLED, 0x80)
    assert state[2] is DriveState.ENABLED


def test_setpoint_acknowledgement_bits() -> None:
    # bits 0-5: the previous SYNC's cycle (low 6 bits), bits 6-7: what was done
    assert encode_ack(0x1234, SetpointAck.APPLIED) == 0x74  # 0x34 | 1 << 6
    assert encode_ack(63, SetpointAck.REFUSED) == 0xFF
    assert decode_ack(0x85) == (5, SetpointAck.LIMITED)
    assert all(decode_ack(encode_ack(c, a)) == (c, a) for c in range(64) for a in SetpointAck)


def test_ids_and_routing() -> None:
    assert (CODEC.state_id(1), CODEC.torque_id(2)) == (0x181, 0x202)
    assert (CODEC.heartbeat_id(1), CODEC.emcy_id(2)) == (0x681, 0x082)
    assert CODEC.heartbeat_id(2) == 0x682
    assert CODEC.node_of(0x010) == (FrameKind.SYNC, 0)
    assert CODEC.node_of(0x302) == (FrameKind.LIMIT, 2)
    assert CODEC.node_of(0x281) == (FrameKind.LIMIT_ACK, 1)
    assert CODEC.node_of(0x081) == (FrameKind.EMCY, 1)
    assert CODEC.node_of(0x011) == (FrameKind.COMMAND, 0)
    assert CODEC.node_of(0x202) == (FrameKind.TORQUE, 2)
    with pytest.raises(ProtocolError, match="node 3 not configured"):
        CODEC.state_id(3)


def test_error_register_follows_cia301_code_classes() -> None:
    assert {c: error_register(c) for c in FaultCode} == CIA301_REGISTER
    # the classes no FaultCode uses yet (codes from CiA 301's and CiA 402's tables)
    assert error_register(0x3210) == 0x05  # DC link over-voltage: voltage
    assert error_register(0x4310) == 0x09  # excess temperature drive: temperature
    assert error_register(0x8110) == 0x11  # CAN overrun: communication
    assert error_register(0x8611) == 0x01  # following error: monitoring, no class bit
    assert error_register(0x5000) == 0x01  # device hardware
    assert error_register(0xFF00) == 0x01  # device specific
    assert LAYOUTS[FrameKind.EMCY].packer.size == 8  # CiA 301: an EMCY is 8 bytes


def test_emcy_is_what_canopen_reads_as_an_emcy() -> None:
    """canopen's own EMCY consumer (a CANopen master's view) reads code and register right,
    and the 5 manufacturer-specific bytes are our state and data."""
    from canopen.emcy import EmcyConsumer

    consumer = EmcyConsumer()
    codes = [*(c for c in FaultCode if c), FaultCode.NONE]  # every fault, then "cleared"
    for code in codes:
        arb, data = CODEC.encode(Emergency(node=1, code=code, state=DriveState.FAULT, data=-2))
        assert arb == 0x080 + 1  # CiA 301's EMCY of node 1
        consumer.on_emcy(arb, data, 0.0)
    vendor = bytes([DriveState.FAULT]) + (-2).to_bytes(4, "little", signed=True)
    got = [(e.code, e.register, e.data) for e in consumer.log]
    assert got == [(int(c), CIA301_REGISTER[c], vendor) for c in codes]
    assert consumer.active == []  # the last one, code 0 with register 0, is an error reset


def test_scaling() -> None:
    # 1.23456 N m / 1e-4 N m = 12345.6 LSB: toward zero, 12345, as for -12345.4
    assert CODEC.torque_to_raw(1.23456) == 12345
    assert CODEC.torque_to_raw(-1.23454) == -12345
    assert CODEC.torque_to_raw(1e9) == (1 << 31) - 1
    assert CODEC.torque_to_raw(-1e300) == -((1 << 31) - 1)
    assert CODEC.raw_to_torque(15000) == pytest.approx(1.5)
    assert CODEC.counts_to_rad(1 << 18) == pytest.approx(math.pi / 2)
    assert CODEC.rad_to_counts(-math.pi) == -(1 << 19)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ProtocolError, match="non-finite"):
            CODEC.torque_to_raw(bad)
        with pytest.raises(ProtocolError, match="non-finite"):
            CODEC.encode_torque(1, bad, 0)
        with pytest.raises(ProtocolError, match="non-finite"):
            CODEC.rad_to_counts(bad)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("cfg", CONFIGS)
@FAST
@given(data=st.data())
def test_round_trip(cfg: WireConfig, data: st.DataObject) -> None:
    codec = Codec(cfg)
    msg = data.draw(messages(cfg))
    arb, payload = codec.encode(msg)
    assert arb <= 0x7FF
    assert codec.decode(arb, payload) == msg


@FAST
@given(
    node=st.sampled_from(DEFAULT.node_ids),
    torque=st.floats(-1e4, 1e4),
    cycle=st.integers(-(1 << 40), 1 << 40),
)
def test_fast_torque_matches_generic(node: int, torque: float, cycle: int) -> None:
    payload = CODEC.encode_torque(node, torque, cycle)
    msg = CODEC.decode(CODEC.torque_id(node), payload)
    assert msg == TorqueCommand(node=node, raw=CODEC.torque_to_raw(torque), cycle=cycle & 0xFFFF)
    wire = CODEC.raw_to_torque(msg.raw)
    # toward zero: never more than asked, less by under one LSB, never the other sign
    assert abs(wire) <= abs(torque) and wire * torque >= 0
    assert abs(torque) - abs(wire) < DEFAULT.torque_lsb * (1 + 1e-9)


@FAST
@given(
    node=st.sampled_from(DEFAULT.node_ids),
    torque=st.floats(-1e4, 1e4),
    cycle=st.integers(-(1 << 40), 1 << 40),
)
def test_torque_packed_into_a_frame_is_the_encoded_payload(
    node: int, torque: float, cycle: int
) -> None:
    buf = bytearray(b"\xaa" * 8)  # the last cycle's bytes, overwritten whole
    CODEC.pack_torque_into(buf, torque, cycle)
    assert bytes(buf) == CODEC.encode_torque(node, torque, cycle)


def test_torque_packed_into_a_frame_refuses_non_finite() -> None:
    buf = bytearray(8)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ProtocolError, match="non-finite torque"):
            CODEC.pack_torque_into(buf, bad, 0)
    assert buf == bytearray(8)


@FAST
@given(payload=st.binary(min_size=0, max_size=9))
def test_fast_heartbeat_matches_generic(payload: bytes) -> None:
    """Same state and code as :meth:`Codec.decode`, or the same error, word for word."""
    arb = CODEC.heartbeat_id(1)
    try:
        msg = CODEC.decode(arb, payload)
    except ProtocolError as exc:
        with pytest.raises(ProtocolError) as fast:
            CODEC.decode_heartbeat_fast(arb, payload)
        assert str(fast.value) == str(exc)
    else:
        assert isinstance(msg, Heartbeat)
        assert CODEC.decode_heartbeat_fast(arb, payload) == (msg.state, int(msg.fault))


def test_fast_heartbeat_reads_every_state_and_code() -> None:
    for state in DriveState:
        for code in FaultCode:
            arb, payload = CODEC.encode(Heartbeat(1, state, code, 200))
            assert CODEC.decode_heartbeat_fast(arb, payload) == (state, int(code))


@FAST
@given(cycle=st.integers(-(1 << 40), 1 << 40))
def test_sync_counter_wraps(cycle: int) -> None:
    assert CODEC.decode(DEFAULT.sync_id, CODEC.encode_sync(cycle)) == Sync(cycle & 0xFFFFFFFF)


@FAST
@given(payload=st.binary(min_size=8, max_size=8))
def test_fast_state_matches_generic(payload: bytes) -> None:
    try:
        msg = CODEC.decode(CODEC.state_id(1), payload)
    except ProtocolError:
        with pytest.raises(ProtocolError):
            CODEC.decode_state_fast(payload)
    else:
        assert isinstance(msg, JointState)
        assert CODEC.decode_state_fast(payload) == (msg.counts, msg.cycle, msg.state, msg.flags)


@FAST
@given(raw=st.integers(-((1 << 31) - 1), (1 << 31) - 1), counts=I32)
def test_scaling_round_trips(raw: int, counts: int) -> None:
    assert CODEC.torque_to_raw(CODEC.raw_to_torque(raw)) == raw
    assert CODEC.rad_to_counts(CODEC.counts_to_rad(counts)) == counts


KNOWN_IDS = sorted(CODEC._route)


@settings(max_examples=300, deadline=None)
@given(arb=st.integers(0, 0x7FF) | st.sampled_from(KNOWN_IDS), payload=st.binary(max_size=8))
def test_decode_fuzz_only_protocol_errors(arb: int, payload: bytes) -> None:
    try:
        msg = CODEC.decode(arb, payload)
    except ProtocolError:
        return
    assert CODEC.encode(msg) == (arb, payload)  # every accepted frame is canonical


# --------------------------------------------------------------------------- bad frames


@pytest.mark.parametrize(
    ("arb", "size"),
    [
        (0x010, 4),
        (0x181, 8),
        (0x201, 8),
        (0x681, 4),
        (0x081, 8),
        (0x011, 2),
        (0x301, 4),
        (0x282, 4),
    ],
)
def test_wrong_length(arb: int, size: int) -> None:
    for n in (0, size - 1, size + 1):
        with pytest.raises(ProtocolError, match=f"expected {size} bytes, got {n}"):
            CODEC.decode(arb, bytes(n))
    with pytest.raises(ProtocolError, match="expected 8 bytes, got 7"):
        CODEC.decode_state_fast(bytes(7))


@pytest.mark.parametrize(
    ("arb", "reason"),
    [
        (0x123, "unknown CAN id 0x123"),
        (0x7FF, "unknown CAN id 0x7ff"),
        (0x185, "JOINT_STATE id 0x185: node 5 not configured"),
        (0x203, "TORQUE_CMD id 0x203: node 3 not configured"),
        (0x083, "EMCY id 0x083: node 3 not configured"),
        # the old ids, CANopen's NMT, SYNC and heartbeat, are nobody's now
        (0x000, "unknown CAN id 0x000"),
        (0x080, "unknown CAN id 0x080"),
        (0x701, "unknown CAN id 0x701"),
    ],
)
def test_unknown_or_unconfigured_id(arb: int, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        CODEC.decode(arb, bytes(8))


@pytest.mark.parametrize(
    ("arb", "hexdata", "reason"),
    [
        (0x181, "00 00 00 00 00 00 05 00", "state 5 is not a DriveState"),
        (0x681, "02 34 12 00", "fault 4660 is not a FaultCode"),
        (0x081, "10 23 03 09 00 00 00 00", "state 9 is not a DriveState"),
        (0x081, "01 00 01 03 00 00 00 00", "code 1 is not a FaultCode"),
        (0x011, "00 00", "command 0 is not a Command"),
        (0x011, "04 01", "command 4 is not a Command"),
        (0x201, "00 00 00 00 00 00 01 00", "reserved field is 0x1, must be 0"),
        (0x201, "00 00 00 00 00 00 00 80", "reserved field is 0x8000, must be 0"),
        # the error register must be the code's (byte 3 was reserved before EMCY became CiA 301's)
        (0x082, "10 23 00 03 00 00 00 00", "error_register is 0x00, but code 0x2310 implies 0x03"),
        (0x082, "00 00 01 01 00 00 00 00", "error_register is 0x01, but code 0x0000 implies 0x00"),
        (0x082, "30 81 01 04 00 00 00 00", "error_register is 0x01, but code 0x8130 implies 0x11"),
        (0x011, "01 03", "node 3 not configured"),
    ],
)
def test_bad_payload(arb: int, hexdata: str, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        CODEC.decode(arb, bytes.fromhex(hexdata))


def test_fast_state_bad_enum() -> None:
    with pytest.raises(ProtocolError, match="state 5 is not a DriveState"):
        CODEC.decode_state_fast(bytes.fromhex("00 00 00 00 00 00 05 00"))


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (Sync(cycle=1 << 32), "cycle=4294967296 is not an integer in 0..4294967295"),
        (Sync(cycle=-1), "cycle=-1"),
        (TorqueCommand(node=1, raw=1 << 31, cycle=0), "raw=2147483648"),
        (TorqueCommand(node=1, raw=0, cycle=0x10000), "cycle=65536"),
        (TorqueCommand(node=3, raw=0, cycle=0), "node 3 not configured"),
        (JointState(node=1, counts=0, cycle=0, state=7, flags=0), "state 7 is not a DriveState"),  # type: ignore[arg-type]
        (JointState(node=1, counts=1.0, cycle=0, state=DriveState.BOOT, flags=0), "counts=1.0"),  # type: ignore[arg-type]
        (DriveCommand(command=Command.ENABLE, node=9), "node 9 not configured"),
        (Heartbeat(node=1, state=DriveState.BOOT, fault=5, counter=0), "fault 5 is not"),  # type: ignore[arg-type]
    ],
)
def test_encode_rejects_invalid_messages(msg: Message, reason: str) -> None:
    with pytest.raises(ProtocolError, match=reason):
        CODEC.encode(msg)


def test_encode_rejects_non_messages_and_unconfigured_fast_node() -> None:
    with pytest.raises(TypeError):
        CODEC.encode("SYNC")  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match="node 3 not configured"):
        CODEC.encode_torque(3, 0.0, 0)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"torque_base": 0x180}, "JOINT_STATE_1 and TORQUE_CMD_1 both use CAN id 0x181"),
        ({"heartbeat_base": 0x181}, "JOINT_STATE_2 and HEARTBEAT_1 both use CAN id 0x182"),
        ({"sync_id": 0x081}, "SYNC and EMCY_1 both use CAN id 0x081"),
        ({"command_id": 0x202}, "TORQUE_CMD_2 and DRIVE_COMMAND both use CAN id 0x202"),
        ({"sync_id": 0x800}, "sync_id must be an 11-bit CAN id"),
        ({"emcy_base": -1}, "emcy_base must be an 11-bit CAN id"),
        ({"heartbeat_base": 0x7F0, "node_ids": (1, 16)}, "HEARTBEAT_16 would use CAN id 0x800"),
        ({"node_ids": ()}, "at least one node"),
        ({"node_ids": (0, 1)}, "node_ids must be in 1..127"),
        ({"node_ids": (128,)}, "node_ids must be in 1..127"),
        ({"node_ids": (2, 2)}, "node_ids must be unique"),
        ({"counts_per_rev": 0}, "counts_per_rev must be positive"),
        ({"torque_lsb": 0.0}, "torque_lsb must be a positive finite"),
        ({"torque_lsb": math.inf}, "torque_lsb must be a positive finite"),
    ],
)
def test_config_validation(kwargs: dict[str, object], reason: str) -> None:
    with pytest.raises(ConfigError, match=reason):
        WireConfig(**kwargs)  # type: ignore[arg-type]


NMT = "a CANopen device would read byte 0 as an NMT command: 01 'start all nodes'"


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"command_id": 0x000}, f"command_id 0x000 puts DRIVE_COMMAND on 0x000, which is "
                                f"CANopen NMT: {NMT}"),
        ({"sync_id": 0x000}, f"SYNC on 0x000, which is CANopen NMT: {NMT}"),
        ({"sync_id": 0x080}, "sync_id 0x080 puts SYNC on 0x080, which is CANopen SYNC: every "
                             "CANopen device would run its synchronous PDOs on it"),
        ({"command_id": 0x080}, "DRIVE_COMMAND on 0x080, which is CANopen SYNC"),
        ({"command_id": 0x100}, "DRIVE_COMMAND on 0x100, which is CANopen TIME"),
        ({"sync_id": 0x581}, "SYNC on 0x581, which is CANopen SDO response of node 1"),
        ({"command_id": 0x5FF}, "on 0x5ff, which is CANopen SDO response of node 127"),
        ({"command_id": 0x605}, "on 0x605, which is CANopen SDO request of node 5: CANopen "
                                "node 5 would answer or abort it"),
        ({"sync_id": 0x77F}, "on 0x77f, which is CANopen heartbeat of node 127"),
        ({"command_id": 0x7E4}, "on 0x7e4, which is CANopen LSS (CiA 305)"),
        ({"sync_id": 0x7E5}, "on 0x7e5, which is CANopen LSS (CiA 305)"),
        ({"heartbeat_base": 0x700}, "heartbeat_base 0x700 puts HEARTBEAT_1 on 0x701, which is "
                                    "CANopen heartbeat of node 1: a heartbeat consumer would "
                                    "read byte 0 as node 1's NMT state, in a 1-byte frame"),
        ({"heartbeat_base": 0x682, "node_ids": (127,)}, "HEARTBEAT_127 on 0x701"),
        ({"heartbeat_base": 0x580}, "HEARTBEAT_1 on 0x581, which is CANopen SDO response"),
        ({"heartbeat_base": 0x600, "node_ids": (127,)}, "HEARTBEAT_127 on 0x67f, which is "
                                                        "CANopen SDO request of node 127"),
        ({"heartbeat_base": 0x780, "node_ids": (100,)}, "HEARTBEAT_100 on 0x7e4, which is "
                                                        "CANopen LSS"),
        # the per-joint frames too, whatever their kind
        ({"torque_base": 0x580}, "torque_base 0x580 puts TORQUE_CMD_1 on 0x581"),
        ({"state_base": 0x700}, "state_base 0x700 puts JOINT_STATE_1 on 0x701"),
        ({"emcy_base": 0x07F}, "emcy_base 0x07f puts EMCY_1 on 0x080, which is CANopen SYNC"),
    ],
)  # fmt: skip
def test_config_refuses_ids_with_a_canopen_meaning(kwargs: dict[str, object], reason: str) -> None:
    """CiA 301 fixes NMT 0x000, SYNC 0x080, TIME 0x100, SDO 0x581-0x5FF / 0x601-0x67F,
    heartbeat 0x701-0x77F; CiA 305 LSS 0x7E4/0x7E5: a CANopen node would misread them."""
    with pytest.raises(ConfigError, match=re.escape(reason)):
        WireConfig(**kwargs)  # type: ignore[arg-type]


def test_config_edges_and_toml_loading() -> None:
    WireConfig(sync_id=0x020, emcy_base=0x020)  # SYNC and EMCY + node >= 1 never collide
    WireConfig(node_ids=(127,), heartbeat_base=0x680)  # HEARTBEAT_127 = 0x6FF
    WireConfig(node_ids=(127,), heartbeat_base=0x681)  # 0x700: no CANopen node has id 0
    WireConfig(node_ids=(1, 99, 102, 127), heartbeat_base=0x780)  # 0x781..0x7FF but LSS
    WireConfig(sync_id=0x001, command_id=0x07F)  # CiA 301's restricted ids are ours to use
    cfg = load_section(
        WireConfig, {"node_ids": [3, 4], "torque_lsb": 0.001}, "rig.toml", "protocol"
    )
    assert cfg == WireConfig(node_ids=(3, 4), torque_lsb=0.001)
    with pytest.raises(ConfigError, match=r"rig\.toml: protocol: .*both use CAN id 0x181"):
        load_section(WireConfig, {"torque_base": 0x180}, "rig.toml", "protocol")
    with pytest.raises(ConfigError, match=r"rig\.toml: protocol: unknown key 'nodes'"):
        load_section(WireConfig, {"nodes": [1]}, "rig.toml", "protocol")


# --------------------------------------------------------------------------- DBC

DBC_NAMES = {
    Sync: "SYNC",
    JointState: "JOINT_STATE",
    TorqueCommand: "TORQUE_CMD",
    Heartbeat: "HEARTBEAT",
    Emergency: "EMCY",
    DriveCommand: "DRIVE_COMMAND",
    TorqueLimit: "DRIVE_LIMIT",
    TorqueLimitAck: "DRIVE_LIMIT_ACK",
}
DATABASES: dict[str, Any] = {  # cantools' stubs type them as a CAN/diagnostics union
    "default": cantools.database.load_file(DBC_PATH, strict=True),
    "other": cantools.database.load_string(build_dbc(OTHER), database_format="dbc"),
}


def _raw_signals(msg: Message) -> dict[str, int]:
    """The signal values a DBC reader must see for ``msg`` (reserved bits are not signals)."""
    out = {f.name: int(getattr(msg, f.name)) for f in dataclasses.fields(msg)}
    if not isinstance(msg, DriveCommand):
        out.pop("node", None)  # carried in the CAN id
    if "counts" in out:
        out["position"] = out.pop("counts")
    if "raw" in out:
        out["limit" if isinstance(msg, TorqueLimit | TorqueLimitAck) else "torque"] = out.pop("raw")
    if isinstance(msg, Emergency):
        out["error_register"] = CIA301_REGISTER[msg.code]
    return out


def test_committed_dbc_is_generated() -> None:
    assert DBC_PATH.read_text(encoding="cp1252") == build_dbc(DEFAULT), (
        "config/hil_protocol.dbc is stale: run `python -m hil.dbc config/hil_protocol.dbc`"
    )


def test_write_dbc(tmp_path: Path) -> None:
    out = write_dbc(DEFAULT, tmp_path / "p.dbc")
    assert out.read_bytes() == DBC_PATH.read_bytes()


def test_dbc_contents() -> None:
    db = DATABASES["default"]
    assert {m.name for m in db.messages} == {
        "SYNC",
        "JOINT_STATE_1",
        "JOINT_STATE_2",
        "TORQUE_CMD_1",
        "TORQUE_CMD_2",
        "HEARTBEAT_1",
        "HEARTBEAT_2",
        "EMCY_1",
        "EMCY_2",
        "DRIVE_COMMAND",
        "DRIVE_LIMIT_1",
        "DRIVE_LIMIT_2",
        "DRIVE_LIMIT_ACK_1",
        "DRIVE_LIMIT_ACK_2",
    }
    torque = db.get_message_by_name("TORQUE_CMD_1").get_signal_by_name("torque")
    assert (torque.scale, torque.unit, torque.is_signed) == (1e-4, "Nm", True)
    state = db.get_message_by_name("JOINT_STATE_2").get_signal_by_name("state")
    assert state.choices is not None and state.choices[3] == "FAULT"
    assert db.get_message_by_name("TORQUE_CMD_2").senders == ["HOST"]
    assert db.get_message_by_name("HEARTBEAT_1").senders == ["DRIVE_1"]


def test_cantools_dump_cli() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(DBC_PATH)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert "TORQUE_CMD_1" in done.stdout


@pytest.mark.parametrize("cfg", CONFIGS)
@FAST
@given(data=st.data())
def test_dbc_agrees_with_codec(cfg: WireConfig, data: st.DataObject) -> None:
    codec = Codec(cfg)
    db = DATABASES["default" if cfg is DEFAULT else "other"]
    msg = data.draw(messages(cfg))
    arb, payload = codec.encode(msg)
    frame = db.get_message_by_frame_id(arb)
    node = getattr(msg, "node", 0) if not isinstance(msg, DriveCommand) else 0
    assert frame.name == DBC_NAMES[type(msg)] + (f"_{node}" if node else "")
    assert frame.length == len(payload)
    raw = _raw_signals(msg)
    assert frame.decode(payload, decode_choices=False, scaling=False) == raw
    if isinstance(msg, TorqueCommand):
        physical = frame.decode(payload)["torque"]
        assert physical == pytest.approx(msg.raw * cfg.torque_lsb, rel=1e-12, abs=1e-12)
    if isinstance(msg, JointState):  # radians: one revolution is counts_per_rev counts
        rad = frame.decode(payload)["position"]
        assert rad == pytest.approx(msg.counts * 2 * math.pi / cfg.counts_per_rev, rel=1e-12)
    encoded = frame.encode(raw, scaling=False)
    assert encoded == payload
    assert codec.decode(arb, encoded) == msg
