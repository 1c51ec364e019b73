"""moteus (mjbots) over CAN-FD: the register protocol's subframes; pure encode/decode.

Sources (mjbots/moteus ``docs/protocol/can.md`` and ``docs/protocol/registers.md``,
which ``docs/reference.md`` points to; mjlib ``mjlib/multiplex/micro_server.cc``, the
firmware's parser; the ``moteus`` Python package's ``moteus.py``, ``protocol.py`` and
``multiplex.py``, whose frames the tests compare byte for byte):

* CAN-FD, 1 Mbit/s nominal, 5 Mbit/s data. Id ``source << 8 | destination`` (7-bit
  each), ``0x8000`` set when the host wants a reply; extended when above 0x7ff (as the
  package sends it), "otherwise whether or not a frame is extended is not considered".
  The reply comes from the servo to the host: ``servo << 8 | host``.
* A frame is a sequence of subframes, little-endian, ``varuint`` counts and registers:
  ``0x00/04/08/0c`` write int8/int16/int32/float, ``0x10/14/18/1c`` read, ``0x20/24/28/2c``
  reply, the number of registers in the 2 LSBs (1-3) or else a varuint after the type;
  ``0x30``/``0x31`` write/read error (register, error: 1 unknown register, 2 not
  writeable); ``0x50`` NOP, also the padding up to a CAN-FD length.
* Registers: 0x000 mode (0 stopped, writing it clears faults; 1 fault; 10 position; 11
  timeout), 0x001 position (rev), 0x002 velocity (rev/s), 0x003 torque (N m), 0x00d
  voltage, 0x00e temperature (°C), 0x00f fault code; position-mode commands 0x020
  position, 0x021 velocity, 0x022 feed-forward torque, 0x023 kp scale, 0x024 kd scale,
  0x025 maximum torque. The mode must be written before the other registers of a command.
* Integer mappings (int8/int16/int32 LSB): position 0.01/0.0001/0.00001 rev, velocity
  0.1/0.00025/0.00001 rev/s, torque 0.5/0.01/0.001 N m, voltage 0.5/0.1/0.001 V,
  temperature 1/0.1/0.001 °C; the most negative integer is NaN.

The host's frames are fixed: a position-mode command (mode 10, then 0x022-0x025 as
floats: ``τ_ff``, kp scale 0, kd scale 0, the torque limit) or a stop (mode 0), each with
the query the package sends by default (mode int8, position/velocity/torque float,
voltage/temperature/fault int8). Floats need no quantizer: a torque is rounded toward
zero to float32, so the servo never gets more than was asked. The struct codec here is
what the loop uses; ``bench/bench_moteus_codec.py`` measures it against the package's.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import IntEnum

from ..config import require
from ..errors import ProtocolError

REPLY_REQUESTED = 0x8000
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
NOP = 0x50
WRITE_ERROR = 0x30
READ_ERROR = 0x31
#: error numbers in 0x30/0x31 subframes (micro_server.cc ``EmitWriteError``)
UNKNOWN_REGISTER = 1
NOT_WRITEABLE = 2

INT8, INT16, INT32, F32 = range(4)
_TYPES = (struct.Struct("<b"), struct.Struct("<h"), struct.Struct("<i"), struct.Struct("<f"))
_NAN_INT = (-128, -32768, -(2**31))


class Mode(IntEnum):
    STOPPED = 0
    FAULT = 1
    POSITION = 10
    TIMEOUT = 11


class Reg(IntEnum):
    MODE = 0x000
    POSITION = 0x001
    VELOCITY = 0x002
    TORQUE = 0x003
    VOLTAGE = 0x00D
    TEMPERATURE = 0x00E
    FAULT = 0x00F
    COMMAND_POSITION = 0x020
    COMMAND_VELOCITY = 0x021
    COMMAND_FEEDFORWARD_TORQUE = 0x022
    COMMAND_KP_SCALE = 0x023
    COMMAND_KD_SCALE = 0x024
    COMMAND_MAX_TORQUE = 0x025
    COMMAND_TIMEOUT = 0x027


#: int8/int16/int32 LSB of each register the twin and the host read or write (float: 1)
SCALES: dict[int, tuple[float, float, float]] = {
    Reg.MODE: (1, 1, 1),
    Reg.POSITION: (0.01, 0.0001, 0.00001),
    Reg.VELOCITY: (0.1, 0.00025, 0.00001),
    Reg.TORQUE: (0.5, 0.01, 0.001),
    Reg.VOLTAGE: (0.5, 0.1, 0.001),
    Reg.TEMPERATURE: (1.0, 0.1, 0.001),
    Reg.FAULT: (1, 1, 1),
    Reg.COMMAND_POSITION: (0.01, 0.0001, 0.00001),
    Reg.COMMAND_VELOCITY: (0.1, 0.00025, 0.00001),
    Reg.COMMAND_FEEDFORWARD_TORQUE: (0.5, 0.01, 0.001),
    Reg.COMMAND_KP_SCALE: (1 / 127, 1 / 32767, 1 / 2147483647),
    Reg.COMMAND_KD_SCALE: (1 / 127, 1 / 32767, 1 / 2147483647),
    Reg.COMMAND_MAX_TORQUE: (0.5, 0.01, 0.001),
    Reg.COMMAND_TIMEOUT: (0.01, 0.001, 0.000001),
}

#: registers/docs' fault codes (0x00f) the host names
FAULTS = {
    32: "calibration fault",
    33: "motor driver fault",
    34: "over voltage",
    35: "encoder fault",
    36: "motor not configured",
    37: "pwm cycle overrun",
    38: "over temperature",
    39: "outside limit",
    40: "under voltage",
    41: "config changed",
    42: "theta invalid",
    43: "position invalid",
    44: "driver enable fault",
    46: "timing violation",
    49: "position control error",
    50: "velocity control error",
}

#: the package's default query (``Controller._make_query_data``, QueryResolution):
#: read int8 x1 from 0x000, float x3 from 0x001, int8 x3 from 0x00d
QUERY = bytes((0x11, 0x00, 0x1F, 0x01, 0x13, 0x0D))
_POSITION_HEAD = bytes((0x01, 0x00, Mode.POSITION, 0x0C, 0x04, 0x22))
_STOP = bytes((0x01, 0x00, Mode.STOPPED))
_F4 = struct.Struct("<ffff")
_F1 = struct.Struct("<f")
_I1 = struct.Struct("<i")
_REPLY = struct.Struct("<2xb2xfff2xbbB")  # the fixed reply to QUERY
_HEAD0, _HEAD1, _HEAD2 = b"\x21\x00", b"\x2f\x01", b"\x23\x0d"  # at 0, 3 and 17
REPLY_LEN = 22  # before padding


def fd_length(n: int) -> int:
    """The CAN-FD data length ``n`` bytes are carried in (ISO 11898-1:2015 DLC table)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ProtocolError(f"moteus frame: {n} bytes exceed a CAN-FD frame (64)")


