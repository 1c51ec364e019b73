"""The MIT "mini cheetah" motor protocol (T-Motor AK series, CubeMars and their copies).

Pure encode and decode, no I/O. Source: Ben Katz's mbed ``motorcontrol`` firmware,
``CAN/CAN_com.cpp`` (``unpack_cmd``, ``pack_reply``), ``math_ops.cpp``
(``float_to_uint``, ``uint_to_float``) and ``main.cpp`` (``onMsgReceived``):

* the host sends 8-byte frames on the motor's CAN id (11-bit). ``FF FF FF FF FF FF FF FC``
  enters motor mode, ``… FD`` exits it (rest mode), ``… FE`` sets the present position
  as zero; any other 8 bytes are a command, obeyed only in motor mode::

      p_des 16 bits | v_des 12 | kp 12 | kd 12 | t_ff 12       (big-endian, packed)
      τ = kp (p_des − p) + kd (v_des − v) + t_ff

* every frame on the motor's id, whatever its mode, is answered on the master id with
  the motor's id in byte 0 then ``p 16 | v 12 | i·K_T 12`` (6 bytes). CubeMars' AK
  firmware adds byte 6 temperature and byte 7 an error code (8 bytes, ``reply_bytes``).

``uint_to_float(x, lo, hi, bits) = x · (hi − lo) / (2^bits − 1) + lo`` in float32. No code
decodes to 0: codes 2047 and 2048 of a 12-bit ±T range are ∓T/4095. ``float_to_uint``
truncates, and a value outside its range overflows into the neighbouring field, so the
host never sends one (:class:`ProtocolError`), and sends torques through
:meth:`Codec.torque_code`: the code whose decoded torque is nearest to, but not larger in
magnitude than, the request; within ``T/4095`` of zero, the smallest magnitude there is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ..config import require
from ..errors import ProtocolError
from .fixedpoint import TorqueField, code_values, float_to_uint, uint_to_float

ENTER_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFC,))
EXIT_MOTOR_MODE = bytes((0xFF,) * 7 + (0xFD,))
SET_ZERO = bytes((0xFF,) * 7 + (0xFE,))
SPECIAL = {ENTER_MOTOR_MODE: "enter", EXIT_MOTOR_MODE: "exit", SET_ZERO: "zero"}

#: CubeMars' error codes (byte 7 of the 8-byte reply).
ERRORS = {
    0: "no fault",
    1: "over-temperature",
    2: "over-current",
    3: "over-voltage",
    4: "under-voltage",
    5: "encoder fault",
    6: "phase current unbalance",
}


@dataclass(frozen=True)
class MotorModel:
    """A motor's ranges as its firmware scales the fields (output side, rad, N m)."""

    name: str
    p_max: float
    v_max: float
    t_max: float
    kp_max: float = 500.0
    kd_max: float = 5.0


#: T-Motor / CubeMars AK datasheets' MIT-mode ranges (the AK series manual's table, as
#: carried by the public TMotorCANControl parameter tables).
MODELS = {
    m.name: m
    for m in (
        MotorModel("AK80-9", 12.5, 50.0, 18.0),
        MotorModel("AK70-10", 12.5, 50.0, 25.0),
        MotorModel("AK60-6", 12.5, 50.0, 15.0),
        MotorModel("AK80-6", 12.5, 76.0, 12.0),
    )
}

MAX_STD_ID = 0x7FF


