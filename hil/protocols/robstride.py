"""The RobStride private CAN protocol (RS01, RS02, RS03, RS04): pure encode and decode.

Sources: the RobStride user manuals' "communication protocol" chapter (RS01–RS04, the
vendor's ``RobStride/Product_Information`` repository) as the vendor's own sample
driver implements it (``RobStride/SampleProgram``, ``RS/Robstride01.cpp``:
``RobStride_Motor_move_control``, ``Enable_Motor``, ``Disenable_Motor``,
``Set_ZeroPos``, ``RobStride_Motor_Analysis``); the ranges per model as carried by the
public ``kscalelabs/robstride`` driver (``src/actuator_types.rs``), which match the
manuals' tables. Every frame is CAN 2.0B with a 29-bit id, 8 data bytes, 1 Mbit/s::

    bits 28-24 communication type | bits 23-8 data area 2 | bits 7-0 target id

* type 1, operation control (host → motor): data area 2 is the torque, 16 bits over
  ``±T``; data bytes 0-1 target angle, 2-3 target velocity, 4-5 kp, 6-7 kd, each 16
  bits big-endian over its range: ``τ = kp (p_des − p) + kd (v_des − v) + t_ff``;
* type 2, feedback (motor → host), the answer to types 1, 3, 4 and 6: data area 2 is
  bits 23-22 mode (0 reset, 1 calibration, 2 run), bits 21-16 faults, bits 15-8 the
  motor's id; the target byte is the host's id. Data: angle, velocity, torque (16 bits
  big-endian each over its range), temperature in 0.1 °C (16 bits);
* type 3 enable, type 4 stop (data byte 0 = 1 also clears faults), type 6 set the
  mechanical zero (data byte 0 = 1): data area 2 carries the host id;
* type 0 get device id (answered on target 0xFE with the MCU's unique id); type 21
  fault feedback: data bytes 0-3 the fault word, 4-7 the warning word (little-endian,
  as the manual's parameter words are).

The firmware decodes ``x · span / 65535 + lo`` in float32 and encodes by clamping and
truncation (the sample's ``uint16_to_float``, ``float_to_uint``): the torque field is a
:class:`~hil.protocols.fixedpoint.TorqueField` of 16 bits, as the MIT profile's is of 12.
The vendor sample's own ``P_MIN``/``P_MAX`` are ±12.5 rad where the manual says ±4π; the
manual is followed here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..config import require
from ..errors import ProtocolError
from .fixedpoint import TorqueField, code_values, float_to_uint, uint_to_float

GET_ID, CONTROL, FEEDBACK, ENABLE, STOP, SET_ZERO, FAULT_FEEDBACK = 0, 1, 2, 3, 4, 6, 21
MODE_RESET, MODE_CALIBRATION, MODE_RUN = 0, 1, 2
MODES = {MODE_RESET: "reset", MODE_CALIBRATION: "calibration", MODE_RUN: "run"}

#: Fault bits of a feedback frame's id (bits 21-16, as bit 0-5 here).
FAULT_BITS = {
    0: "under-voltage",
    1: "over-current (drive fault)",
    2: "over-temperature",
    3: "magnetic encoder fault",
    4: "stall overload",
    5: "not calibrated",
}
#: Fault word of a type-21 frame (the manual's table).
FAULT_WORD_BITS = {
    0: "motor over-temperature",
    1: "driver chip fault",
    2: "under-voltage",
    3: "over-voltage",
    4: "phase B over-current",
    5: "phase C over-current",
    7: "encoder not calibrated",
    16: "phase A over-current",
}
FAULT_OVER_TEMPERATURE = 1 << 2
MAX_EXT_ID = 0x1FFFFFFF


def fault_text(bits: int, table: dict[int, str] = FAULT_BITS) -> str:
    names = [name for b, name in table.items() if bits >> b & 1]
    return ", ".join(names) or f"fault bits {bits:#x}"


@dataclass(frozen=True)
class MotorModel:
    """A model's field ranges (output side: rad, rad/s, N m)."""

    name: str
    p_max: float
    v_max: float
    t_max: float
    kp_max: float
    kd_max: float


MODELS = {
    m.name: m
    for m in (
        MotorModel("RS01", 4 * math.pi, 44.0, 17.0, 500.0, 5.0),
        MotorModel("RS02", 4 * math.pi, 44.0, 17.0, 500.0, 5.0),
        MotorModel("RS03", 4 * math.pi, 20.0, 60.0, 5000.0, 100.0),
        MotorModel("RS04", 4 * math.pi, 15.0, 120.0, 5000.0, 100.0),
    )
}