def pad(data: bytes) -> bytes:
    """``data`` padded with NOP to a CAN-FD length (``can.md``: padding "should be NOP")."""
    return data + bytes((NOP,)) * (fd_length(len(data)) - len(data))


def f32_toward_zero(x: float) -> float:
    """``x`` as a float32 no larger in magnitude (a torque the servo gets is never more)."""
    (v,) = _F1.unpack(_F1.pack(x))
    if abs(v) > abs(x):
        (bits,) = _I1.unpack(_F1.pack(v))
        (v,) = _F1.unpack(_I1.pack(bits - 1))  # one step less in magnitude, either sign
    return float(v)


def arbitration_id(source: int, dest: int, reply: bool) -> int:
    return (REPLY_REQUESTED if reply else 0) | (source & 0x7F) << 8 | (dest & 0x7F)


def split_id(arb: int) -> tuple[int, int, bool]:
    """``(source, destination, reply requested)`` of an id (the 13-bit prefix ignored)."""
    return (arb >> 8) & 0x7F, arb & 0x7F, bool(arb & REPLY_REQUESTED)


def encode_position(tau: float, max_torque: float) -> bytes:
    """Position mode, kp = kd scale 0: the servo applies ``τ_ff`` (N m at its output),
    limited to ``max_torque``; with the query, padded."""
    return pad(
        _POSITION_HEAD + _F4.pack(f32_toward_zero(tau), 0.0, 0.0, f32_toward_zero(max_torque))
        + QUERY
    )  # fmt: skip


