"""The default wire protocol between host and drives: pure encoding, no I/O.

Host (``hil``) and simulator (``firmware_sim``) share this module so they cannot
disagree on a byte. Every frame is little-endian with a fixed length; the layout
tables in :data:`LAYOUTS` are the single source of truth for the codec and for
the DBC file (:mod:`hil.dbc`). Per-joint frames carry the node in the CAN id
(``base + node``), CANopen style. The message dataclasses hold wire values and
:meth:`Codec.encode` rejects anything outside them; the per-cycle fast paths
take the host's unbounded cycle counter and wrap it instead.

The protocol shares a bus with CANopen devices (see :class:`WireConfig` for the ids):
no frame lands on an id CANopen gives a fixed service (:mod:`.cia301`), per-joint
STATE and TORQUE are TPDO1 / RPDO1 of their node, and EMCY is CiA 301's EMCY.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NoReturn

from ..catalogue import HOST, BusNode, FrameLayout, SignalLayout
from ..config import require
from ..errors import ProtocolError
from .cia301 import fixed_meaning
from .state import DriveState

MAX_STD_ID = 0x7FF
MAX_NODE = 127
#: The largest torque the TORQUE_CMD field carries, in LSB (toward zero: -2^31 is not used).
TORQUE_RAW_MAX = (1 << 31) - 1

Buffer = bytes | bytearray | memoryview


class Command(IntEnum):
    """Host-to-drive state requests (DRIVE_COMMAND frame)."""

    ENABLE = 1  # DISABLED -> ENABLED
    DISABLE = 2  # any state -> torque off (ENABLED -> DISABLED)
    RESET = 3  # clear a latched FAULT or TIMEOUT -> DISABLED


class FaultCode(IntEnum):
    """Why a drive left ENABLED; CiA 301/402 emergency codes (the EMCY frame is CiA 301's)."""

    NONE = 0x0000  # no fault (also sent in EMCY to signal "fault cleared")
    OVERCURRENT = 0x2310  # motor current above its continuous limit
    INTERNAL = 0x6100  # firmware error inside the drive
    ENCODER_FAULT = 0x7305  # position sensor lost or inconsistent (CiA 402: incremental sensor 1)
    WATCHDOG_TIMEOUT = 0x8130  # host stopped sending TORQUE frames (heartbeat/life guard error)
    SETPOINT_CONFLICT = 0x8150  # two different set-points for one cycle (CAN-ID collision)
    COMMAND_REJECTED = 0x8200  # a frame from the host was malformed or not allowed in this state


class SetpointAck(IntEnum):
    """What a drive did with the set-points since its previous SYNC (JOINT_STATE ``flags``)."""

    NONE = 0  # none arrived (or only a copy, or one late by a cycle): the drive holds the last
    APPLIED = 1  # one applied, as sent
    LIMITED = 2  # one applied, clamped at the drive's torque limit (DRIVE_LIMIT, ``T_i``)
    REFUSED = 3  # none applied: set-points answering no SYNC of this drive were refused


#: JOINT_STATE ``flags``: bits 0-5 the low 6 bits of the cycle of the drive's previous SYNC
#: (the window the acknowledgement covers), bits 6-7 the :class:`SetpointAck`.
ACK_CYCLE_MASK = 0x3F


def encode_ack(prev_cycle: int, ack: SetpointAck) -> int:
    return (prev_cycle & ACK_CYCLE_MASK) | (ack << 6)


def decode_ack(flags: int) -> tuple[int, SetpointAck]:
    """``(low 6 bits of the acknowledged cycle, what was done)`` of a JOINT_STATE ``flags``."""
    return flags & ACK_CYCLE_MASK, SetpointAck(flags >> 6)


class FrameKind(enum.Enum):
    """The frame types; per-joint kinds add the node to their base id."""

    SYNC = "sync"
    STATE = "state"
    TORQUE = "torque"
    HEARTBEAT = "heartbeat"
    EMCY = "emcy"
    COMMAND = "command"
    LIMIT = "limit"
    LIMIT_ACK = "limit_ack"


# --------------------------------------------------------------------------- messages


@dataclass(frozen=True, slots=True)
class Sync:
    """Host -> all: starts control cycle ``cycle`` (uint32, wraps)."""

    cycle: int


@dataclass(frozen=True, slots=True)
class JointState:
    """Drive -> host: position sampled at the SYNC whose low 16 bits are ``cycle``."""

    node: int
    counts: int
    cycle: int
    state: DriveState
    flags: int


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """Host -> drive: torque ``raw * torque_lsb`` N m, computed in answer to ``cycle``."""

    node: int
    raw: int
    cycle: int


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Drive -> host, periodic: liveness independent of the control loop."""

    node: int
    state: DriveState
    fault: FaultCode
    counter: int


@dataclass(frozen=True, slots=True)
class Emergency:
    """Drive -> host, on a fault transition: the code plus one diagnostic value.

    On the wire it is a CiA 301 EMCY: the error register (byte 2) follows from the
    code (:func:`error_register`), so it is not a field here."""

    node: int
    code: FaultCode
    state: DriveState
    data: int


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """Host -> drive ``node``, or every drive when ``node`` is 0."""

    command: Command
    node: int


@dataclass(frozen=True, slots=True)
class TorqueLimit:
    """Host -> drive: hold every set-point to ``±raw * torque_lsb`` N m (``safety.tau_max``)."""

    node: int
    raw: int


@dataclass(frozen=True, slots=True)
class TorqueLimitAck:
    """Drive -> host: the torque limit in force, answering a :class:`TorqueLimit`."""

    node: int
    raw: int


Message = (
    Sync
    | JointState
    | TorqueCommand
    | Heartbeat
    | Emergency
    | DriveCommand
    | TorqueLimit
    | TorqueLimitAck
)


# --------------------------------------------------------------------------- layouts


@dataclass(frozen=True)
class Field:
    """One payload field: a ``struct`` code plus what the DBC needs to describe it.

    ``reserved`` fields are not in the message and must be zero on the wire;
    ``derive`` fields are not in the message either: their wire value is
    ``derive(source field's value)``, and a frame with any other is refused;
    ``is_node`` fields hold a configured node or 0 (all); ``scale_attr`` names the
    :class:`WireConfig` attribute giving the physical value of one bit; ``signal``
    renames the field in the DBC where the raw name would mislead (``raw`` -> ``torque``).
    """

    name: str
    code: str
    doc: str
    unit: str = ""
    choices: type[IntEnum] | None = None
    reserved: bool = False
    is_node: bool = False
    scale_attr: str = ""
    signal: str = ""
    source: str = ""
    derive: Callable[[int], int] | None = None

    @property
    def bits(self) -> int:
        return struct.calcsize(self.code) * 8

    @property
    def signed(self) -> bool:
        return self.code.islower()

    @property
    def lo(self) -> int:
        return -(1 << (self.bits - 1)) if self.signed else 0

    @property
    def hi(self) -> int:
        return (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1

    @property
    def signal_name(self) -> str:
        return self.signal or self.name


@dataclass(frozen=True)
class Layout:
    """A frame type: its id (``id_attr`` of :class:`WireConfig`, plus the node when
    ``per_node``), its payload fields in wire order, and which side sends it."""

    kind: FrameKind
    name: str
    message: Callable[..., Message]
    id_attr: str
    per_node: bool
    from_host: bool
    fields: tuple[Field, ...]
    doc: str
    packer: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        fmt = "<" + "".join(f.code for f in self.fields)
        object.__setattr__(self, "packer", struct.Struct(fmt))

    def frame_name(self, node: int) -> str:
        return f"{self.name}_{node}" if self.per_node else self.name


_CYCLE16 = "low 16 bits of the SYNC cycle this frame answers"

#: CiA 301 error register (object 0x1001) bits by emergency code class (the code's top
#: hex digit): 0x2xxx current (bit 1), 0x3xxx voltage (bit 2), 0x4xxx temperature (bit 3).
_REGISTER_CLASS_BITS = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}
_REGISTER_GENERIC = 0x01
_REGISTER_COMMUNICATION = 0x10  # bit 4: 0x81xx communication, 0x82xx protocol error


def error_register(code: int) -> int:
    """CiA 301 error register (0x1001) to send in the EMCY of emergency ``code``.

    0 for 0x0000 (error reset, no error left); otherwise bit 0 (generic) plus the bit
    of the code's class where CiA 301 has one: current, voltage, temperature, and
    communication for the 0x81xx (CAN communication) and 0x82xx (protocol) codes.
    Other classes (0x5xxx hardware, 0x6xxx software, 0x7xxx additional modules,
    0x9xxx external...) have no bit of their own, so they set the generic bit only;
    bits 5 (device profile) and 7 (manufacturer) are never set, being for conditions a
    profile or vendor defines, not for a code class.
    """
    if code == 0:
        return 0
    reg = _REGISTER_GENERIC | _REGISTER_CLASS_BITS.get(code >> 12, 0)
    if code >> 8 in (0x81, 0x82):
        reg |= _REGISTER_COMMUNICATION
    return reg


LAYOUTS: dict[FrameKind, Layout] = {
    layout.kind: layout
    for layout in (
        Layout(
            FrameKind.SYNC,
            "SYNC",
            Sync,
            "sync_id",
            False,
            True,
            (Field("cycle", "I", "control cycle counter, wraps at 2^32"),),
            "Starts a control cycle; drives sample their encoder and answer with JOINT_STATE.",
        ),
        Layout(
            FrameKind.STATE,
            "JOINT_STATE",
            JointState,
            "state_base",
            True,
            False,
            (
                Field(
                    "counts",
                    "i",
                    "encoder position; rad = counts * 2 pi / counts_per_rev",
                    unit="rad",
                    scale_attr="rad_per_count",
                    signal="position",
                ),
                Field("cycle", "H", _CYCLE16),
                Field("state", "B", "drive state", choices=DriveState),
                Field(
                    "flags",
                    "B",
                    "set-point acknowledgement: bits 0-5 low 6 bits of the cycle of the "
                    "drive's previous SYNC, bits 6-7 what it did with the set-points since: "
                    "0 none, 1 applied, 2 applied limited, 3 refused",
                ),
            ),
            "Joint position sampled at SYNC, and what the drive did since its previous SYNC.",
        ),
        Layout(
            FrameKind.TORQUE,
            "TORQUE_CMD",
            TorqueCommand,
            "torque_base",
            True,
            True,
            (
                Field(
                    "raw",
                    "i",
                    "commanded joint torque",
                    unit="Nm",
                    scale_attr="torque_lsb",
                    signal="torque",
                ),
                Field("cycle", "H", _CYCLE16),
                Field("reserved", "H", "must be 0", reserved=True),
            ),
            "Torque set-point for one joint, valid until the drive's watchdog expires.",
        ),
        Layout(
            FrameKind.HEARTBEAT,
            "HEARTBEAT",
            Heartbeat,
            "heartbeat_base",
            True,
            False,
            (
                Field("state", "B", "drive state", choices=DriveState),
                Field(
                    "fault", "H", "latched fault, NONE unless FAULT or TIMEOUT", choices=FaultCode
                ),
                Field("counter", "B", "increments with every heartbeat, wraps at 256"),
            ),
            "Periodic liveness report, independent of SYNC.",
        ),
        Layout(
            FrameKind.EMCY,
            "EMCY",
            Emergency,
            "emcy_base",
            True,
            False,
            (
                Field("code", "H", "fault that occurred (NONE: fault cleared)", choices=FaultCode),
                Field(
                    "error_register",
                    "B",
                    "CiA 301 error register 0x1001 of the code: bit 0 generic, 1 current, "
                    "2 voltage, 3 temperature, 4 communication",
                    source="code",
                    derive=error_register,
                ),
                Field("state", "B", "drive state after the fault", choices=DriveState),
                Field("data", "i", "fault-specific diagnostic value"),
            ),
            "Sent once when a drive enters or leaves a fault; a CiA 301 EMCY (error code, "
            "error register, 5 manufacturer-specific bytes: state, data).",
        ),
        Layout(
            FrameKind.COMMAND,
            "DRIVE_COMMAND",
            DriveCommand,
            "command_id",
            False,
            True,
            (
                Field("command", "B", "requested transition", choices=Command),
                Field("node", "B", "target node, 0 = all drives", is_node=True),
            ),
            "State change request for one or all drives.",
        ),
        Layout(
            FrameKind.LIMIT,
            "DRIVE_LIMIT",
            TorqueLimit,
            "limit_base",
            True,
            True,
            (
                Field(
                    "raw",
                    "i",
                    "torque limit (> 0) for every later set-point; taken only while DISABLED",
                    unit="Nm",
                    scale_attr="torque_lsb",
                    signal="limit",
                ),
            ),
            "Torque limit for one drive (safety.tau_max), sent before ENABLE, as CiA 402's 0x6072.",
        ),
        Layout(
            FrameKind.LIMIT_ACK,
            "DRIVE_LIMIT_ACK",
            TorqueLimitAck,
            "limit_ack_base",
            True,
            False,
            (
                Field(
                    "raw",
                    "i",
                    "the torque limit in force (the drive's own bound if asked for more)",
                    unit="Nm",
                    scale_attr="torque_lsb",
                    signal="limit",
                ),
            ),
            "Answers DRIVE_LIMIT with the limit the drive now enforces.",
        ),
    )
}

_LAYOUT_OF_TYPE: dict[object, Layout] = {layout.message: layout for layout in LAYOUTS.values()}
_DRIVE_STATE_OF: dict[int, DriveState] = {int(s): s for s in DriveState}
_FAULT_VALUES = frozenset(int(c) for c in FaultCode)


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class WireConfig:
    """CAN ids and scaling of the protocol (TOML table ``[protocol]``).

    Joint ``i`` is served by drive ``node_ids[i]``. Ids are checked for collisions
    only among the configured nodes, so e.g. SYNC 0x020 and EMCY 0x020 + node coexist.

    The defaults let the protocol share a bus with CANopen devices (other node ids),
    read against CiA 301's predefined connection set. SYNC and DRIVE_COMMAND sit in
    0x001–0x07F, which CiA 301 restricts (no CANopen device may use it): only NMT
    outranks them. STATE 0x180 + node and TORQUE 0x200 + node are TPDO1 / RPDO1 of the
    node, EMCY 0x080 + node is a CiA 301 EMCY. HEARTBEAT 0x680 + node (0x681–0x6FF) lies
    between the SDO channels (0x581–0x5FF, 0x601–0x67F) and CANopen's heartbeats
    (0x701–0x77F), away from LSS (0x7E4/0x7E5): 0x681–0x6DF has no predefined meaning
    (only a PDO an integrator maps there could clash, as anywhere outside the restricted
    ids) and 0x6E0–0x6FF is restricted; like a heartbeat it ranks below the SDOs. An id
    that would put any frame on a fixed CANopen service (NMT, SYNC, TIME, SDO, heartbeat,
    LSS; :mod:`.cia301`) is refused.
    """

    sync_id: int = 0x010
    emcy_base: int = 0x080
    state_base: int = 0x180
    torque_base: int = 0x200
    heartbeat_base: int = 0x680
    command_id: int = 0x011
    # DRIVE_LIMIT and its answer: RPDO2 / TPDO2 of the node in CiA 301's predefined set
    limit_base: int = 0x300
    limit_ack_base: int = 0x280
    counts_per_rev: int = 1 << 20
    torque_lsb: float = 1e-4
    node_ids: tuple[int, ...] = (1, 2)

    @property
    def rad_per_count(self) -> float:
        """One position count in rad (the DBC's scale of JOINT_STATE's position)."""
        return 2 * math.pi / self.counts_per_rev

    def __post_init__(self) -> None:
        for layout in LAYOUTS.values():
            value = getattr(self, layout.id_attr)
            require(
                0 <= value <= MAX_STD_ID,
                f"{layout.id_attr} must be an 11-bit CAN id (0..0x7FF), got {value:#x}",
            )
        require(len(self.node_ids) > 0, "node_ids must name at least one node")
        require(
            all(1 <= n <= MAX_NODE for n in self.node_ids),
            f"node_ids must be in 1..{MAX_NODE}, got {list(self.node_ids)}",
        )
        require(
            len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique, got {list(self.node_ids)}",
        )
        require(self.counts_per_rev > 0, "counts_per_rev must be positive")
        require(
            math.isfinite(self.torque_lsb) and self.torque_lsb > 0,
            "torque_lsb must be a positive finite number",
        )
        frame_ids(self)


def _refuse_torque(torque_nm: float) -> NoReturn:
    raise ProtocolError(f"cannot send non-finite torque {torque_nm!r}")


def raw_toward_zero(torque_nm: float, lsb: float, limit: int) -> int:
    """The integer ``r``, ``|r| <= limit``, of largest magnitude with ``|r * lsb| <= |torque|``.

    Rounding to nearest would put up to half an LSB more than ``tau_max`` on the wire. The
    quotient is checked against the product the receiver computes, so an exact multiple
    of ``lsb`` survives a float division that lands just below it (0.3 / 0.1 = 2.99...),
    and one that lands just above is not rounded past the request. An infinite torque
    gives ``±limit``, NaN gives 0.
    """
    a = abs(torque_nm)
    x = a / lsb
    if x >= limit:
        r = limit
    elif x >= 0:
        r = int(x)
        if r * lsb > a:
            r -= 1
        elif (r + 1) * lsb <= a:
            r += 1
    else:  # NaN
        return 0
    return -r if torque_nm < 0 else r


def frame_ids(cfg: WireConfig) -> dict[tuple[FrameKind, int], int]:
    """Every (kind, node) the config uses -> its CAN id; node is 0 for SYNC and COMMAND."""
    ids: dict[tuple[FrameKind, int], int] = {}
    owner: dict[int, str] = {}
    for layout in LAYOUTS.values():
        for node in cfg.node_ids if layout.per_node else (0,):
            name = layout.frame_name(node)
            base = getattr(cfg, layout.id_attr)
            arb = base + node
            require(arb <= MAX_STD_ID, f"{name} would use CAN id {arb:#x}, beyond 11 bits")
            meaning = fixed_meaning(arb)
            require(
                meaning is None,
                f"{layout.id_attr} {base:#05x} puts {name} on {arb:#05x}, "
                f"which is CANopen {meaning}",
            )
            require(arb not in owner, f"{owner.get(arb)} and {name} both use CAN id {arb:#05x}")
            owner[arb] = name
            ids[(layout.kind, node)] = arb
    return ids


def frame_layouts(cfg: WireConfig, joints: Sequence[int] | None = None) -> list[FrameLayout]:
    """Every frame of :data:`LAYOUTS` for ``cfg``'s nodes (the drive of ``node_ids[i]``
    serves rig joint ``joints[i]``, 0-based; default: ``i``), by id: the DBC's source."""
    served = range(len(cfg.node_ids)) if joints is None else joints
    drive = {
        n: BusNode(f"DRIVE_{n}", f"drive of joint {j + 1}") for n, j in zip(cfg.node_ids, served)
    }
    out = []
    for (kind, node), arb in sorted(frame_ids(cfg).items(), key=lambda item: item[1]):
        layout = LAYOUTS[kind]
        if layout.from_host:
            to = (drive[node],) if layout.per_node else tuple(drive.values())
            senders, receivers = (HOST,), to
        else:
            senders, receivers = (drive[node],), (HOST,)
        signals, start = [], 0
        for f in layout.fields:
            if not f.reserved:
                signals.append(_signal(f, start, cfg))
            start += f.bits
        out.append(FrameLayout(layout.frame_name(node), arb, layout.packer.size, tuple(signals),
                               senders, receivers, comment=layout.doc))  # fmt: skip
    return out


def _signal(f: Field, start: int, cfg: WireConfig) -> SignalLayout:
    """A field's signal: in the config's scale, its range the raw type's (the enum's)."""
    scale = getattr(cfg, f.scale_attr) if f.scale_attr else 1
    lo, hi = f.lo, f.hi
    choices = None
    if f.choices is not None:
        choices = {int(m): m.name for m in f.choices}
        lo, hi = min(choices), max(choices)
    return SignalLayout(
        f.signal_name, start, f.bits, signed=f.signed, scale=scale, minimum=lo * scale,
        maximum=hi * scale, unit=f.unit, choices=choices, comment=f.doc,
    )  # fmt: skip


# --------------------------------------------------------------------------- codec


class Codec:
    """Encodes and decodes frames for one :class:`WireConfig`; all look-ups precomputed."""

    def __init__(self, cfg: WireConfig) -> None:
        self.cfg = cfg
        self._id_of = frame_ids(cfg)
        self._route = {arb: key for key, arb in self._id_of.items()}
        self._nodes = frozenset(cfg.node_ids)
        self._lsb = cfg.torque_lsb
        self._rad_per_count = 2 * math.pi / cfg.counts_per_rev
        self._counts_per_rad = cfg.counts_per_rev / (2 * math.pi)
        self._pack_sync = LAYOUTS[FrameKind.SYNC].packer.pack
        self._pack_torque = LAYOUTS[FrameKind.TORQUE].packer.pack
        self._pack_sync_into = LAYOUTS[FrameKind.SYNC].packer.pack_into
        self._pack_torque_into = LAYOUTS[FrameKind.TORQUE].packer.pack_into
        self._unpack_heartbeat = LAYOUTS[FrameKind.HEARTBEAT].packer.unpack
        self._unpack_state = LAYOUTS[FrameKind.STATE].packer.unpack
        self._pack_state = LAYOUTS[FrameKind.STATE].packer.pack
        self._unpack_torque = LAYOUTS[FrameKind.TORQUE].packer.unpack

    # ids

    def frame_id(self, kind: FrameKind, node: int = 0) -> int:
        """CAN id of ``kind`` for ``node`` (0 for SYNC and COMMAND)."""
        try:
            return self._id_of[(kind, node)]
        except KeyError:
            raise ProtocolError(
                f"{LAYOUTS[kind].name}: node {node} not configured (node_ids "
                f"{list(self.cfg.node_ids)})"
            ) from None

    def state_id(self, node: int) -> int:
        return self.frame_id(FrameKind.STATE, node)

    def torque_id(self, node: int) -> int:
        return self.frame_id(FrameKind.TORQUE, node)

    def heartbeat_id(self, node: int) -> int:
        return self.frame_id(FrameKind.HEARTBEAT, node)

    def emcy_id(self, node: int) -> int:
        return self.frame_id(FrameKind.EMCY, node)

    def node_of(self, arbitration_id: int) -> tuple[FrameKind, int]:
        """Route a received id to its frame kind and node (0 for SYNC and COMMAND)."""
        try:
            return self._route[arbitration_id]
        except KeyError:
            raise ProtocolError(self._unknown_id(arbitration_id)) from None

    def _unknown_id(self, arbitration_id: int) -> str:
        for layout in LAYOUTS.values():
            node = arbitration_id - getattr(self.cfg, layout.id_attr)
            if layout.per_node and 1 <= node <= MAX_NODE:
                return (
                    f"{layout.name} id {arbitration_id:#05x}: node {node} not configured "
                    f"(node_ids {list(self.cfg.node_ids)})"
                )
        return f"unknown CAN id {arbitration_id:#05x}"

    # scaling

    def torque_to_raw(self, torque_nm: float) -> int:
        """Toward zero, within ±(2³¹ − 1): the wire never carries more than was asked.

        The load-time check (:func:`hil.runconfig.check_torque_range`) makes sure that the
        field's range covers ``tau_max``, so the int32 bound is never what limits a torque.
        """
        if not math.isfinite(torque_nm):
            _refuse_torque(torque_nm)
        return raw_toward_zero(torque_nm, self._lsb, TORQUE_RAW_MAX)

    def raw_to_torque(self, raw: int) -> float:
        return raw * self._lsb

    def counts_to_rad(self, counts: int) -> float:
        return counts * self._rad_per_count

    def rad_to_counts(self, rad: float) -> int:
        """Nearest count, unbounded: :meth:`encode` rejects what int32 cannot hold."""
        if not math.isfinite(rad):
            raise ProtocolError(f"cannot encode non-finite position {rad!r}")
        return round(rad * self._counts_per_rad)

    # per-cycle fast paths

    def encode_sync(self, cycle: int) -> bytes:
        """SYNC payload for the host's cycle counter (wrapped to uint32)."""
        return self._pack_sync(cycle & 0xFFFFFFFF)

    def encode_torque(self, node: int, torque_nm: float, cycle: int) -> bytes:
        """TORQUE payload for ``node``, echoing the low 16 bits of ``cycle``."""
        if node not in self._nodes:
            raise ProtocolError(f"TORQUE_CMD: node {node} not configured")
        return self._pack_torque(self.torque_to_raw(torque_nm), cycle & 0xFFFF, 0)

    def pack_sync_into(self, buf: bytearray, cycle: int) -> None:
        """:meth:`encode_sync`'s payload written into the SYNC frame's own 4 bytes."""
        self._pack_sync_into(buf, 0, cycle & 0xFFFFFFFF)

    def pack_torque_into(self, buf: bytearray, torque_nm: float, cycle: int) -> None:
        """:meth:`encode_torque`'s payload written into a frame's own 8 bytes (the frames
        sent every cycle are preallocated; the node is the frame's)."""
        self.pack_torques_into((buf,), (torque_nm,), cycle)

    def pack_torques_into(
        self, bufs: Sequence[bytearray], torques: Sequence[float], cycle: int
    ) -> None:
        """:meth:`pack_torque_into` for a drive group's frames in one call, every torque
        checked before any frame is sent."""
        pack, c16, lsb, finite = self._pack_torque_into, cycle & 0xFFFF, self._lsb, math.isfinite
        for buf, torque_nm in zip(bufs, torques):
            if not finite(torque_nm):  # torque_to_raw's check, without its call per torque
                _refuse_torque(torque_nm)
            pack(buf, 0, raw_toward_zero(torque_nm, lsb, TORQUE_RAW_MAX), c16, 0)

    def decode_heartbeat_fast(self, arbitration_id: int, data: Buffer) -> tuple[DriveState, int]:
        """``(state, fault code)`` of a HEARTBEAT routed by :meth:`node_of`: each drive's
        heartbeats reach the loop every period of theirs, and the general :meth:`decode`
        costs several times this. A payload it cannot take goes to :meth:`decode`, which
        says what is wrong."""
        try:
            state, fault, _ = self._unpack_heartbeat(data)
            if fault in _FAULT_VALUES:
                return _DRIVE_STATE_OF[state], fault
        except (struct.error, KeyError):
            pass
        hb = self.decode(arbitration_id, data)
        assert isinstance(hb, Heartbeat)
        return hb.state, int(hb.fault)

    def decode_state_fast(self, data: Buffer) -> tuple[int, int, DriveState, int]:
        """``(counts, cycle, state, flags)`` of a STATE payload routed by :meth:`node_of`."""
        try:
            counts, cycle, state, flags = self._unpack_state(data)
            return counts, cycle, _DRIVE_STATE_OF[state], flags
        except (struct.error, KeyError):
            if len(data) != 8:
                raise ProtocolError(f"JOINT_STATE: expected 8 bytes, got {len(data)}") from None
            raise ProtocolError(f"JOINT_STATE: state {data[6]} is not a DriveState") from None

    def encode_state_fast(self, counts: int, cycle: int, state: DriveState, flags: int) -> bytes:
        """STATE payload (the drive's per-cycle frame); counts must fit int32."""
        try:
            return self._pack_state(counts, cycle & 0xFFFF, state, flags)
        except struct.error:
            raise ProtocolError(f"JOINT_STATE: counts {counts} do not fit int32") from None

    def decode_torque_fast(self, data: Buffer) -> tuple[int, int]:
        """``(raw, cycle)`` of a TORQUE payload routed by :meth:`node_of`."""
        try:
            raw, cycle, reserved = self._unpack_torque(data)
        except struct.error:
            raise ProtocolError(f"TORQUE_CMD: expected 8 bytes, got {len(data)}") from None
        if reserved:
            raise ProtocolError(f"TORQUE_CMD: reserved field is {reserved:#x}, must be 0")
        return raw, cycle

    # generic

    def encode(self, msg: Message) -> tuple[int, bytes]:
        """``(arbitration id, payload)``; :class:`ProtocolError` if a field does not fit."""
        layout = _LAYOUT_OF_TYPE.get(type(msg))
        if layout is None:
            raise TypeError(f"not a wire message: {msg!r}")
        arb = self.frame_id(layout.kind, getattr(msg, "node", 0) if layout.per_node else 0)
        values = []
        for f in layout.fields:
            if f.reserved:
                values.append(0)
                continue
            if f.derive is not None:
                values.append(f.derive(getattr(msg, f.source)))
                continue
            v = getattr(msg, f.name)
            if isinstance(v, bool) or not isinstance(v, int) or not f.lo <= v <= f.hi:
                raise ProtocolError(
                    f"{layout.name}: {f.name}={v!r} is not an integer in {f.lo}..{f.hi}"
                )
            self._check(layout, f, v)
            values.append(v)
        return arb, layout.packer.pack(*values)

    def decode(self, arbitration_id: int, data: Buffer) -> Message:
        """The message in a received frame; :class:`ProtocolError` says why it is invalid."""
        kind, node = self.node_of(arbitration_id)
        layout = LAYOUTS[kind]
        if len(data) != layout.packer.size:
            raise ProtocolError(
                f"{layout.name} id {arbitration_id:#05x}: expected {layout.packer.size} bytes, "
                f"got {len(data)}"
            )
        kwargs: dict[str, object] = {"node": node} if layout.per_node else {}
        wire: dict[str, int] = {}
        for f, v in zip(layout.fields, layout.packer.unpack(data)):
            wire[f.name] = v
            if f.reserved:
                if v:
                    raise ProtocolError(f"{layout.name}: reserved field is {v:#x}, must be 0")
                continue
            if f.derive is not None:
                want = f.derive(wire[f.source])
                if v != want:
                    raise ProtocolError(
                        f"{layout.name}: {f.name} is {v:#04x}, but {f.source} "
                        f"{wire[f.source]:#06x} implies {want:#04x}"
                    )
                continue
            kwargs[f.name] = self._check(layout, f, v)
        return layout.message(**kwargs)

    def _check(self, layout: Layout, f: Field, v: int) -> int:
        """Enum and node checks shared by encode and decode; returns the typed value."""
        if f.choices is not None:
            try:
                return f.choices(v)
            except ValueError:
                raise ProtocolError(
                    f"{layout.name}: {f.name} {v} is not a {f.choices.__name__}"
                ) from None
        if f.is_node and v and v not in self._nodes:
            raise ProtocolError(
                f"{layout.name}: node {v} not configured (node_ids {list(self.cfg.node_ids)})"
            )
        return v
