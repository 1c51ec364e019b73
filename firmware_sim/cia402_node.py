"""Simulated CiA 402 torque drives (cyclic synchronous torque) over one shared plant.

One CANopen node per joint. Each has a :class:`canopen.LocalNode` with the EDS's
object dictionary: canopen's SDO server, NMT slave and EMCY producer run as
they are, on a :class:`canopen.Network` subclass whose sends go to this node's
bus and whose periodic heartbeat is ticked here, not by a python-can thread.
The cyclic part (SYNC, RPDOs, TPDOs) is hand-rolled from the PDO objects in the
object dictionary -- every PDO the EDS declares, each compiled to one
``struct`` whenever the host rewrites it: LocalNode's own PDO objects are
neither fast nor wired to the mapping objects.

The drive keeps to CiA 301 v4.2 and CiA 402-2 (each rule names the object or service):

* SDO: values outside the EDS's LowLimit/HighLimit are refused; a PDO's
  COB-ID changes only while the PDO is invalid, never to a restricted CAN-ID;
  reserved transmission types are refused; a mapping changes only while its
  PDO is invalid and its sub-index 0 is 0, to mappable objects, and is
  checked again when sub-index 0 enables it; 0x1019 changes only while 0x1006
  is 0; a node id appears in 0x1016 once.
* PDO: a synchronous RPDO (transmission type 0-240) is actuated at the next
  SYNC, the last one received in the period winning; an event-driven one
  (0xFE/0xFF) at once. A longer RPDO is processed from its first bytes and
  reported (EMCY 0x8220), a shorter one only reported (0x8210). TPDOs go out
  on SYNC: type 0 when their data changed, n every n-th SYNC (from the SYNC
  start value when SYNCs carry a counter).
* SYNC: its length must match 0x1019 (no data while it is 0), else EMCY
  0x8240 and it is not processed.
* Monitoring: the RPDO event timer (0x14xx:05) is a deadline from the first
  RPDO received (EMCY 0x8250), the consumer heartbeat 0x1016 from the first
  heartbeat heard (EMCY 0x8130); a lost SYNC (no SYNC for the RPDO deadline) is
  EMCY 0x8100. Each error is reported once, and an EMCY 0x0000 follows when
  the last one is gone. While Operation Enabled, each of them, and leaving
  NMT Operational, is a CiA 402 "abort connection" event: the reaction of
  0x6007 (default: fault, torque off).
* NMT: PDOs are processed only in Operational; Stopped serves only NMT and
  heartbeat (no SDO, no EMCY, no SYNC).

Where CiA 301 leaves a behaviour to the device, this one says what it does:
only 11-bit CAN-IDs and 8/16/32/64-bit mapped objects; TPDOs only synchronous
(types 0-240; RTR-only and event-driven TPDOs are refused, not accepted and
never sent); SYNC only on 0x080, consumed not produced; the SYNC is monitored
with the RPDO deadline, not 1.5 x 0x1006 (a shared machine stalls longer than
that); an RPDO deadline of 0 falls back to the simulator's ``watchdog_s`` for
the RPDO that carries 0x6071 (a manufacturer-specific timeout); leaving NMT
Operational for Pre-operational aborts the connection as Stopped does.

Time: lockstep mode advances the plant by exactly one period per SYNC (the
first SYNC only samples), and every timer of the drive -- heartbeat producer
and consumer, RPDO deadline -- runs on that simulated time, so a deadline is a
fixed number of SYNCs whatever the machine's speed; a lockstep node that hears
nothing at all for ``silence_timeout_s`` of wall time still aborts the
connection. Real-time mode integrates wall time.

``rpdo_actuation="on_receipt"`` (``[sim] rpdo_actuation``) makes synchronous
RPDO data act on receipt instead, as no CiA 301 drive does: in lockstep that is
the host's zero-order hold at the sampling instant, which reproduces the
CAN-free closed loop exactly.
"""

from __future__ import annotations

import contextlib
import enum
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import can
import canopen
from canopen import LocalNode
from canopen.nmt import NMT_STATES
from canopen.objectdictionary import SIGNED_TYPES, ODVariable
from canopen.sdo import SdoAbortedError

from hil.protocols.cia402 import (
    CW_FAULT_RESET,
    EMCY_COMMUNICATION,
    EMCY_HEARTBEAT,
    EMCY_INTERNAL,
    EMCY_PDO_LENGTH,
    EMCY_PDO_LENGTH_EXCEEDED,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC_LENGTH,
    ERR_REG_COMMUNICATION,
    ERR_REG_GENERIC,
    HEARTBEAT_BASE,
    MODE_CST,
    NMT_OPERATIONAL,
    NMT_STOPPED,
    OD_ABORT_CONNECTION,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_CYCLE_PERIOD,
    OD_ERROR_CODE,
    OD_ERROR_REGISTER,
    OD_HEARTBEAT_TIME,
    OD_MAX_TORQUE,
    OD_MODE,
    OD_MODE_DISPLAY,
    OD_POSITION,
    OD_QUICK_STOP_OPTION,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_SYNC_COB_ID,
    OD_SYNC_OVERFLOW,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    PDO_FRAME_29BIT,
    PDO_NOT_VALID,
    SDO_DEVICE_STATE,
    SDO_INCOMPATIBLE,
    SDO_NO_OBJECT,
    SDO_NO_SUBINDEX,
    SDO_NOT_MAPPABLE,
    SDO_PDO_TOO_LONG,
    SDO_RX_BASE,
    SDO_VALUE_RANGE,
    SDO_VALUE_TOO_HIGH,
    SDO_VALUE_TOO_LOW,
    SW_FOLLOWS_COMMAND,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    SYNC_ID,
    TRANS_EVENT_MIN,
    TRANS_SYNC_MAX,
    Cia402Config,
    Cia402State,
    load_eds,
    restricted_can_id,
)