def encode_stop(query: bool = True) -> bytes:
    return pad(_STOP + QUERY if query else _STOP)


def encode_query() -> bytes:
    return pad(QUERY)


@dataclass(frozen=True, slots=True)
class Reply:
    """The query's answer in the servo's units (rev, rev/s, N m, V, °C)."""

    mode: int
    position: float
    velocity: float
    torque: float
    voltage: float
    temperature: float
    fault: int


def encode_reply(r: Reply) -> bytes:
    """The servo's answer to :data:`QUERY` (floats for the float reads, int8 for the rest)."""
    v = _int_of(Reg.VOLTAGE, INT8, r.voltage)
    t = _int_of(Reg.TEMPERATURE, INT8, r.temperature)
    return pad(
        bytes((0x21, 0x00, r.mode & 0xFF, 0x2F, 0x01))
        + struct.pack("<fff", r.position, r.velocity, r.torque)
        + bytes((0x23, 0x0D, v & 0xFF, t & 0xFF, r.fault & 0xFF))
    )


def decode_reply(data: bytes | bytearray) -> Reply:
    """The answer to :data:`QUERY`: the fixed layout fast, anything else by the parser
    (a read error, another order); a register missing is a :class:`ProtocolError`."""
    if (
        len(data) >= REPLY_LEN
        and data[0:2] == _HEAD0 and data[3:5] == _HEAD1 and data[17:19] == _HEAD2
    ):  # fmt: skip
        mode, p, v, t, volt, temp, fault = _REPLY.unpack_from(data)
        return Reply(
            mode, p, v, t, scaled(Reg.VOLTAGE, INT8, volt), scaled(Reg.TEMPERATURE, INT8, temp),
            fault,
        )  # fmt: skip
    values: dict[int, float] = {}
    for kind, reg, typ, value in parse(data):
        if kind == "reply":
            values[reg] = scaled(reg, typ, value)
        elif kind == "read_error":
            raise ProtocolError(f"moteus reply: read error {value} on register {reg:#05x}")
    try:
        return Reply(
            int(values[Reg.MODE]), values[Reg.POSITION], values[Reg.VELOCITY],
            values[Reg.TORQUE], values.get(Reg.VOLTAGE, math.nan),
            values.get(Reg.TEMPERATURE, math.nan), int(values.get(Reg.FAULT, 0)),
        )  # fmt: skip
    except (KeyError, ValueError) as exc:
        raise ProtocolError(f"moteus reply: register {exc} missing or NaN") from None


def command_torque(data: bytes | bytearray) -> float | None:
    """The feed-forward torque (0x022, N m) of a position-mode command, None for any
    other frame: what a bus recording says a servo was told."""
    try:
        writes = {reg: (typ, v) for kind, reg, typ, v in parse(data) if kind == "write"}
    except ProtocolError:
        return None
    mode = writes.get(Reg.MODE)
    if mode is None or scaled(Reg.MODE, *mode) != Mode.POSITION:
        return None
    ff = writes.get(Reg.COMMAND_FEEDFORWARD_TORQUE)
    return 0.0 if ff is None else scaled(Reg.COMMAND_FEEDFORWARD_TORQUE, *ff)


# --------------------------------------------------------------------------- the parser


def _varuint(data: bytes | bytearray, i: int) -> tuple[int, int]:
    """A varuint at ``i`` (at most 5 bytes), and the offset after it."""
    result = 0
    for k in range(5):
        if i + k >= len(data):
            raise ProtocolError("moteus frame: varuint runs past the frame")
        b = data[i + k]
        result |= (b & 0x7F) << (7 * k)
        if not b & 0x80:
            return result, i + k + 1
    raise ProtocolError("moteus frame: varuint longer than 5 bytes")


#: ``(kind, register, type, value)``: kind write, read, reply, write_error or read_error; a
#: read is one entry per subframe (value: its number of registers), an error's value its
#: error number
Subframe = tuple[str, int, int, float]