@dataclass(frozen=True)
class RobstrideConfig:
    """The ``[robstride]`` table; joint ``i`` is motor ``node_ids[i]`` of ``models[i]``."""

    node_ids: tuple[int, ...] = (1, 2)
    models: tuple[str, ...] = ("RS03", "RS01")
    host_id: int = 0xFD  # the vendor's default master id

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one motor")
        require(
            all(1 <= n <= 0xFD for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique motor ids in 1..253, got {list(self.node_ids)}",
        )
        require(
            0 <= self.host_id <= 0xFF and self.host_id not in self.node_ids,
            f"host_id must be a byte that is no motor's id, got {self.host_id}",
        )
        require(
            len(self.models) == len(self.node_ids),
            f"models must have one entry per node id ({len(self.node_ids)})",
        )
        unknown = [m for m in self.models if m not in MODELS]
        require(not unknown, f"unknown motor model {unknown[:1]} (known: {', '.join(MODELS)})")


def make_id(kind: int, area2: int, target: int) -> int:
    return kind << 24 | (area2 & 0xFFFF) << 8 | (target & 0xFF)


def split_id(arb: int) -> tuple[int, int, int]:
    """(communication type, data area 2, target byte) of a 29-bit id."""
    return arb >> 24 & 0x1F, arb >> 8 & 0xFFFF, arb & 0xFF


def _clamped_code(x: float, lo: float, hi: float) -> int:
    """The firmware's ``float_to_uint`` (16 bits): clamped, then truncated."""
    x = hi if x > hi else (lo if x < lo else x)
    return min(0xFFFF, float_to_uint(x, lo, hi, 16))


@dataclass(frozen=True, slots=True)
class Command:
    t: float
    p: float
    v: float
    kp: float
    kd: float


@dataclass(frozen=True, slots=True)
class Feedback:
    motor: int
    host: int
    mode: int
    faults: int
    p: float
    v: float
    t: float
    temp_c: float


class Codec:
    """Frames of one motor model; no I/O."""

    def __init__(self, model: MotorModel) -> None:
        self.model = model
        self.field = TorqueField(model.t_max, 16, "Robstride operation control")
        self.torque_code = self.field.code
        self.torque_floor = self.field.floor
        # a feedback frame's position, velocity and torque: every code's value (each cycle)
        self._feedback_values = tuple(
            code_values(-lim, lim, 16) for lim in (model.p_max, model.v_max, model.t_max)
        )

    def _code(self, what: str, x: float, lo: float, hi: float) -> int:
        if not lo <= x <= hi:  # also NaN
            raise ProtocolError(f"Robstride command: {what} {x!r} outside [{lo:g}, {hi:g}]")
        return _clamped_code(x, lo, hi)

    # ------------------------------------------------------------------ host → motor
    def encode_command(self, motor: int, c: Command) -> tuple[int, bytes]:
        m = self.model
        p = self._code("angle", c.p, -m.p_max, m.p_max)
        v = self._code("velocity", c.v, -m.v_max, m.v_max)
        kp = self._code("kp", c.kp, 0.0, m.kp_max)
        kd = self._code("kd", c.kd, 0.0, m.kd_max)
        data = bytes((p >> 8, p & 0xFF, v >> 8, v & 0xFF, kp >> 8, kp & 0xFF, kd >> 8, kd & 0xFF))
        return make_id(CONTROL, self.torque_code(c.t), motor), data

    def encode_torque(self, motor: int, tau: float) -> tuple[int, bytes]:
        """Torque only: kp = kd = 0 (angle and velocity at their mid codes, ≈ 0)."""
        return make_id(CONTROL, self.torque_code(tau), motor), _TORQUE_ONLY

    def decode_command(self, arb: int, data: bytes | bytearray) -> Command:
        """What the firmware makes of an operation-control frame."""
        if len(data) != 8:
            raise ProtocolError(f"Robstride command: expected 8 bytes, got {len(data)}")
        m = self.model
        t = arb >> 8 & 0xFFFF

        def f(hi_byte: int, lo: float, hi: float) -> float:
            return uint_to_float(data[hi_byte] << 8 | data[hi_byte + 1], lo, hi, 16)

        return Command(
            self.field.value(t),
            f(0, -m.p_max, m.p_max),
            f(2, -m.v_max, m.v_max),
            f(4, 0.0, m.kp_max),
            f(6, 0.0, m.kd_max),
        )

    # ------------------------------------------------------------------ motor → host
    def encode_feedback(self, fb: Feedback) -> tuple[int, bytes]:
        m = self.model
        area2 = (fb.mode & 3) << 14 | (fb.faults & 0x3F) << 8 | (fb.motor & 0xFF)
        p = _clamped_code(fb.p, -m.p_max, m.p_max)
        v = _clamped_code(fb.v, -m.v_max, m.v_max)
        t = _clamped_code(fb.t, -m.t_max, m.t_max)
        temp = max(0, min(0xFFFF, round(fb.temp_c * 10)))
        data = bytes((p >> 8, p & 0xFF, v >> 8, v & 0xFF, t >> 8, t & 0xFF, temp >> 8, temp & 0xFF))
        return make_id(FEEDBACK, area2, fb.host), data

    def decode_feedback(self, arb: int, data: bytes | bytearray) -> Feedback:
        if len(data) != 8:
            raise ProtocolError(f"Robstride feedback: expected 8 bytes, got {len(data)}")
        _, area2, host = split_id(arb)
        p, v, t = self._feedback_values
        return Feedback(
            area2 & 0xFF,
            host,
            area2 >> 14 & 3,
            area2 >> 8 & 0x3F,
            p[data[0] << 8 | data[1]],
            v[data[2] << 8 | data[3]],
            t[data[4] << 8 | data[5]],
            (data[6] << 8 | data[7]) * 0.1,
        )


_TORQUE_ONLY = bytes((0x7F, 0xFF, 0x7F, 0xFF, 0, 0, 0, 0))


def mode_frame(kind: int, host: int, motor: int, byte0: int = 0) -> tuple[int, bytes]:
    """Enable (3), stop (4; ``byte0`` = 1 clears faults), set zero (6; ``byte0`` = 1)."""
    return make_id(kind, host, motor), bytes((byte0, 0, 0, 0, 0, 0, 0, 0))


def encode_fault_frame(motor: int, host: int, fault: int, warning: int) -> tuple[int, bytes]:
    return make_id(FAULT_FEEDBACK, motor, host), fault.to_bytes(4, "little") + warning.to_bytes(
        4, "little"
    )


def decode_fault_frame(data: bytes | bytearray) -> tuple[int, int]:
    if len(data) != 8:
        raise ProtocolError(f"Robstride fault feedback: expected 8 bytes, got {len(data)}")
    return int.from_bytes(data[:4], "little"), int.from_bytes(data[4:], "little")