from .bus_node import BusNode, NodeTiming, TimeMode
from .node import NodeCounters
from .plant import Plant

if TYPE_CHECKING:
    from hil.plugins import DriveContext

S = Cia402State
_FAULTY = (S.FAULT, S.FAULT_REACTION_ACTIVE)
_NMT_CODE = {name: code for code, name in NMT_STATES.items()}
_NMT_RESET_NODE = 0x81
_RPDO_STD = ((OD_TARGET_TORQUE, 0, 16), (OD_CONTROLWORD, 0, 16))
_TPDO_STD = ((OD_POSITION, 0, 32), (OD_STATUSWORD, 0, 16))
_INT32 = (1 << 31) - 1
_EPS = 1e-9  # simulated time is a sum of periods: a deadline of k periods expires after k
_CODES = {8: "b", 16: "h", 32: "i", 64: "q"}
RpdoActuation = Literal["next_sync", "on_receipt"]
#: Objects the drive holds as attributes of its :class:`SimDrive`.
_HELD = {
    OD_MODE: "mode",
    OD_MODE_DISPLAY: "mode",
    OD_TARGET_TORQUE: "target",
    OD_ERROR_CODE: "error_code",
    OD_ERROR_REGISTER: "error_register",
    OD_CONTROLWORD: "cw",
    OD_MAX_TORQUE: "max_permille",
    OD_RATED_TORQUE: "rated_mnm",
}


class Cmd(enum.Enum):
    """What moves the state machine: controlword commands and the drive's own events."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"  # from Operation Enabled: disable operation
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"
    INIT_DONE = "initialisation done"
    FAULT = "fault"
    REACTION_DONE = "fault reaction done"
    QUICK_STOP_DONE = "quick stop done"


#: (state, command) -> next state, CiA 402 transitions 1-16; a pair not listed changes nothing.
TRANSITIONS: dict[tuple[Cia402State, Cmd], Cia402State] = {
    (S.NOT_READY_TO_SWITCH_ON, Cmd.INIT_DONE): S.SWITCH_ON_DISABLED,  # 1
    (S.SWITCH_ON_DISABLED, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, Cmd.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 3 + 4
    (S.SWITCHED_ON, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, Cmd.SWITCH_ON): S.SWITCHED_ON,  # 5
    (S.SWITCHED_ON, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, Cmd.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, Cmd.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, Cmd.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, Cmd.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, Cmd.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, Cmd.QUICK_STOP_DONE): S.SWITCH_ON_DISABLED,  # 12 (0x605A 0..3)
    (S.NOT_READY_TO_SWITCH_ON, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,  # 13
    (S.SWITCH_ON_DISABLED, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,
    (S.READY_TO_SWITCH_ON, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,
    (S.SWITCHED_ON, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,
    (S.OPERATION_ENABLED, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,
    (S.QUICK_STOP_ACTIVE, Cmd.FAULT): S.FAULT_REACTION_ACTIVE,
    (S.FAULT_REACTION_ACTIVE, Cmd.REACTION_DONE): S.FAULT,  # 14
    (S.FAULT, Cmd.FAULT_RESET): S.SWITCH_ON_DISABLED,  # 15
    (S.QUICK_STOP_ACTIVE, Cmd.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 16 (0x605A 5..8)
}


def decode_controlword(cw: int) -> Cmd:
    """The command in controlword bits 0-3 (bit 7, fault reset, is an edge: see the node)."""
    if not cw & 0x02:
        return Cmd.DISABLE_VOLTAGE
    if not cw & 0x04:
        return Cmd.QUICK_STOP
    if not cw & 0x01:
        return Cmd.SHUTDOWN
    return Cmd.ENABLE_OPERATION if cw & 0x08 else Cmd.SWITCH_ON


class _Heartbeat:
    """What canopen's NmtSlave takes for a periodic task; sent from the node's timers."""

    def __init__(self, can_id: int, data: Any, period_s: float, now: float) -> None:
        self.can_id = can_id
        self.data = bytes(data)
        self.period_s = period_s
        self.next_t = now + period_s  # on the node's time base (simulated time in lockstep)
        self.active = True

    def update(self, data: Any) -> None:
        self.data = bytes(data)

    def stop(self) -> None:
        self.active = False


class _SimNetwork(canopen.Network):
    """canopen's sends go to the simulator's bus; heartbeats are ticked by its timers."""

    def __init__(self, sim: Cia402SimNode) -> None:
        super().__init__()
        self._sim = sim

    def send_message(self, can_id: int, data: Any, remote: bool = False) -> None:
        self._sim._send(can_id, bytes(data))

    def send_periodic(  # type: ignore[override]
        self, can_id: int, data: Any, period: float, remote: bool = False
    ) -> _Heartbeat:
        return self._sim._periodic(can_id, data, period)


Keys = tuple[tuple[int, int, int], ...]


@dataclass(eq=False)
class Pdo:
    """One PDO of a drive, compiled from its communication (``comm``) and mapping objects."""

    comm: int  # 0x1400 + k (RPDO) or 0x1800 + k (TPDO)
    rx: bool
    valid: bool = False
    cob: int = 0
    trans: int = 1
    deadline_s: float = 0.0  # RPDO: deadline monitoring (0: none)
    start: int = 0  # TPDO: SYNC start value (0x18xx:06)
    keys: Keys = ()
    codec: struct.Struct = field(default_factory=lambda: struct.Struct("<"))
    std: bool = False  # the profile's own mapping: packed without a loop
    msg: can.Message | None = None  # TPDO: its preallocated frame
    signature: tuple[Any, ...] = ()
    pending: bytes | None = None  # synchronous RPDO: the latest received, for the next SYNC
    last_rx: float = 0.0
    armed: bool = False  # RPDO deadline monitoring runs from the first RPDO after set-up
    count: int = 0  # TPDO: SYNCs since the last transmission
    started: bool = True  # TPDO with a SYNC start value: False until that counter is seen
    last: bytes | None = None  # TPDO type 0: what went out last


@dataclass(eq=False)
class Consumer:
    """One consumer heartbeat entry (0x1016:n): node ``node`` at most ``time_s`` apart."""

    node: int
    time_s: float
    last: float = 0.0
    armed: bool = False  # from its first heartbeat on (CiA 301, heartbeat consumer, object 1016h)
    lost: bool = False


class SimDrive:
    """One joint's drive: its object dictionary node, its PDOs and its CiA 402 state."""

    def __init__(
        self, joint: int, node: int, od_node: LocalNode, rated_nm: float, watchdog_s: float
    ) -> None:
        self.joint = joint
        self.node = node
        self.od_node = od_node
        self.rated_mnm = round(rated_nm * 1000)
        self.lsb = self.rated_mnm / 1000.0 / 1000.0  # N m per unit of 0x6071
        self.max_permille = 1000
        self.state = S.NOT_READY_TO_SWITCH_ON
        self.cw = 0
        self.mode = 0
        self.target = 0  # 0x6071, acted on while Operation Enabled in CST
        self.torque = 0.0
        self.torque_limited = False
        self.error_code = 0
        self.error_register = 0
        self.errors: set[int] = set()  # communication errors reported and not yet gone
        self.abort_option = 1
        self.quick_stop_option = 2
        self.default_watchdog_s = watchdog_s
        self.nmt = 0
        self.operational = False
        self.stopped = False
        self.heartbeat_muted = False
        self.accepted = 0
        self.pdo_dirty = True
        od = od_node.object_dictionary
        self.rpdos = [Pdo(i, True) for i in range(0x1400, 0x1600) if i in od and i + 0x200 in od]
        self.tpdos = [Pdo(i, False) for i in range(0x1800, 0x1A00) if i in od and i + 0x200 in od]
        self.sync_dlc = 0  # 0x1019 = 0: a SYNC has no data; else one counter byte
        self.sync_timeout_s = watchdog_s
        self.sync_armed = False
        self.last_sync_t = 0.0
        self.consumers: list[Consumer] = []

    @property
    def watchdog_s(self) -> float:
        """The shortest deadline this drive monitors (for the node's poll period)."""
        return min(
            [p.deadline_s for p in self.rpdos if p.deadline_s]
            + [c.time_s for c in self.consumers]
            + [self.sync_timeout_s]
        )


