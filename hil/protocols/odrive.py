"""ODrive CANSimple (ODrive S1 / Pro, firmware 0.6): ids, payloads, states; no I/O.

Source: the ODrive documentation's CAN protocol page and its DBC
(``odrive-cansimple-0.6.x.dbc``): 11-bit ids ``node_id << 5 | cmd_id`` (node 0..63),
payloads little-endian.

========================  ====  ===========  ===============================================
message                   cmd   direction    payload
========================  ====  ===========  ===============================================
Heartbeat                 0x01  axis → host  ``<IBBB`` axis error, axis state, procedure
                                             result, trajectory done (8 bytes, cyclic)
Set_Axis_State            0x07  host → axis  ``<I`` requested state
Get_Encoder_Estimates     0x09  axis → host  ``<ff`` position (turns), velocity (turns/s),
                                             cyclic (``encoder_msg_rate_ms``) or on RTR
Set_Controller_Mode       0x0B  host → axis  ``<II`` control mode, input mode
Set_Input_Torque          0x0E  host → axis  ``<f`` torque (N m)
Clear_Errors              0x18  host → axis  ``<B`` identify
========================  ====  ===========  ===============================================
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from ..config import require
from ..errors import ProtocolError

MAX_NODE = 0x3F


class Cmd(IntEnum):
    HEARTBEAT = 0x01
    SET_AXIS_STATE = 0x07
    GET_ENCODER_ESTIMATES = 0x09
    SET_CONTROLLER_MODE = 0x0B
    SET_INPUT_TORQUE = 0x0E
    CLEAR_ERRORS = 0x18


#: What only a host sends (seen by the host: another master).
HOST_CMDS = frozenset({Cmd.SET_AXIS_STATE, Cmd.SET_CONTROLLER_MODE, Cmd.SET_INPUT_TORQUE,
                       Cmd.CLEAR_ERRORS})  # fmt: skip


class AxisState(IntEnum):
    UNDEFINED = 0
    IDLE = 1
    STARTUP_SEQUENCE = 2
    FULL_CALIBRATION_SEQUENCE = 3
    MOTOR_CALIBRATION = 4
    ENCODER_INDEX_SEARCH = 6
    ENCODER_OFFSET_CALIBRATION = 7
    CLOSED_LOOP_CONTROL = 8


class ControlMode(IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1


#: ODriveError bits (firmware 0.6) the heartbeat's axis error carries.
ERRORS = {
    0x1: "INITIALIZING",
    0x2: "SYSTEM_LEVEL",
    0x4: "TIMING_ERROR",
    0x8: "MISSING_ESTIMATE",
    0x10: "BAD_CONFIG",
    0x20: "DRV_FAULT",
    0x40: "MISSING_INPUT",
    0x100: "DC_BUS_OVER_VOLTAGE",
    0x200: "DC_BUS_UNDER_VOLTAGE",
    0x400: "DC_BUS_OVER_CURRENT",
    0x800: "DC_BUS_OVER_REGEN_CURRENT",
    0x1000: "CURRENT_LIMIT_VIOLATION",
    0x2000: "MOTOR_OVER_TEMP",
    0x4000: "INVERTER_OVER_TEMP",
    0x8000: "VELOCITY_LIMIT_VIOLATION",
    0x10000: "POSITION_LIMIT_VIOLATION",
    0x1000000: "WATCHDOG_TIMER_EXPIRED",
    0x2000000: "ESTOP_REQUESTED",
    0x4000000: "SPINOUT_DETECTED",
    0x8000000: "BRAKE_RESISTOR_DISARMED",
    0x10000000: "THERMISTOR_DISCONNECTED",
    0x40000000: "CALIBRATION_ERROR",
}
WATCHDOG_TIMER_EXPIRED = 0x1000000

HEARTBEAT = struct.Struct("<IBBBx")
U32 = struct.Struct("<I")
TWO_U32 = struct.Struct("<II")
F32 = struct.Struct("<f")
TWO_F32 = struct.Struct("<ff")


@dataclass(frozen=True)
class OdriveConfig:
    """The ``[odrive]`` table: joint ``i`` is the axis with CAN node id ``node_ids[i]``."""

    node_ids: tuple[int, ...] = (0, 1)

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one axis")
        require(
            all(0 <= n <= MAX_NODE for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique and in 0..{MAX_NODE}, got {list(self.node_ids)}",
        )


@dataclass(frozen=True, slots=True)
class Heartbeat:
    error: int
    state: int
    procedure_result: int
    trajectory_done: bool


def frame_id(node: int, cmd: int) -> int:
    return node << 5 | cmd


def split_id(arb: int) -> tuple[int, int]:
    """``(node, cmd)`` of an 11-bit id."""
    return arb >> 5, arb & 0x1F


def errors_text(error: int) -> str:
    names = [name for bit, name in ERRORS.items() if error & bit]
    return "|".join(names) or f"{error:#x}"


def _need(data: bytes | bytearray, s: struct.Struct, what: str) -> bytes:
    """The payload's first ``s.size`` bytes; a shorter one is refused (the DBC's signals
    would run past its end)."""
    if len(data) < s.size:
        raise ProtocolError(f"{what}: expected at least {s.size} bytes, got {len(data)}")
    return bytes(data[: s.size])


def encode_heartbeat(hb: Heartbeat) -> bytes:
    return HEARTBEAT.pack(hb.error, hb.state, hb.procedure_result, int(hb.trajectory_done))


def decode_heartbeat(data: bytes | bytearray) -> Heartbeat:
    err, state, result, done = HEARTBEAT.unpack(_need(data, HEARTBEAT, "Heartbeat"))
    return Heartbeat(err, state, result, bool(done & 1))


def encode_torque(tau: float) -> bytes:
    if not math.isfinite(tau):
        raise ProtocolError(f"Set_Input_Torque: cannot send non-finite torque {tau!r}")
    return F32.pack(tau)


def decode_torque(data: bytes | bytearray) -> float:
    (tau,) = F32.unpack(_need(data, F32, "Set_Input_Torque"))
    if not math.isfinite(tau):
        raise ProtocolError(f"Set_Input_Torque: non-finite torque {tau!r}")
    return float(tau)


def encode_estimates(pos_turns: float, vel_turns_s: float) -> bytes:
    return TWO_F32.pack(pos_turns, vel_turns_s)


def decode_estimates(data: bytes | bytearray) -> tuple[float, float]:
    pos, vel = TWO_F32.unpack(_need(data, TWO_F32, "Get_Encoder_Estimates"))
    return float(pos), float(vel)


def encode_u32(value: int) -> bytes:
    return U32.pack(value)


def decode_u32(data: bytes | bytearray, what: str) -> int:
    return int(U32.unpack(_need(data, U32, what))[0])


def decode_requested_state(data: bytes | bytearray) -> int:
    """Set_Axis_State's Axis_Requested_State as the firmware reads it: 32 bits whatever
    the payload's length (0.5.x ``can_simple.cpp``: ``can_getSignal<int32_t>(msg, 0, 32,
    true)`` over the frame's 8-byte buffer, zeroed in ``can_helpers.hpp``), so a shorter
    payload, the 1 byte pyodrivecan sends, is the state with the bytes it lacks as 0."""
    return int(U32.unpack(bytes(data[: U32.size]).ljust(U32.size, b"\0"))[0])


def encode_modes(control: ControlMode, input_mode: InputMode) -> bytes:
    return TWO_U32.pack(control, input_mode)


def decode_modes(data: bytes | bytearray) -> tuple[int, int]:
    c, i = TWO_U32.unpack(_need(data, TWO_U32, "Set_Controller_Mode"))
    return int(c), int(i)