def parse(data: bytes | bytearray) -> list[Subframe]:
    """Every register subframe of a frame, in order, as micro_server.cc reads them: a
    subframe cut short or of a type it does not know ends the parse with a
    :class:`ProtocolError` whose ``args[1]`` holds the subframes before it (the firmware
    has acted on those: they stand)."""
    out: list[Subframe] = []
    i = 0
    n = len(data)
    try:
        while i < n:
            cmd = data[i]
            i += 1
            if cmd == NOP:
                continue
            upper = cmd & 0xF0
            if upper in (0x00, 0x10, 0x20):
                typ = (cmd >> 2) & 3
                count = cmd & 3
                if not count:
                    count, i = _varuint(data, i)
                reg, i = _varuint(data, i)
                kind = ("write", "read", "reply")[upper >> 4]
                if kind == "read":  # one entry per subframe: its registers' count
                    out.append((kind, reg, typ, count))
                    continue
                st = _TYPES[typ]
                for k in range(count):
                    if i + st.size > n:
                        raise ProtocolError(
                            f"moteus frame: {kind} of register {reg + k:#05x} cut short"
                        )
                    out.append((kind, reg + k, typ, st.unpack_from(data, i)[0]))
                    i += st.size
            elif cmd in (WRITE_ERROR, READ_ERROR):
                reg, i = _varuint(data, i)
                err, i = _varuint(data, i)
                out.append(("write_error" if cmd == WRITE_ERROR else "read_error", reg, 0, err))
            else:
                raise ProtocolError(f"moteus frame: unknown subframe type {cmd:#04x}")
    except ProtocolError as exc:
        raise ProtocolError(str(exc), out) from None
    return out


def scaled(reg: int, typ: int, value: float) -> float:
    """A register's value in its unit (the integer mappings; NaN for the most negative)."""
    if typ == F32:
        return float(value)
    if value == _NAN_INT[typ]:
        return math.nan
    return value * SCALES.get(reg, (1, 1, 1))[typ]


def encode_value(reg: int, typ: int, x: float) -> bytes:
    """``x`` (in ``reg``'s unit) as a value of type ``typ``."""
    if typ == F32:
        return _F1.pack(x)
    return _TYPES[typ].pack(_int_of(reg, typ, x))


def subframe_head(base: int, typ: int, count: int, reg: int) -> bytes:
    """A register subframe's type byte, count (in the 2 LSBs when 1-3) and start."""
    head = bytearray((base | typ << 2 | (count if count <= 3 else 0),))
    if count > 3:
        head += varuint(count)
    return bytes(head + varuint(reg))


def varuint(x: int) -> bytes:
    out = bytearray()
    while True:
        b = x & 0x7F
        x >>= 7
        out.append(b | (0x80 if x else 0))
        if not x:
            return bytes(out)


def _int_of(reg: int, typ: int, x: float) -> int:
    """``x`` in ``reg``'s integer mapping, saturated, NaN the most negative (as the
    package's ``saturate``)."""
    if not math.isfinite(x):
        return _NAN_INT[typ]
    m = -_NAN_INT[typ] - 1
    return max(-m, min(m, int(x / SCALES[reg][typ])))


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class MoteusConfig:
    """The ``[moteus]`` table; joint ``i`` is the servo with CAN id ``node_ids[i]``.

    ``source_id`` is the host's id (the high byte of its frames' ids, where the servos
    answer). The servos' own ``servo.default_timeout_s`` is their watchdog; commission
    ``servo.timeout_mode = 0`` (stopped) so that a timed-out servo applies no torque (its
    default, 12, damps with up to ``servo.timeout_max_torque_Nm``, which can exceed
    ``T_i``).
    """

    node_ids: tuple[int, ...] = (1, 2)
    source_id: int = 0
    bitrate_switch: bool = True  # the data phase at the bus's data_bitrate (moteus: 5 Mbit/s)

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one servo")
        require(
            all(1 <= n <= 0x7E for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique servo ids in 1..126, got {list(self.node_ids)}",
        )
        require(
            0 <= self.source_id <= 0x7E and self.source_id not in self.node_ids,
            f"source_id must be a 7-bit id that is no servo's, got {self.source_id}",
        )