class Cia402SimNode(BusNode):
    """Serves ``drives[i]`` (joint ``i``, CiA 402 node ``cfg.node_ids[i]``) over ``plant``."""

    def __init__(
        self,
        bus: can.BusABC,
        cfg: Cia402Config,
        eds: Path,
        plant: Plant,
        timing: NodeTiming,
        rated_torque_nm: Sequence[float],
        encoder_counts_per_rev: int = 0,
        rpdo_actuation: RpdoActuation = "next_sync",
    ) -> None:
        super().__init__(bus, plant, timing)
        if rpdo_actuation not in ("next_sync", "on_receipt"):
            raise ValueError(f"rpdo_actuation must be next_sync or on_receipt: {rpdo_actuation!r}")
        self.cfg = cfg
        self.on_receipt = rpdo_actuation == "on_receipt"
        self.counters = NodeCounters()
        self._count_step = 2 * math.pi / cfg.counts_per_rev
        self._enc_step = 2 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev else 0.0
        self._synced = False
        self._steps = 0  # lockstep: periods the SYNCs advanced
        self._cycle = -1
        self._heartbeats: dict[int, _Heartbeat] = {}
        self._tau = [0.0] * plant.n
        self.network = _SimNetwork(self)
        self.drives: list[SimDrive] = []
        hb_ms = struct.pack("<H", round(timing.heartbeat_period_s * 1000))
        for j, nid in enumerate(cfg.node_ids):
            od_node = LocalNode(nid, load_eds(eds, nid))
            d = SimDrive(j, nid, od_node, rated_torque_nm[j], timing.watchdog_s)
            od_node.data_store.setdefault(OD_HEARTBEAT_TIME, {})[0] = hb_ms
            od_node.add_read_callback(self._reader(d))
            od_node.add_write_callback(self._writer(d))
            self.network.add_node(od_node)
            self.drives.append(d)
        self._by_rpdo: dict[int, tuple[SimDrive, Pdo]] = {}
        self._by_heartbeat: dict[int, list[tuple[SimDrive, Consumer]]] = {}
        self._by_sdo = {SDO_RX_BASE + d.node: d for d in self.drives}
        #: Fault injection: ``(cycle, joint, counts) -> counts`` to alter, or None to drop.
        self.state_hook: Callable[[int, int, int], int | None] | None = None
        for d in self.drives:
            self._compile(d)

    # ---------------------------------------------------------------- time
    def advance_realtime(self) -> None:
        self.integrate_to(self.now())

    # ---------------------------------------------------------------- frames out
    def _send(self, arb: int, data: bytes) -> None:
        self._send_msg(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def _send_msg(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1

    def _periodic(self, can_id: int, data: Any, period_s: float) -> _Heartbeat:
        hb = _Heartbeat(can_id, data, period_s, self.now())
        self._heartbeats[can_id] = hb
        return hb

    def _send_heartbeat(self, d: SimDrive) -> None:
        hb = self._heartbeats.get(HEARTBEAT_BASE + d.node)
        if hb is not None and hb.active and not d.heartbeat_muted:
            self._send(hb.can_id, hb.data)

    def _emcy(self, d: SimDrive, code: int) -> None:
        """CiA 301, NMT states: no EMCY in Stopped."""
        if not d.stopped:
            d.od_node.emcy.send(code, d.error_register)

    def _comm_error(self, d: SimDrive, code: int) -> None:
        """Report a communication error once, until it is gone (error register bit 4)."""
        if code in d.errors:
            return
        d.errors.add(code)
        d.error_register |= ERR_REG_GENERIC | ERR_REG_COMMUNICATION
        self._emcy(d, code)

    def _comm_ok(self, d: SimDrive, *codes: int) -> None:
        """These errors are gone; the last one gone is an EMCY 0x0000 (CiA 301, EMCY)."""
        gone = d.errors.intersection(codes)
        if not gone:
            return
        d.errors -= gone
        if not d.errors and d.state not in _FAULTY:
            d.error_register = 0
            if not d.stopped:
                d.od_node.emcy.reset()

    # ---------------------------------------------------------------- object dictionary
    def _value(self, d: SimDrive, index: int) -> int | None:
        """What the drive itself holds for ``index`` (None: the object dictionary's store)."""
        if index == OD_STATUSWORD:
            return self._statusword(d)
        if index == OD_POSITION:
            return self._counts(d.joint)
        if index == OD_TORQUE_ACTUAL:
            return round(d.torque / d.lsb)
        attr = _HELD.get(index)
        return None if attr is None else int(getattr(d, attr))

    def _reader(self, d: SimDrive) -> Callable[..., int | None]:
        def read(index: int, subindex: int, od: ODVariable) -> int | None:
            return self._value(d, index)

        return read

    def _writer(self, d: SimDrive) -> Callable[..., None]:
        def write(index: int, subindex: int, od: ODVariable, data: bytes) -> None:
            value = od.decode_raw(data)
            if not isinstance(value, int):
                return
            # CiA 301 SDO abort codes: outside the EDS's LowLimit/HighLimit.
            if od.max is not None and value > od.max:
                raise SdoAbortedError(SDO_VALUE_TOO_HIGH)
            if od.min is not None and value < od.min:
                raise SdoAbortedError(SDO_VALUE_TOO_LOW)
            if 0x1400 <= index <= 0x1BFF:
                self._check_pdo_write(d, index, subindex, value)
                d.pdo_dirty = True
            elif index == OD_SYNC_OVERFLOW:
                # CiA 301 object 1019h: 0 or 2..240; changed only while 1006h is 0.
                if value == 1 or value > 240:
                    raise SdoAbortedError(SDO_VALUE_RANGE)
                od_dict = d.od_node.object_dictionary
                if OD_CYCLE_PERIOD in od_dict and self._raw(d, OD_CYCLE_PERIOD, 0):
                    raise SdoAbortedError(SDO_DEVICE_STATE)
                d.pdo_dirty = True
            elif index == OD_SYNC_COB_ID:
                if value != SYNC_ID:  # a SYNC consumer on 0x080 (object 1005h)
                    raise SdoAbortedError(SDO_VALUE_RANGE)
            elif index == OD_CONSUMER_HEARTBEAT and subindex >= 1:
                self._check_consumer(d, subindex, value)
                d.pdo_dirty = True
            elif index == OD_CONTROLWORD:
                self._controlword(d, value, self.now())
            elif index == OD_MODE:
                if value not in (0, MODE_CST):
                    raise SdoAbortedError(SDO_VALUE_RANGE)  # only CST is simulated
                d.mode = value
                self._torque_off_unless_cst(d)
            elif index == OD_MAX_TORQUE:
                d.max_permille = value
            elif index == OD_TARGET_TORQUE:
                d.target = value  # acted on at the next SYNC (cyclic synchronous mode)
            elif index == OD_ABORT_CONNECTION:
                d.abort_option = value
            elif index == OD_QUICK_STOP_OPTION:
                d.quick_stop_option = value

        return write

    def _var(self, d: SimDrive, index: int, sub: int) -> ODVariable:
        var = d.od_node.object_dictionary.get_variable(index, sub)
        if var is None:
            raise SdoAbortedError(SDO_NO_SUBINDEX)
        return var

    def _raw(self, d: SimDrive, index: int, sub: int) -> int:
        value = self._var(d, index, sub).decode_raw(d.od_node.get_data(index, sub))
        return value if isinstance(value, int) else 0

    def _check_consumer(self, d: SimDrive, sub: int, value: int) -> None:
        """CiA 301 object 1016h: a node id in two entries with non-zero times is refused."""
        node, ms = (value >> 16) & 0xFF, value & 0xFFFF
        if not node or not ms:
            return
        od = d.od_node.object_dictionary
        for k in range(1, self._raw(d, OD_CONSUMER_HEARTBEAT, 0) + 1):
            if k != sub and od.get_variable(OD_CONSUMER_HEARTBEAT, k) is not None:
                other = self._raw(d, OD_CONSUMER_HEARTBEAT, k)
                if (other >> 16) & 0xFF == node and other & 0xFFFF:
                    raise SdoAbortedError(SDO_INCOMPATIBLE)

    def _check_pdo_write(self, d: SimDrive, index: int, sub: int, value: int) -> None:
        if index & 0x0200:  # 0x16xx/0x17xx, 0x1Axx/0x1Bxx: a mapping
            self._check_mapping(d, index, sub, value)
            return
        rx = index < 0x1800
        cob = self._raw(d, index, 1)
        valid = not cob & PDO_NOT_VALID
        if sub == 1:
            # CiA 301 objects 14xxh/18xxh: bits 0-28 change only while the PDO is not valid (bit
            # 31 set); a valid PDO must not use a restricted CAN-ID. Only
            # 11-bit CAN-IDs are served (bit 29 and bits 11-28 clear).
            can_id = value & 0x7FF
            becomes_valid = not value & PDO_NOT_VALID
            if value & (PDO_FRAME_29BIT | 0x1FFFF800):
                raise SdoAbortedError(SDO_VALUE_RANGE)
            if becomes_valid and ((valid and can_id != cob & 0x7FF) or restricted_can_id(can_id)):
                raise SdoAbortedError(SDO_VALUE_RANGE)
        elif sub == 2:
            # Tables 71/72: 0xF1-0xFD reserved for RPDOs; for TPDOs 0xF1-0xFB reserved and
            # 0xFC-0xFF (RTR-only, event-driven) not offered by this drive.
            if value > TRANS_SYNC_MAX and (not rx or value < TRANS_EVENT_MIN):
                raise SdoAbortedError(SDO_VALUE_RANGE)
        elif not rx and sub in (3, 6) and (valid or (sub == 6 and value > 240)):
            # Object 18xxh: inhibit time and SYNC start value change only while not valid;
            # the start value is 0..240.
            raise SdoAbortedError(SDO_VALUE_RANGE)

    def _check_mapping(self, d: SimDrive, index: int, sub: int, value: int) -> None:
        """CiA 301 objects 16xxh/1Axxh, the mapping procedure: (1) make the PDO invalid, (2) set
        sub-index 0 to 0, (3) write the entries, (4) set sub-index 0, (5) make it valid."""
        comm = index - 0x200
        if not self._raw(d, comm, 1) & PDO_NOT_VALID:
            raise SdoAbortedError(SDO_INCOMPATIBLE)  # step 1 not done
        od = d.od_node.object_dictionary
        rx = index < 0x1A00
        if sub >= 1:
            if self._raw(d, index, 0):
                raise SdoAbortedError(SDO_DEVICE_STATE)  # step 2 not done: mapping enabled
            if value:
                self._mappable(od, value, rx)
            return
        entries = [k for k in range(1, 0x41) if od.get_variable(index, k) is not None]
        if value > len(entries):
            raise SdoAbortedError(SDO_VALUE_TOO_HIGH)
        total = 0
        for k in range(1, value + 1):
            entry = self._raw(d, index, k)
            if not entry:
                raise SdoAbortedError(SDO_NO_OBJECT)  # step 4 on an empty entry
            self._mappable(od, entry, rx)
            total += entry & 0xFF
        if total > 64:
            raise SdoAbortedError(SDO_PDO_TOO_LONG)

    @staticmethod
    def _mappable(od: Any, entry: int, rx: bool) -> None:
        """An existing object, PDO-mappable, of its own length, writable for an RPDO and
        readable for a TPDO (0x06020000, else 0x06040041)."""
        obj = od.get_variable(entry >> 16, (entry >> 8) & 0xFF)
        if obj is None:
            raise SdoAbortedError(SDO_NO_OBJECT)
        bits = entry & 0xFF
        if (
            not obj.pdo_mappable
            or len(obj) != bits
            or bits not in _CODES
            or not (obj.writable if rx else obj.readable)
        ):
            raise SdoAbortedError(SDO_NOT_MAPPABLE)

    def _entries(self, d: SimDrive, index: int) -> Keys:
        out = []
        for k in range(1, self._raw(d, index, 0) + 1):
            v = self._raw(d, index, k)
            out.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))
        return tuple(out)

    def _struct(self, d: SimDrive, keys: Keys) -> struct.Struct:
        od = d.od_node.object_dictionary
        codes = ""
        for index, sub, bits in keys:
            var = od.get_variable(index, sub)
            signed = var is not None and var.data_type in SIGNED_TYPES
            code = _CODES[bits]
            codes += code if signed else code.upper()
        return struct.Struct("<" + codes)

    def _compile(self, d: SimDrive) -> None:
        """Every PDO, 0x1019 and 0x1016 from the object dictionary, as the host left them.

        A PDO whose configuration changed starts afresh: its deadline is armed again by the
        next RPDO (CiA 301, 14xxh:05), a pending RPDO is dropped, a TPDO counts anew.
        """
        d.pdo_dirty = False
        od = d.od_node.object_dictionary
        d.sync_dlc = 1 if OD_SYNC_OVERFLOW in od and self._raw(d, OD_SYNC_OVERFLOW, 0) else 0
        for pdo in d.rpdos + d.tpdos:
            cob = self._raw(d, pdo.comm, 1)
            trans = self._raw(d, pdo.comm, 2)
            keys = self._entries(d, pdo.comm + 0x200)
            extra = 0
            if pdo.rx:
                if od.get_variable(pdo.comm, 5) is not None:
                    extra = self._raw(d, pdo.comm, 5)
            elif od.get_variable(pdo.comm, 6) is not None:
                extra = self._raw(d, pdo.comm, 6)
            sig = (cob, trans, keys, extra, d.sync_dlc)
            if sig == pdo.signature:
                continue
            pdo.signature = sig
            pdo.valid = not cob & PDO_NOT_VALID
            pdo.cob = cob & 0x7FF
            pdo.trans = trans
            pdo.keys = keys
            pdo.codec = self._struct(d, keys)
            pdo.pending, pdo.armed, pdo.count, pdo.last = None, False, 0, None
            if pdo.rx:
                pdo.std = keys == _RPDO_STD
                fallback = any(k[0] == OD_TARGET_TORQUE for k in keys)
                pdo.deadline_s = extra / 1000.0 or (d.default_watchdog_s if fallback else 0.0)
            else:
                pdo.std = keys == _TPDO_STD
                pdo.start = extra
                pdo.started = not (extra and d.sync_dlc)
                pdo.msg = can.Message(
                    arbitration_id=pdo.cob, is_extended_id=False, data=bytearray(pdo.codec.size)
                )
        deadlines = [p.deadline_s for p in d.rpdos if p.valid and p.deadline_s]
        d.sync_timeout_s = min(deadlines) if deadlines else d.default_watchdog_s
        old = {(c.node, c.time_s): c for c in d.consumers}
        d.consumers = []
        if OD_CONSUMER_HEARTBEAT in od:
            for k in range(1, self._raw(d, OD_CONSUMER_HEARTBEAT, 0) + 1):
                if od.get_variable(OD_CONSUMER_HEARTBEAT, k) is None:
                    continue
                v = self._raw(d, OD_CONSUMER_HEARTBEAT, k)
                node, ms = (v >> 16) & 0xFF, v & 0xFFFF
                if 1 <= node <= 127 and ms:
                    key = (node, ms / 1000.0)
                    d.consumers.append(old.get(key) or Consumer(*key))
        self._by_rpdo = {p.cob: (x, p) for x in self.drives for p in x.rpdos if p.valid}
        self._by_heartbeat = {}
        for x in self.drives:
            for c in x.consumers:
                self._by_heartbeat.setdefault(HEARTBEAT_BASE + c.node, []).append((x, c))

    # ---------------------------------------------------------------- state machine
    def _statusword(self, d: SimDrive) -> int:
        sw = d.state.statusword
        if d.state is not S.NOT_READY_TO_SWITCH_ON:
            sw |= SW_REMOTE
        if d.state is S.OPERATION_ENABLED and d.mode == MODE_CST:
            sw |= SW_FOLLOWS_COMMAND
        if d.torque_limited:
            sw |= SW_INTERNAL_LIMIT
        return sw

    def _apply(self) -> None:
        for i, d in enumerate(self.drives):
            self._tau[i] = d.torque
        self.plant.apply(self._tau)

    def _actuate(self, d: SimDrive) -> bool:
        """The torque of 0x6071 (limited to 0x6072) while Operation Enabled in CST, else 0;
        True if it changed (the caller then applies it to the plant)."""
        if d.state is S.OPERATION_ENABLED and d.mode == MODE_CST:
            m, t = d.max_permille, d.target
            d.torque_limited = t > m or t < -m
            torque = (m if t > m else (-m if t < -m else t)) * d.lsb
        else:
            torque = 0.0
            d.torque_limited = False
        if torque == d.torque:
            return False
        d.torque = torque
        return True

    def _torque_off_unless_cst(self, d: SimDrive) -> None:
        if d.torque and not (d.state is S.OPERATION_ENABLED and d.mode == MODE_CST):
            self._actuate(d)
            self._apply()

    def _event(self, d: SimDrive, cmd: Cmd, now: float) -> bool:
        nxt = TRANSITIONS.get((d.state, cmd))
        if nxt is None:
            return False
        if (
            cmd is Cmd.ENABLE_OPERATION
            and d.state is S.QUICK_STOP_ACTIVE
            and d.quick_stop_option < 5
        ):
            return False
        self._enter(d, nxt, now)
        return True

    def _enter(self, d: SimDrive, st: Cia402State, now: float) -> None:
        old = d.state
        d.state = st
        if st is not S.OPERATION_ENABLED:
            self._torque_off_unless_cst(d)  # torque off at once; a set-point acts at a SYNC
        if st is S.QUICK_STOP_ACTIVE and d.quick_stop_option < 5:
            self._event(d, Cmd.QUICK_STOP_DONE, now)  # a torque drive stops at once
        elif st is S.FAULT_REACTION_ACTIVE:
            self._event(d, Cmd.REACTION_DONE, now)  # torque is off: the reaction is over
        elif old is S.FAULT and st is S.SWITCH_ON_DISABLED:
            d.error_code = d.error_register = 0
            d.errors.clear()
            if not d.stopped:
                d.od_node.emcy.reset()  # EMCY 0x0000: error reset

    def _controlword(self, d: SimDrive, cw: int, now: float) -> None:
        prev = d.cw
        d.cw = cw
        if cw & CW_FAULT_RESET:
            if not prev & CW_FAULT_RESET:
                self._event(d, Cmd.FAULT_RESET, now)
            return
        self._event(d, decode_controlword(cw), now)

    def _fault(self, d: SimDrive, code: int, now: float, emcy: bool = True) -> None:
        if d.state in _FAULTY:
            return
        d.error_code = code
        d.error_register |= ERR_REG_GENERIC | (ERR_REG_COMMUNICATION if code >> 12 == 8 else 0)
        if emcy:
            self._emcy(d, code)
        self._event(d, Cmd.FAULT, now)

    def inject_fault(self, joint: int, code: int = EMCY_INTERNAL) -> None:
        """A drive-internal fault, as a real drive reports it (for tests)."""
        self._fault(self.drives[joint], code, self.now())

    def mute_heartbeat(self, joint: int, muted: bool = True) -> None:
        """Stop (or resume) one drive's heartbeat, everything else unchanged (for tests)."""
        self.drives[joint].heartbeat_muted = muted

    def _abort_connection(self, d: SimDrive, code: int, now: float) -> None:
        """CiA 402-2 0x6007, while Operation Enabled: 1 fault, 2 disable voltage, 3 quick
        stop, 0 nothing (the error itself has been reported)."""
        if d.state is not S.OPERATION_ENABLED:
            return
        opt = d.abort_option
        if opt == 1:
            self._fault(d, code, now, emcy=False)
        elif opt in (2, 3):
            self._event(d, Cmd.DISABLE_VOLTAGE if opt == 2 else Cmd.QUICK_STOP, now)

    def _lost(self, d: SimDrive, code: int, now: float) -> None:
        self._comm_error(d, code)
        self._abort_connection(d, code, now)

    def _check_timeouts(self, now: float) -> None:
        for d in self.drives:
            if d.operational:
                for pdo in d.rpdos:
                    if pdo.armed and now - pdo.last_rx > pdo.deadline_s + _EPS:
                        pdo.armed = False  # the next RPDO arms it again
                        self._lost(d, EMCY_RPDO_TIMEOUT, now)
                if d.sync_armed and now - d.last_sync_t > d.sync_timeout_s + _EPS:
                    d.sync_armed = False
                    self._lost(d, EMCY_COMMUNICATION, now)
            for c in d.consumers:
                if c.armed and now - c.last > c.time_s + _EPS:
                    c.armed, c.lost = False, True
                    self._lost(d, EMCY_HEARTBEAT, now)

    # ---------------------------------------------------------------- frames in
    def boot(self) -> None:
        now = self.now()
        for d in self.drives:
            self._boot(d, now)

    def _boot(self, d: SimDrive, now: float) -> None:
        self._send(HEARTBEAT_BASE + d.node, b"\x00")  # boot-up
        d.od_node.nmt.send_command(0x80)  # -> pre-operational, starts the heartbeat (0x1017)
        d.nmt = _NMT_CODE.get(d.od_node.nmt.state, 0)
        d.operational = d.stopped = False
        if d.state is S.NOT_READY_TO_SWITCH_ON:
            self._event(d, Cmd.INIT_DONE, now)

    def _counts(self, joint: int) -> int:
        q = self.plant.q[joint]
        if self._enc_step:
            q = round(q / self._enc_step) * self._enc_step
        c = round(q / self._count_step)
        return _INT32 if c > _INT32 else (-_INT32 - 1 if c < -_INT32 - 1 else c)

    def _on_sync(self, data: bytearray) -> None:
        """CiA 301 SYNC: sample and send the synchronous TPDOs, actuate the synchronous
        RPDOs of the period just ended."""
        n = len(data)
        takers = []
        for d in self.drives:
            if d.stopped:
                continue  # CiA 301 NMT states: no SYNC in Stopped
            if n == d.sync_dlc:
                takers.append(d)
            else:
                self._comm_error(d, EMCY_SYNC_LENGTH)
        if not takers:
            if not all(d.stopped for d in self.drives):
                self.counters.bad_frames += 1
            return
        self.counters.syncs += 1
        if self.mode is TimeMode.LOCKSTEP:
            if self._synced:
                self.plant.advance(self.period_s)
                self._steps += 1
                self._sim_time = self._steps * self.period_s
            self._synced = True
        else:
            self.advance_realtime()
        now = self.now()
        self._cycle += 1
        cycle = self._cycle
        counter = data[0] if n else -1
        self._check_timeouts(now)
        changed = False
        for d in takers:
            if d.errors:
                self._comm_ok(d, EMCY_SYNC_LENGTH, EMCY_COMMUNICATION)
            d.last_sync_t = now
            d.sync_armed = d.operational
            if d.pdo_dirty:
                self._compile(d)
            if not d.operational:
                continue
            for pdo in d.rpdos:
                if pdo.pending is not None:
                    raw, pdo.pending = pdo.pending, None
                    self._process(d, pdo, raw, now)
            changed = self._actuate(d) or changed
        if changed:
            self._apply()
        hook = self.state_hook
        for d in takers:
            if not d.operational:
                continue
            counts: int | None = self._counts(d.joint)
            if hook is not None:
                counts = hook(cycle, d.joint, self._counts(d.joint))
            for pdo in d.tpdos:
                if pdo.valid and self._tpdo_due(pdo, counter):
                    self._send_tpdo(d, pdo, counts)

    @staticmethod
    def _tpdo_due(pdo: Pdo, counter: int) -> bool:
        if not pdo.started:
            if counter != pdo.start:
                return False
            pdo.started = True  # 18xxh:06: the first transmission at the start value
            pdo.count = 0
            return True
        if pdo.trans == 0:
            return True  # acyclic: sent below if its data changed
        pdo.count += 1
        if pdo.count < pdo.trans:
            return False
        pdo.count = 0
        return True

    def _send_tpdo(self, d: SimDrive, pdo: Pdo, counts: int | None) -> None:
        msg = pdo.msg
        assert msg is not None
        if pdo.std:
            if counts is None:
                return
            pdo.codec.pack_into(msg.data, 0, counts, self._statusword(d))
        else:
            values = []
            for index, sub, _ in pdo.keys:
                if index == OD_POSITION:
                    if counts is None:
                        return
                    values.append(counts)
                else:
                    v = self._value(d, index)
                    values.append(self._raw(d, index, sub) if v is None else v)
            pdo.codec.pack_into(msg.data, 0, *values)
        if pdo.trans == 0:
            data = bytes(msg.data)
            if data == pdo.last:
                return
            pdo.last = data
        self._send_msg(msg)

    def _on_rpdo(self, d: SimDrive, pdo: Pdo, data: bytearray) -> None:
        if not d.operational:
            self.counters.rejected_setpoints += 1  # CiA 301 NMT states: PDOs only in Operational
            return
        size = pdo.codec.size
        n = len(data)
        if n < size:  # CiA 301 PDO: not processed
            self._comm_error(d, EMCY_PDO_LENGTH)
            self.counters.bad_frames += 1
            return
        if n > size:  # CiA 301 PDO: the mapped bytes are processed
            self._comm_error(d, EMCY_PDO_LENGTH_EXCEEDED)
            data = data[:size]
        elif d.errors:  # a PDO as mapped: the length errors are gone
            self._comm_ok(d, EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED)
        now = self.now()
        pdo.last_rx = now
        pdo.armed = pdo.deadline_s > 0
        if d.errors:
            self._comm_ok(d, EMCY_RPDO_TIMEOUT)
        if pdo.trans <= TRANS_SYNC_MAX and not self.on_receipt:
            pdo.pending = bytes(data)  # actuated at the next SYNC, the last one wins
            return
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        self._process(d, pdo, bytes(data), now)
        if self._actuate(d):
            self._apply()

    def _process(self, d: SimDrive, pdo: Pdo, raw: bytes, now: float) -> None:
        """An RPDO's data into the object dictionary: controlword first, then the target."""
        if pdo.std:
            target, cw = pdo.codec.unpack(raw)
        else:
            target = cw = None
            for (index, sub, _), v in zip(pdo.keys, pdo.codec.unpack(raw)):
                if index == OD_TARGET_TORQUE:
                    target = v
                elif index == OD_CONTROLWORD:
                    cw = v
                else:  # a value the object refuses is not taken
                    with contextlib.suppress(SdoAbortedError):
                        d.od_node.set_data(index, sub, self._var(d, index, sub).encode_raw(v))
        if cw is not None and cw != d.cw:
            self._controlword(d, cw, now)
        if target is not None:
            d.target = target
            if d.state is S.OPERATION_ENABLED and d.mode == MODE_CST:
                d.accepted += 1

    def _on_heartbeat(self, arb: int, data: bytearray) -> bool:
        """A heartbeat some drive consumes (0x1016); False if none does."""
        watchers = self._by_heartbeat.get(arb)
        if watchers is None:
            return False
        if len(data) != 1:
            self.counters.bad_frames += 1
            return True
        now = self.now()
        for d, c in watchers:
            c.last, c.armed = now, True
            if c.lost:
                c.lost = False
                if not any(x.lost for x in d.consumers):
                    self._comm_ok(d, EMCY_HEARTBEAT)
        return True

    def _on_nmt(self, data: bytearray) -> None:
        if len(data) != 2:
            self.counters.bad_frames += 1
            return
        self.network.notify(0, data, time.time())
        now = self.now()
        for d in self.drives:
            state = _NMT_CODE.get(d.od_node.nmt.state, 0)
            if state == d.nmt:
                continue
            was_operational = d.operational
            if state == 0:  # reset node / communication: back to the EDS defaults
                store = d.od_node.data_store
                for index in list(store):
                    if data[0] == _NMT_RESET_NODE or index < 0x2000:
                        del store[index]
                if data[0] == _NMT_RESET_NODE:
                    self._fault_free_reset(d, now)
                d.errors.clear()
                d.pdo_dirty = True
                self._compile(d)
                self._boot(d, now)
                continue
            d.nmt = state
            d.operational = state == NMT_OPERATIONAL
            d.stopped = state == NMT_STOPPED
            if was_operational and not d.operational:
                d.sync_armed = False
                for pdo in d.rpdos:
                    pdo.armed, pdo.pending = False, None
                if d.state is S.OPERATION_ENABLED:  # CiA 402 0x6007: the connection ends
                    self._lost(d, EMCY_COMMUNICATION, now)
            self._send_heartbeat(d)  # report the new state at once

    def _fault_free_reset(self, d: SimDrive, now: float) -> None:
        self._enter(d, S.NOT_READY_TO_SWITCH_ON, now)
        d.error_code = d.error_register = 0
        d.mode = 0
        d.cw = 0
        d.target = 0
        d.max_permille = 1000
        d.abort_option, d.quick_stop_option = 1, 2

    def from_host(self, msg: can.Message) -> bool:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        arb = msg.arbitration_id
        return arb in (SYNC_ID, 0) or arb in self._by_rpdo or arb in self._by_sdo  # NMT: 0

    def handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        arb = msg.arbitration_id
        if arb == SYNC_ID:
            self._on_sync(msg.data)
            return
        hit = self._by_rpdo.get(arb)
        if hit is not None:
            self._on_rpdo(hit[0], hit[1], msg.data)
            return
        if arb == 0:
            self._on_nmt(msg.data)
            return
        d = self._by_sdo.get(arb)
        if d is not None:
            if d.stopped:
                return  # CiA 301 NMT states: no SDO in Stopped
            if len(msg.data) != 8:
                self.counters.bad_frames += 1
                return
            self.network.notify(arb, msg.data, msg.timestamp)
            if d.pdo_dirty:
                self._compile(d)
            return
        if self._on_heartbeat(arb, msg.data):
            return
        self.counters.foreign_frames += 1  # other drives' frames, or ids nobody serves

    # ---------------------------------------------------------------- main loop
    def timers(self, wall: float, received: bool) -> None:
        lockstep = self.mode is TimeMode.LOCKSTEP
        if self.host_silent(wall, received):
            for d in self.drives:  # the lockstep stand-in for the RPDO deadline, on wall time
                if d.state is S.OPERATION_ENABLED:
                    self._lost(d, EMCY_RPDO_TIMEOUT, self.now())
        now = self.now()
        if not lockstep:
            self._check_timeouts(now)
        for d in self.drives:
            hb = self._heartbeats.get(HEARTBEAT_BASE + d.node)
            if hb is None or not hb.active or now < hb.next_t - _EPS:
                continue
            if not d.heartbeat_muted:
                self._send(hb.can_id, hb.data)
            hb.next_t += hb.period_s
            if hb.next_t <= now:  # a stall: no burst of heartbeats to catch up
                hb.next_t = now + hb.period_s

    def poll_s(self) -> float:
        return min(0.05, min(d.watchdog_s for d in self.drives) / 4)


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> Cia402SimNode:
    """The simulated CiA 402 drives of one drive group (rated torque: config, else T_i)."""
    c, cfg = ctx.section, ctx.cfg
    return Cia402SimNode.from_sim(
        ctx,
        bus,
        plant,
        lockstep,
        c,
        c.eds_path(cfg.path.parent),
        rated_torque_nm=c.rated_torque_nm or ctx.torque_bounds,
        encoder_counts_per_rev=cfg.robot.plant.encoder_counts_per_rev,
        rpdo_actuation=cfg.sim.rpdo_actuation,
    )