@dataclass(frozen=True)
class MitConfig:
    """The ``[mit]`` table; joint ``i`` is motor ``node_ids[i]`` of model ``models[i]``."""

    node_ids: tuple[int, ...] = (1, 2)
    models: tuple[str, ...] = ("AK80-9", "AK80-9")
    master_id: int = 0  # the id the motors answer on (the firmware's CAN_MASTER)
    reply_bytes: int = 6  # 6: Katz's firmware; 8: CubeMars (temperature, error code)

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one motor")
        require(
            all(1 <= n <= MAX_STD_ID for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique 11-bit ids in 1..{MAX_STD_ID}, got {list(self.node_ids)}",
        )
        require(
            all(n <= 0xFF for n in self.node_ids),
            "node_ids must be at most 255: the reply names its motor in one byte",
        )
        require(
            0 <= self.master_id <= MAX_STD_ID and self.master_id not in self.node_ids,
            f"master_id must be an 11-bit id that is no motor's, got {self.master_id}",
        )
        require(
            len(self.models) == len(self.node_ids),
            f"models must have one entry per node id ({len(self.node_ids)})",
        )
        unknown = [m for m in self.models if m not in MODELS]
        require(not unknown, f"unknown motor model {unknown[:1]} (known: {', '.join(MODELS)})")
        require(self.reply_bytes in (6, 8), "reply_bytes must be 6 (Katz) or 8 (CubeMars)")


@dataclass(frozen=True, slots=True)
class Command:
    p: float
    v: float
    kp: float
    kd: float
    t_ff: float


@dataclass(frozen=True, slots=True)
class Reply:
    motor: int
    p: float
    v: float
    t: float
    temperature: int | None = None
    error: int = 0


class Codec:
    """Frames of one motor model: command and reply packing; no I/O."""

    def __init__(self, model: MotorModel) -> None:
        self.model = model
        self.field = TorqueField(model.t_max, 12, "MIT command")
        #: every torque code's value as the firmware decodes it
        self.torques = self.field.table
        m = self.model
        self._positions = code_values(-m.p_max, m.p_max, 16)
        self._velocities = code_values(-m.v_max, m.v_max, 12)
        self.zero_hi = self.field.zero_hi  # smallest positive torque code
        self.zero_lo = self.field.zero_lo  # smallest-magnitude negative one
        self.torque_floor = self.field.floor
        #: The 12-bit code sent for a torque (N m): toward zero, never beyond ``±t_max``.
        self.torque_code = self.field.code

    # ------------------------------------------------------------------ command
    def _code(self, what: str, x: float, lo: float, hi: float, bits: int) -> int:
        if not lo <= x <= hi:  # also NaN
            raise ProtocolError(f"MIT command: {what} {x!r} outside [{lo:g}, {hi:g}]")
        return min((1 << bits) - 1, float_to_uint(x, lo, hi, bits))

    def encode_command(self, c: Command) -> bytes:
        m = self.model
        p = self._code("position", c.p, -m.p_max, m.p_max, 16)
        v = self._code("velocity", c.v, -m.v_max, m.v_max, 12)
        kp = self._code("kp", c.kp, 0.0, m.kp_max, 12)
        kd = self._code("kd", c.kd, 0.0, m.kd_max, 12)
        t = self.torque_code(c.t_ff)
        return pack_command(p, v, kp, kd, t)

    def encode_torque(self, tau: float) -> bytes:
        """Torque only: kp = kd = 0 (p_des, v_des at their mid codes, ≈ 0)."""
        return pack_command(0x7FFF, 0x7FF, 0, 0, self.torque_code(tau))

    def decode_command(self, data: bytes | bytearray) -> Command:
        """What the firmware's ``unpack_cmd`` makes of an 8-byte command."""
        if len(data) != 8:
            raise ProtocolError(f"MIT command: expected 8 bytes, got {len(data)}")
        p, v, kp, kd, t = unpack_command(data)
        m = self.model
        return Command(
            uint_to_float(p, -m.p_max, m.p_max, 16),
            uint_to_float(v, -m.v_max, m.v_max, 12),
            uint_to_float(kp, 0.0, m.kp_max, 12),
            uint_to_float(kd, 0.0, m.kd_max, 12),
            self.torques[t],
        )

    # ------------------------------------------------------------------ reply
    def encode_reply(self, r: Reply, reply_bytes: int = 6) -> bytes:
        """``pack_reply`` as the firmware does it: truncation, and a value beyond its range
        spills into the byte beside it (C's ``uint8_t`` stores keep the low 8 bits)."""
        m = self.model
        p = float_to_uint(r.p, -m.p_max, m.p_max, 16)
        v = float_to_uint(r.v, -m.v_max, m.v_max, 12)
        t = float_to_uint(r.t, -m.t_max, m.t_max, 12)
        body = [r.motor, p >> 8, p, v >> 4, ((v & 0xF) << 4) + (t >> 8), t]
        if reply_bytes == 8:
            body += [r.temperature or 0, r.error]
        return bytes(b & 0xFF for b in body)

    def decode_reply(self, data: bytes | bytearray, reply_bytes: int = 6) -> Reply:
        if len(data) != reply_bytes:
            raise ProtocolError(f"MIT reply: expected {reply_bytes} bytes, got {len(data)}")
        p = data[1] << 8 | data[2]
        v = data[3] << 4 | data[4] >> 4
        t = (data[4] & 0xF) << 8 | data[5]
        return Reply(
            data[0],
            self._positions[p],
            self._velocities[v],
            self.torques[t],
            data[6] if reply_bytes == 8 else None,
            data[7] if reply_bytes == 8 else 0,
        )


def pack_command(p: int, v: int, kp: int, kd: int, t: int) -> bytes:
    return bytes(
        (p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | kp >> 8, kp & 0xFF, kd >> 4,
         (kd & 0xF) << 4 | t >> 8, t & 0xFF)
    )  # fmt: skip


def unpack_command(d: bytes | bytearray | Sequence[int]) -> tuple[int, int, int, int, int]:
    return (
        d[0] << 8 | d[1],
        d[2] << 4 | d[3] >> 4,
        (d[3] & 0xF) << 8 | d[4],
        d[5] << 4 | d[6] >> 4,
        (d[6] & 0xF) << 8 | d[7],
    )
