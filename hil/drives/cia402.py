"""CANopen CiA 402 drives in cyclic synchronous torque mode (CST, mode 10) as a drive profile.

Two paths, by design:

* Start-up, enable, disable and reset are SDO and NMT through the ``canopen``
  library: one :class:`canopen.RemoteNode` per joint with the EDS's object
  dictionary, on a :class:`canopen.Network` attached to the loop's python-can
  bus. A :class:`can.Notifier` feeds that network only while such an exchange
  runs (:meth:`Cia402IO._session`), because canopen's SDO client waits for a
  reader thread.
* The cycle does not touch canopen: the loop's own thread sends SYNC (0x080,
  no counter byte) and RPDO1 (target torque 0x6071 int16 per mille of rated
  torque + controlword 0x6040) from preallocated frames, and decodes TPDO1
  (position actual value 0x6064 int32 + statusword 0x6041), EMCY and heartbeat
  from the raw frames it receives itself. canopen's PDO callbacks would run in
  the notifier's thread and decode through its variable objects: measured
  5.2 us per TPDO (notify + two ``.raw``) against 0.4 us for this profile's
  whole dispatch of one, so they are not used for the hot path.

A TPDO carries no cycle number: a position answers the SYNC it follows. Frames
still queued when the next cycle begins are drained first and counted stale. A
second, different TPDO1 after one SYNC from a drive that answered the SYNC before
on time is another node sending as it (SPOOFED_FEEDBACK); a SYNC, RPDO1 or SDO
request this host did not send, or an RTR on one of its ids, is another master
(FOREIGN_MASTER); the simulated drives fault on two different RPDO1s for one SYNC.
The host is the heartbeat consumer (canopen has none): a drive whose heartbeat
is older than ``heartbeat_timeout_s`` is a DRIVE_TIMEOUT fault; a drive that
leaves NMT OPERATIONAL or Operation Enabled, reports FAULT in its statusword
or sends an EMCY is a DRIVE_FAULT with its error code.

A drive actuates a synchronous RPDO at the next SYNC (CiA 301 v4.2, PDO), the
last one received in the period winning. So each period carries exactly one
RPDO1 per drive, sent by :meth:`Cia402IO.send_torques`: a quick stop on a fault
only changes the controlword that RPDO1 carries, and a command that must act
outside the loop's cycle (the final disable) goes out with a SYNC after it. The
heartbeat consumer runs on the loop's clock: wall time in real time, the cycles'
simulated time in lockstep, where the drives' heartbeats are on simulated time
too (a timeout is a fixed number of cycles; wall-clock liveness in lockstep is
``run.lockstep_rx_timeout_s``).
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import canopen
from canopen.nmt import NMT_STATES

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import HOST, BusNode, FrameLayout, SignalLayout
from ..errors import ConfigError, StartupError
from ..plugins import DriveContext, DriveProfile, LoopTiming
from ..protocols.cia402 import (
    _FAULTY,
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    DEVICE_PROFILE_402,
    EMCY_BASE,
    EMCY_HEARTBEAT,
    EMCY_NO_ERROR,
    GENERIC_STATE,
    HEARTBEAT_BASE,
    MODE_CST,
    NMT_BOOTUP,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    NMT_STOPPED,
    OD_ABORT_CONNECTION,
    OD_CONTROLWORD,
    OD_CYCLE_PERIOD,
    OD_DEVICE_TYPE,
    OD_ERROR_CODE,
    OD_HEARTBEAT_TIME,
    OD_MAX_TORQUE,
    OD_MODE,
    OD_MODE_DISPLAY,
    OD_POSITION,
    OD_QUICK_STOP_OPTION,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_SUPPORTED_MODES,
    OD_TARGET_TORQUE,
    PDO_NOT_VALID,
    RPDO1_BASE,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SUPPORTS_CST,
    SYNC_ID,
    TARGET_TORQUE_MAX,
    TPDO1_BASE,
    Cia402Config,
    Cia402State,
    decode_statusword,
    emcy_text,
    load_eds,
)
from ..protocols.default import raw_toward_zero
from ..protocols.state import DriveState
from .base import DriveFault, JointIO, check_position_range, check_torque_range

# canopen logs an SDO timeout's abort as an error; with no logging configured Python would
# print it next to our one-line StartupError. Configured logging still gets it.
logging.getLogger("canopen").addHandler(logging.NullHandler())

#: Towards Operation Enabled: the controlword that leaves each state (None: wait).
_ENABLE_STEP = {
    Cia402State.NOT_READY_TO_SWITCH_ON: None,
    Cia402State.SWITCH_ON_DISABLED: CW_SHUTDOWN,
    Cia402State.READY_TO_SWITCH_ON: CW_SWITCH_ON,
    Cia402State.SWITCHED_ON: CW_ENABLE_OPERATION,
    Cia402State.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
}


# ---------------------------------------------------------------------------- the profile

_TPDO, _EMCY, _HEARTBEAT, _SDO, _HOST = range(5)
_SDO_ERRORS: tuple[type[BaseException], ...] = (
    canopen.SdoCommunicationError,
    canopen.SdoAbortedError,
    can.CanError,
    OSError,
)


class Cia402IO(JointIO):
    """Joint ``i`` is the CiA 402 drive ``cfg.node_ids[i]``; see the module docstring."""

    def __init__(
        self,
        bus: can.BusABC,
        cfg: Cia402Config,
        eds: Path,
        tau_max: Sequence[float],
        period_s: float,
        joints: Sequence[int] | None = None,
        lockstep: bool = False,
    ) -> None:
        super().__init__(bus, len(cfg.node_ids), joints)
        if len(tau_max) != self.n:
            raise ConfigError(f"cia402: {self.n} drives but {len(tau_max)} tau_max entries")
        self.cfg = cfg
        self.nodes = list(cfg.node_ids)
        self.tau_max = [float(t) for t in tau_max]
        self.period_s = period_s
        self.lockstep = lockstep
        self._t_cycle = 0.0  # lockstep: the simulated time of the current cycle
        self.network = canopen.Network()
        self.network.bus = bus
        self.remote: list[canopen.RemoteNode] = []
        for nid in self.nodes:
            node = canopen.RemoteNode(nid, load_eds(eds, nid))
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            self.network.add_node(node)
            self.remote.append(node)
        self._route: dict[int, tuple[int, int]] = {SYNC_ID: (_HOST, -1), 0: (_HOST, -1)}
        #: The frames only a host sends that a drive would act on: their names and lengths.
        self._host_frames: dict[int, tuple[str, tuple[int, ...]]] = {SYNC_ID: ("SYNC", (0, 1))}
        self._names = {SYNC_ID: "SYNC", 0: "NMT"}
        for j, nid in enumerate(self.nodes):
            self._route[TPDO1_BASE + nid] = (_TPDO, j)
            self._route[EMCY_BASE + nid] = (_EMCY, j)
            self._route[HEARTBEAT_BASE + nid] = (_HEARTBEAT, j)
            self._route[SDO_TX_BASE + nid] = (_SDO, j)
            self._route[RPDO1_BASE + nid] = (_HOST, j)
            self._route[SDO_RX_BASE + nid] = (_HOST, j)
            # A longer RPDO1 is obeyed too (CiA 301: the mapped bytes are processed)
            self._host_frames[RPDO1_BASE + nid] = (f"RPDO1 of node {nid}", (4, 5, 6, 7, 8))
            self._host_frames[SDO_RX_BASE + nid] = (f"SDO request to node {nid}", (8,))
            for base, what in (
                (TPDO1_BASE, "TPDO1"),
                (EMCY_BASE, "EMCY"),
                (HEARTBEAT_BASE, "heartbeat"),
                (SDO_TX_BASE, "SDO answer"),
            ):
                self._names[base + nid] = f"{what} of node {nid}"
            self._names.update({arb: name for arb, (name, _) in self._host_frames.items()})
        n = self.n
        self._rad_per_count = 2.0 * math.pi / cfg.counts_per_rev
        self._lsb = [math.inf] * n  # N m per 0x6071 unit, from 0x6076 at start-up (inf: 0)
        self._max_raw = [0] * n  # 0x6072, per mille of rated torque, <= tau_max
        self._cw = [CW_DISABLE_VOLTAGE] * n  # the controlword every RPDO carries
        self._sw = [-1] * n
        self._tpdo_counts = [0] * n  # the TPDO1 taken since the latest SYNC
        self._tpdo_sw = [0] * n
        self._prev_fresh = [False] * n  # the joint answered the SYNC before on time
        self.state402: list[Cia402State | None] = [None] * n
        self.nmt_state = [-1] * n
        self._hb_last = [0.0] * n
        self._hb_lost = [False] * n
        self._hb_checked = 0.0
        self._emcy_code = [0] * n
        self._expect_enabled = False
        self._running = False  # start-up done: faults now count
        self._in_cycle = False
        self._cycle_open = False  # SYNC sent, the period's RPDO1s still to come
        self._rpdo_sent = False  # an RPDO1 went out since the last SYNC
        self._own_sync = False  # the last SYNC was sent outside the loop's cycle
        self._n_fresh = 0
        self._notifier: can.Notifier | None = None
        self._sync = can.Message(arbitration_id=SYNC_ID, is_extended_id=False, data=b"")
        self._rpdo = [
            can.Message(arbitration_id=RPDO1_BASE + nid, is_extended_id=False, data=bytearray(4))
            for nid in self.nodes
        ]
        self._pack_rpdo = struct.Struct("<hH").pack_into
        self._unpack_tpdo = struct.Struct("<iH").unpack_from
        self.counters.extra.update(duplicate_tpdo=0, emcy=0, heartbeats=0)

    def _who(self, j: int) -> str:
        return f"{self.label(j)} (node {self.nodes[j]})"

    def _now(self) -> float:
        """The heartbeat consumer's clock: simulated time in lockstep, else wall time."""
        return self._t_cycle if self.lockstep else time.monotonic()

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        route = self._route.get(msg.arbitration_id)
        if route is None or msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame:  # CiA 301 advises against RTR; we use none
            self.foreign_master(msg, self._names[msg.arbitration_id])
            return
        kind, j = route
        data = msg.data
        if kind == _TPDO:
            if len(data) != 6:
                self.counters.bad_frames += 1
                self.event("warning", "bad_frame", f"TPDO1 of {self._who(j)}: {len(data)} bytes")
                return
            counts, sw = self._unpack_tpdo(data)
            if (
                self.fresh[j]
                and self._prev_fresh[j]
                and (counts != self._tpdo_counts[j] or sw != self._tpdo_sw[j])
            ):
                self.spoofed(
                    j,
                    f"{self._who(j)}: two different TPDO1 frames after one SYNC (position "
                    f"{self._tpdo_counts[j]}, then {counts} counts)",
                )
                return
            if sw != self._sw[j]:
                self._on_statusword(j, sw)
            if not self._in_cycle:
                if not self._own_sync:  # not an answer to a SYNC sent outside the cycle
                    self.counters.stale_frames += 1
                return
            if self.fresh[j]:
                self.counters.extra["duplicate_tpdo"] += 1
                return
            self.fresh[j] = True
            self._n_fresh += 1
            self._tpdo_counts[j] = counts
            self._tpdo_sw[j] = sw
            self.q[j] = counts * self._rad_per_count
        elif kind == _HEARTBEAT:
            self._on_heartbeat(j, data)
        elif kind == _EMCY:
            self._on_emcy(j, data)
        elif kind == _SDO:
            if self._notifier is None:  # nobody asked: another master's SDO client?
                self.counters.foreign_frames += 1
        elif len(data) in self._host_frames.get(msg.arbitration_id, ("", ()))[1]:
            self.foreign_master(msg, self._names[msg.arbitration_id])
        else:  # NMT (also the default protocol's DRIVE_COMMAND id), or a malformed one
            self.counters.foreign_frames += 1
            self.event(
                "warning",
                "foreign_master",
                f"frame {msg.arbitration_id:#05x} that only a host sends: "
                "is another master on the bus?",
            )

    def _note_statusword(self, j: int, sw: int) -> Cia402State | None:
        self._sw[j] = sw
        st = decode_statusword(sw)
        self.state402[j] = st
        self.drive_state[j] = DriveState.FAULT if st is None else GENERIC_STATE[st]
        self.heard[j] = True
        return st

    def _on_statusword(self, j: int, sw: int) -> None:
        st = self._note_statusword(j, sw)
        if not self._running:
            return
        if st is None or st in _FAULTY:
            code = self._emcy_code[j]
            name = st.name if st is not None else "no CiA 402 state"
            self._fail(
                j,
                code,
                f"drive of {self._who(j)} is in {name} (statusword {sw:#06x}), "
                f"error code {emcy_text(code)}",
            )
        elif self._expect_enabled and st is not Cia402State.OPERATION_ENABLED:
            self._fail(
                j,
                0,
                f"drive of {self._who(j)} left OPERATION_ENABLED: now {st.name} "
                f"(statusword {sw:#06x})",
            )

    def _on_heartbeat(self, j: int, data: bytearray) -> None:
        if len(data) != 1:
            self.counters.bad_frames += 1
            return
        self.counters.extra["heartbeats"] += 1
        self._hb_last[j] = self._now()
        self.heard[j] = True
        state = data[0] & 0x7F
        prev = self.nmt_state[j]
        self.nmt_state[j] = state
        if self._running and state != NMT_OPERATIONAL and state != prev:
            what = (
                "rebooted (boot-up message)"
                if state == NMT_BOOTUP
                else f"left NMT OPERATIONAL (now {NMT_STATES.get(state, state)})"
            )
            self._fail(j, 0, f"drive of {self._who(j)} {what}")

    def _on_emcy(self, j: int, data: bytearray) -> None:
        if len(data) < 2:
            self.counters.bad_frames += 1
            return
        self.counters.extra["emcy"] += 1
        code = data[0] | data[1] << 8
        reg = data[2] if len(data) > 2 else 0
        if code == EMCY_NO_ERROR:
            self.event("info", "drive_fault_cleared", f"{self._who(j)}: EMCY error reset")
            return
        self._emcy_code[j] = code
        st = self.state402[j]
        text = f"drive of {self._who(j)} EMCY {emcy_text(code)}, error register {reg:#04x}" + (
            f", state {st.name}" if st is not None else ""
        )
        self.event("error", "drive_emcy", text)
        self._fail(j, code, text)

    def _fail(self, j: int, code: int, text: str, state: DriveState = DriveState.FAULT) -> None:
        """Latch the first drive fault (an EMCY's code may complete a statusword's fault)."""
        f = self.drive_fault
        if f is None or (f.joint == j and f.code == 0 and code and state is f.state):
            self.drive_fault = DriveFault(j, self.nodes[j], state, code, text)
        if f is not None:
            return
        self._expect_enabled = False
        if self.cfg.quick_stop_on_fault and self._running:
            others = [k for k in range(self.n) if k != j and self._cw[k] == CW_ENABLE_OPERATION]
            if others:
                self.quick_stop(others)
                self.event(
                    "warning",
                    "quick_stop",
                    f"quick stop sent to {', '.join(self._who(k) for k in others)}",
                )

    def receive(self, timeout_s: float) -> bool:
        if self._notifier is not None:  # a session's reader thread dispatches for us
            time.sleep(min(timeout_s, 0.001))
            return False
        return super().receive(timeout_s)

    # ---------------------------------------------------------------- cycle
    def begin_cycle(self, cycle: int) -> None:
        self._in_cycle = False
        recv = self.bus.recv
        msg = recv(0.0)
        while msg is not None:  # what is still queued answers an older SYNC
            self.on_frame(msg)
            msg = recv(0.0)
        self._own_sync = False
        fresh = self.fresh
        for i in range(self.n):
            self._prev_fresh[i] = fresh[i]
            fresh[i] = False
        self._n_fresh = 0
        if self.lockstep:
            self._t_cycle = cycle * self.period_s
        if self._running:
            now = self._now()
            limit = self.cfg.heartbeat_timeout_s + 1e-9  # simulated time is a sum of periods
            # Judge heartbeats only while we have been looking: after a stall of our own
            # (scheduler, GC) the drives get one cycle for what they sent meanwhile.
            if self.lockstep or now - self._hb_checked < 0.5 * limit:
                for j in range(self.n):
                    if now - self._hb_last[j] > limit and not self._hb_lost[j]:
                        self._heartbeat_lost(j, now - self._hb_last[j])
            self._hb_checked = now
        self._in_cycle = True
        self.send(self._sync)
        self._cycle_open = True
        self._rpdo_sent = False

    def _heartbeat_lost(self, j: int, age: float) -> None:
        self._hb_lost[j] = True
        text = (
            f"no heartbeat from the drive of {self._who(j)} for {age:.2f} s "
            f"(consumer timeout {self.cfg.heartbeat_timeout_s:g} s)"
        )
        self.event("error", "heartbeat_lost", text)
        self._fail(j, EMCY_HEARTBEAT, text, DriveState.TIMEOUT)

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        pack, cw, lsb, mx = self._pack_rpdo, self._cw, self._lsb, self._max_raw
        for j in range(self.n):
            # Toward zero, within 0x6072: never more than asked (NaN, which the safety
            # layer never sends, and an unknown scale, lsb inf, give 0).
            msg = self._rpdo[j]
            pack(msg.data, 0, raw_toward_zero(tau[j], lsb[j], mx[j]), cw[j])
            self.send(msg)
        self._rpdo_sent = True

    def torque_lsb(self) -> list[float]:
        """N m per unit of 0x6071 for each joint (rated torque / 1000), known after start-up."""
        return list(self._lsb)

    def quick_stop(self, joints: Sequence[int] | None = None) -> None:
        """Controlword Quick Stop (torque zero on the drive's own ramp) in the RPDO1 that the
        loop sends next: the period's only one, actuated at the next SYNC."""
        for j in range(self.n) if joints is None else joints:
            self._cw[j] = CW_QUICK_STOP

    def _sync_now(self) -> None:
        """A SYNC outside the loop's cycle: the drives actuate what RPDO1s they hold. Their
        TPDO1s answer this SYNC, not the cycle's: no reading of theirs is compared with
        the cycle's (every clean run once ended in SPOOFED_FEEDBACK warnings at DISABLE)."""
        self._in_cycle = self._cycle_open = self._rpdo_sent = False
        self._own_sync = True
        for j in range(self.n):
            self.fresh[j] = self._prev_fresh[j] = False
        self._n_fresh = 0
        self.send(self._sync)

    def _flush(self) -> None:
        """Before SDO commands: an RPDO1 still pending in the drives would overwrite them at
        the next SYNC (CiA 301 PDO), so a SYNC actuates it first."""
        if self._rpdo_sent:
            self._sync_now()

    # ---------------------------------------------------------------- SDO sessions
    @contextmanager
    def _session(self) -> Iterator[None]:
        """canopen's SDO client needs a reader thread: run one for the duration."""
        if self._notifier is not None:
            yield
            return

        def listener(msg: can.Message) -> None:
            try:
                self.on_frame(msg)
            except Exception as exc:  # never kill the reader thread
                self.event("warning", "dispatch_error", f"{type(exc).__name__}: {exc}")

        notifier = can.Notifier(self.bus, [*self.network.listeners, listener], timeout=0.005)
        self._notifier = notifier
        self.network.notifier = notifier
        try:
            yield
        finally:
            notifier.stop(timeout=1.0)
            self.network.notifier = None
            self._notifier = None

    def _sdo(self, j: int, what: str, fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except canopen.SdoCommunicationError as exc:
            raise StartupError(
                f"drive of {self._who(j)} is not answering: no SDO answer within "
                f"{self.cfg.sdo_timeout_s:g} s {what} ({exc}); NMT state "
                f"{self._nmt_text(j)}: is it powered, on this bus, with this node id?"
            ) from None
        except canopen.SdoAbortedError as exc:
            raise StartupError(f"drive of {self._who(j)} refused {what}: {exc}") from None
        except (can.CanError, OSError) as exc:
            raise StartupError(f"CAN error {what} on {self._who(j)}: {exc}") from None

    def _read(self, j: int, index: int, sub: int | None = None) -> int:
        node = self.remote[j]
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        where = f"{index:#06x}" + ("" if sub is None else f":{sub:02x}")
        return int(self._sdo(j, f"reading {where} ({var.od.name})", lambda: var.raw))

    def _write(self, j: int, index: int, value: int, sub: int | None = None) -> None:
        node = self.remote[j]
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        where = f"{index:#06x}" + ("" if sub is None else f":{sub:02x}")

        def do() -> None:
            var.raw = value

        self._sdo(j, f"writing {value} to {where} ({var.od.name})", do)

    def _nmt_text(self, j: int) -> str:
        s = self.nmt_state[j]
        return "unknown (no heartbeat)" if s < 0 else str(NMT_STATES.get(s, s))

    def _read_state(self, j: int) -> tuple[int, Cia402State | None]:
        sw = self._read(j, OD_STATUSWORD)
        return sw, self._note_statusword(j, sw)

    def _error_code(self, j: int) -> int:
        if OD_ERROR_CODE in self.remote[j].object_dictionary:
            try:
                return self._read(j, OD_ERROR_CODE)
            except StartupError:
                pass
        return self._emcy_code[j]

    def _wait_state(
        self, j: int, ok: Callable[[Cia402State | None], bool], timeout_s: float
    ) -> tuple[int, Cia402State | None]:
        end = time.monotonic() + timeout_s
        while True:
            sw, st = self._read_state(j)
            if ok(st) or time.monotonic() > end:
                return sw, st
            time.sleep(0.001)

    # ---------------------------------------------------------------- start-up
    def startup(self, timeout_s: float, enable: bool) -> None:
        self._running = False
        with self._session():
            self._wait_alive(timeout_s)
            for j in range(self.n):
                self._configure(j)
            for j in range(self.n):
                self.remote[j].nmt.send_command(NMT_START)
            if not self.wait_until(
                lambda: all(s == NMT_OPERATIONAL for s in self.nmt_state), timeout_s
            ):
                bad = [
                    f"{self._who(j)}: {self._nmt_text(j)}"
                    for j in range(self.n)
                    if self.nmt_state[j] != NMT_OPERATIONAL
                ]
                raise StartupError(
                    f"drives did not report NMT OPERATIONAL within {timeout_s:g} s: "
                    + "; ".join(bad)
                )
            for j in range(self.n):
                self.q[j] = self._read(j, OD_POSITION) * self._rad_per_count
            if self.drive_fault is not None:
                raise StartupError(f"drive fault during start-up: {self.drive_fault.text}")
            if enable:
                self.enable(timeout_s)
        self._hb_last = [self._now()] * self.n
        self._running = True

    def _wait_alive(self, timeout_s: float) -> None:
        """Every drive heard (heartbeat or boot-up) or answering an SDO, within ``timeout_s``.

        A drive powered on after the host starts is heard when it boots; one that produces
        no heartbeat is probed by SDO every heartbeat timeout until it answers.
        """
        end = time.monotonic() + timeout_s
        wait = max(self.cfg.heartbeat_timeout_s, 0.05)
        answered = [False] * self.n
        while True:
            self.wait_until(lambda: all(self.heard), min(wait, max(end - time.monotonic(), 0.0)))
            why = ""
            for j in range(self.n):
                if self.heard[j] or answered[j]:
                    continue
                try:
                    self.remote[j].sdo[OD_DEVICE_TYPE].raw  # noqa: B018 - a probe
                    answered[j] = True
                except _SDO_ERRORS as exc:
                    why = why or (
                        f"drive of {self._who(j)} is not answering: no heartbeat within "
                        f"{timeout_s:g} s and no SDO answer within {self.cfg.sdo_timeout_s:g} s "
                        f"({exc}); is it powered, on this bus, with node id {self.nodes[j]} and "
                        "the bus's bitrate?"
                    )
            if not why:
                return
            if time.monotonic() >= end:
                raise StartupError(why)

    def _configure(self, j: int) -> None:
        """Pre-operational, refuse a drive that is not ready, then set it up for CST by SDO."""
        node = self.remote[j]
        od = node.object_dictionary
        who = self._who(j)
        node.nmt.send_command(NMT_PRE_OPERATIONAL)
        sw, st = self._wait_state(
            j, lambda s: s is not Cia402State.NOT_READY_TO_SWITCH_ON, self.cfg.state_timeout_s
        )
        if st is None or st in _FAULTY:
            name = st.name if st is not None else "no CiA 402 state"
            raise StartupError(
                f"drive of {who} is in {name} at start-up (statusword {sw:#06x}, error code "
                f"{emcy_text(self._error_code(j))}): remove the cause, then clear it with "
                "'hil reset'"
            )
        if st in (Cia402State.OPERATION_ENABLED, Cia402State.QUICK_STOP_ACTIVE):
            raise StartupError(
                f"drive of {who} is already {st.name} at start-up (statusword {sw:#06x}): "
                "is another master driving it? Disable it (or power-cycle) first"
            )
        if st is Cia402State.NOT_READY_TO_SWITCH_ON:
            raise StartupError(
                f"drive of {who} stays NOT_READY_TO_SWITCH_ON (statusword {sw:#06x})"
            )
        dev = self._read(j, OD_DEVICE_TYPE)
        if dev & 0xFFFF != DEVICE_PROFILE_402:
            raise StartupError(
                f"node {self.nodes[j]} is not a CiA 402 drive (device type {dev:#010x})"
            )
        if OD_SUPPORTED_MODES in od and not self._read(j, OD_SUPPORTED_MODES) & SUPPORTS_CST:
            raise StartupError(
                f"drive of {who} does not support cyclic synchronous torque (0x6502)"
            )
        rated_mnm = self._read(j, OD_RATED_TORQUE)
        if rated_mnm <= 0:
            raise StartupError(f"drive of {who} reports rated torque 0x6076 = 0: not commissioned?")
        rated = rated_mnm / 1000.0
        if self.cfg.rated_torque_nm:
            exp = self.cfg.rated_torque_nm[j]
            if abs(rated - exp) > self.cfg.rated_torque_tolerance * exp:
                raise StartupError(
                    f"drive of {who} reports rated torque 0x6076 = {rated:g} N m, the config "
                    f"expects {exp:g} N m: wrong drive on this node id, or changed motor data?"
                )
        lsb = rated / 1000.0
        max_raw = math.floor(self.tau_max[j] / lsb + 1e-9)
        if not 1 <= max_raw <= TARGET_TORQUE_MAX:
            raise StartupError(
                f"tau_max {self.tau_max[j]:g} N m of {who} is {max_raw} per mille of its rated "
                f"torque {rated:g} N m: outside what 0x6071/0x6072 can carry (1..32767)"
            )
        self._write(j, OD_MAX_TORQUE, max_raw)  # the drive limits too
        self._write(j, OD_TARGET_TORQUE, 0)
        self._write(j, OD_MODE, MODE_CST)
        if OD_MODE_DISPLAY in od:
            end = time.monotonic() + self.cfg.state_timeout_s
            while (mode := self._read(j, OD_MODE_DISPLAY)) != MODE_CST:
                if time.monotonic() > end:
                    raise StartupError(
                        f"drive of {who} did not switch to cyclic synchronous torque: "
                        f"0x6061 = {mode}"
                    )
                time.sleep(0.001)
        for index, value in (
            (OD_ABORT_CONNECTION, self.cfg.abort_connection_option),
            (OD_QUICK_STOP_OPTION, self.cfg.quick_stop_option),
            (OD_CYCLE_PERIOD, round(self.period_s * 1e6)),
            (OD_HEARTBEAT_TIME, self.cfg.heartbeat_period_ms),
        ):
            if index in od:
                self._write(j, index, value)
        self._sdo(j, "mapping the PDOs", lambda: self._map_pdos(j))
        self._lsb[j] = lsb
        self._max_raw[j] = max_raw

    def _map_pdos(self, j: int) -> None:
        """TPDO1 = position + statusword, RPDO1 = target torque + controlword, both on SYNC."""
        node = self.remote[j]
        nid = self.nodes[j]
        t = node.tpdo[1]
        t.clear()
        t.add_variable(OD_POSITION)
        t.add_variable(OD_STATUSWORD)
        t.cob_id, t.trans_type, t.enabled = TPDO1_BASE + nid, 1, True
        t.save()
        r = node.rpdo[1]
        r.clear()
        r.add_variable(OD_TARGET_TORQUE)
        r.add_variable(OD_CONTROLWORD)
        r.cob_id, r.trans_type, r.enabled = RPDO1_BASE + nid, 1, True
        if 5 in r.com_record:  # deadline monitoring: the drive's communication timeout
            r.event_timer = self.cfg.drive_timeout_ms
        r.save()
        for maps in (node.tpdo.map, node.rpdo.map):
            for k, m in (maps or {}).items():
                if k == 1:
                    continue
                cob = m.com_record[1].raw
                if not cob & PDO_NOT_VALID:
                    m.com_record[1].raw = cob | PDO_NOT_VALID

    # ---------------------------------------------------------------- state changes
    def enable(self, timeout_s: float) -> None:
        self._expect_enabled = False
        self._flush()
        with self._session():
            for j in range(self.n):
                self._enable_one(j, timeout_s)
        for j in range(self.n):
            self._cw[j] = CW_ENABLE_OPERATION
        self._expect_enabled = True

    def _enable_one(self, j: int, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        written: Cia402State | None = None
        self._write(j, OD_TARGET_TORQUE, 0)  # CST acts on 0x6071 at the SYNC after enabling
        while True:
            sw, st = self._read_state(j)
            if st is Cia402State.OPERATION_ENABLED:
                return
            if st is None or st in _FAULTY:
                name = st.name if st is not None else "no CiA 402 state"
                raise StartupError(
                    f"drive of {self._who(j)} cannot be enabled: it is in {name} "
                    f"(statusword {sw:#06x}, error code {emcy_text(self._error_code(j))}); "
                    "'hil reset' clears a fault"
                )
            if time.monotonic() > end:
                raise StartupError(
                    f"drive of {self._who(j)} did not reach OPERATION_ENABLED within "
                    f"{timeout_s:g} s: still {st.name} (statusword {sw:#06x})"
                )
            cw = _ENABLE_STEP.get(st)
            if cw is not None and st is not written:
                self._write(j, OD_CONTROLWORD, cw)
                written = st
            else:
                time.sleep(0.001)

    def disable(self, timeout_s: float) -> None:
        """Disable voltage (torque off, Switch On Disabled) by RPDO1 with a SYNC after it.

        Inside a cycle whose RPDO1s are still to come (no timeout: a dry run's fault, where
        none goes out) only their controlword changes. Otherwise the period's RPDO1s (the
        loop's zero torques before it disables) get their SYNC, then a period of its own for
        the disabling RPDO1, ended by a SYNC at which the drives actuate it; with a timeout (the
        loop's shutdown) the statusword confirms it by SDO (an SDO write for a drive that
        missed the frames), then the drives go to NMT Pre-operational: the cyclic exchange
        is over, so their RPDO and SYNC deadlines stop (CiA 301 NMT states).
        """
        self._expect_enabled = False
        try:
            for j in range(self.n):
                self._cw[j] = CW_DISABLE_VOLTAGE
            if self._cycle_open and not self._rpdo_sent and timeout_s <= 0:
                return
            self._flush()  # the period's RPDO1s went out: they get their SYNC first
            for j in range(self.n):
                msg = self._rpdo[j]
                self._pack_rpdo(msg.data, 0, 0, CW_DISABLE_VOLTAGE)
                self.send(msg)
            self._sync_now()
            if timeout_s <= 0:
                return
            self._running = False  # what follows is the end of the run, not a fault
            with self._session():
                for j in range(self.n):
                    _, st = self._read_state(j)
                    if st is Cia402State.OPERATION_ENABLED:
                        self._write(j, OD_CONTROLWORD, CW_DISABLE_VOLTAGE)
                        self._wait_state(
                            j, lambda s: s is not Cia402State.OPERATION_ENABLED, timeout_s
                        )
                for node in self.remote:
                    node.nmt.send_command(NMT_PRE_OPERATIONAL)
        except Exception as exc:  # best effort on a dead bus: the drives' timeouts take over
            self.event("warning", "disable_failed", f"disabling the drives: {exc}")

    def reset(self, timeout_s: float) -> None:
        self._expect_enabled = False
        self._flush()
        with self._session():
            for j in range(self.n):
                sw, st = self._read_state(j)
                if st is None or st in _FAULTY:
                    self._write(j, OD_CONTROLWORD, CW_DISABLE_VOLTAGE)
                    self._write(j, OD_CONTROLWORD, CW_FAULT_RESET)  # the rising edge of bit 7
                    sw, st = self._wait_state(j, lambda s: s not in _FAULTY, timeout_s)
                    if st is None or st in _FAULTY:
                        raise StartupError(
                            f"drive of {self._who(j)} is still in FAULT after a fault reset "
                            f"(statusword {sw:#06x}, error code "
                            f"{emcy_text(self._error_code(j))}): the cause persists"
                        )
                    self._write(j, OD_CONTROLWORD, CW_DISABLE_VOLTAGE)
                elif st is Cia402State.QUICK_STOP_ACTIVE:
                    self._write(j, OD_CONTROLWORD, CW_DISABLE_VOLTAGE)
                if self._running and self.nmt_state[j] != NMT_OPERATIONAL:
                    self._configure(j)  # it rebooted or was stopped: set it up again
                    self.remote[j].nmt.send_command(NMT_START)
                self._read_state(j)
            if self._running and not self.wait_until(
                lambda: all(s == NMT_OPERATIONAL for s in self.nmt_state), timeout_s
            ):
                raise StartupError(
                    "drives did not report NMT OPERATIONAL after the reset: "
                    + ", ".join(f"{self._who(j)}: {self._nmt_text(j)}" for j in range(self.n))
                )
        for j in range(self.n):
            self._cw[j] = CW_DISABLE_VOLTAGE
            self._emcy_code[j] = 0
            self._hb_lost[j] = False
            self._hb_last[j] = self._now()
        self.clear_fault()

    def close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        super().close()


def make_io(ctx: DriveContext, bus: can.BusABC) -> Cia402IO:
    """One CiA 402 drive per joint of the group, EDS by the ``[cia402]`` table."""
    c, cfg = ctx.section, ctx.cfg
    return Cia402IO(
        bus,
        c,
        c.eds_path(cfg.path.parent),
        ctx.tau_max,
        cfg.run.period_s,
        joints=ctx.joints,
        lockstep=cfg.run.lockstep,
    )


def check(ctx: DriveContext) -> None:
    """0x6064's int32 reaches the soft limits; the EDS loads and types its objects as CiA
    301/402 do; 0x6071 in per mille of the rated torque must
    reach ``tau_max`` (when it is known from the config; otherwise the drives tell at
    start-up, checked there)."""
    check_position_range(ctx, ctx.section.counts_per_rev, "cia402.counts_per_rev")
    load_eds(ctx.section.eds_path(ctx.cfg.path.parent), ctx.section.node_ids[0])
    rated = ctx.section.rated_torque_nm
    if rated:
        names = [
            f"cia402.rated_torque_nm[{i}] = {r:g} N m (0x6071 in per mille of it)"
            for i, r in enumerate(rated)
        ]
        lsb = [r / 1000.0 for r in rated]
        check_torque_range(ctx.cfg.path, ctx.tau_max, lsb, names, TARGET_TORQUE_MAX)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle: SYNC (no counter), TPDO1 and RPDO1 per drive, heartbeats at 0x1017."""
    n = len(ctx.joints)
    hb = ctx.cfg.run.period_s / (ctx.section.heartbeat_period_ms / 1000.0)
    return [
        FrameSpec(0, what="SYNC"),
        FrameSpec(6, n, what="TPDO1 (0x6064, 0x6041)"),
        FrameSpec(4, n, what="RPDO1 (0x6071, 0x6040)"),
        FrameSpec(1, n * hb, what="heartbeat"),
    ]


def timing(ctx: DriveContext) -> LoopTiming:
    """A synchronous RPDO acts at the next SYNC (CiA 301 v4.2): one period; the twin's
    ``sim.rpdo_actuation = "on_receipt"`` (a non-standard drive) none."""
    if getattr(ctx.cfg.sim, "rpdo_actuation", "next_sync") == "on_receipt":
        return LoopTiming(0, 0, "RPDO applied on receipt (sim.rpdo_actuation)")
    return LoopTiming(1, 0, "synchronous RPDO: the torque acts from the next SYNC")


def torque_limit(ctx: DriveContext) -> tuple[float | None, ...]:
    """0x6072 as start-up writes it: ``tau_max`` in whole per mille of the rated torque
    (``cia402.rated_torque_nm``; None where only the drive's 0x6076 will tell)."""
    rated = ctx.section.rated_torque_nm
    if not rated:
        return (None,) * len(ctx.joints)
    return tuple(
        math.floor(t / (r / 1000.0) + 1e-9) * r / 1000.0 for t, r in zip(ctx.tau_max, rated)
    )


#: CiA 301's predefined connection set (v4.2): each node's ids (base + node id), and the
#: role of those this host uses (TPDO1 the position, RPDO1 the torque).
PREDEFINED = (
    (0x080, "EMCY", "emcy"), (0x180, "TPDO1", "state"), (0x200, "RPDO1", "torque"),
    (0x280, "TPDO2", ""), (0x300, "RPDO2", ""), (0x380, "TPDO3", ""), (0x400, "RPDO3", ""),
    (0x480, "TPDO4", ""), (0x500, "RPDO4", ""),
    (0x580, "SDO server to client", "config"), (0x600, "SDO client to server", "config"),
    (0x700, "NMT error control (heartbeat)", "heartbeat"),
)  # fmt: skip


def can_ids(ctx: DriveContext) -> list[CanId]:
    """NMT and SYNC (one meaning for any CANopen group), and each node's whole predefined
    connection set: a CANopen device may use any of its ids, whether this host maps them
    or not."""
    out = [
        CanId(0x000, "CANopen NMT", service="CiA 301 NMT", role="command"),
        CanId(SYNC_ID, "CANopen SYNC", service="CiA 301 SYNC", role="sync"),
    ]
    for n in ctx.section.node_ids:
        out += [
            CanId(base + n, f"CiA 402 node {n}'s {what}", role=role)
            for base, what, role in PREDEFINED
        ]
    return out


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """NMT, SYNC and each node's frames as this host maps and uses them: TPDO1 (0x6064
    position in rad by ``counts_per_rev``, 0x6041), RPDO1 (0x6071 in N m by
    ``rated_torque_nm``, per mille where the config leaves it to the drive, 0x6040),
    EMCY, heartbeat, and the default SDO channels (expedited: a segmented transfer's
    bytes 1-7 are data)."""
    c = ctx.section
    nodes = [BusNode(f"CIA402_{n}", f"CiA 402 drive {n}, joint {j + 1}")
             for n, j in zip(c.node_ids, ctx.joints)]  # fmt: skip
    out = [
        FrameLayout("NMT", 0x000, 2, (
            SignalLayout("command", 0, 8, choices=_NMT_COMMANDS),
            SignalLayout("node", 8, 8, comment="0: every node"),
        ), (HOST,), tuple(nodes)),
        FrameLayout("CANOPEN_SYNC", SYNC_ID, 0, (), (HOST,), tuple(nodes),
                    comment="no counter byte: each drive samples 0x6064 and applies RPDO1"),
    ]  # fmt: skip
    rated = c.rated_torque_nm or (None,) * len(c.node_ids)
    for n, node, r in zip(c.node_ids, nodes, rated):
        torque = SignalLayout(
            "target_torque", 0, 16, signed=True, scale=1 if r is None else r / 1000.0,
            unit="permille" if r is None else "Nm", comment="0x6071, per mille of 0x6076",
        )  # fmt: skip
        to_host, to_drive = ((node,), (HOST,)), ((HOST,), (node,))
        out += [
            FrameLayout(f"TPDO1_{n}", TPDO1_BASE + n, 6, (
                SignalLayout("position", 0, 32, signed=True, scale=2 * math.pi / c.counts_per_rev,
                             unit="rad", comment="0x6064 position actual value"),
                SignalLayout("statusword", 32, 16, comment="0x6041"),
            ), *to_host),
            FrameLayout(f"RPDO1_{n}", RPDO1_BASE + n, 4, (
                torque, SignalLayout("controlword", 16, 16, comment="0x6040"),
            ), *to_drive),
            FrameLayout(f"CANOPEN_EMCY_{n}", EMCY_BASE + n, 8, (
                SignalLayout("error_code", 0, 16), SignalLayout("error_register", 16, 8),
                SignalLayout("manufacturer", 24, 40),
            ), *to_host),
            FrameLayout(f"CANOPEN_HEARTBEAT_{n}", HEARTBEAT_BASE + n, 1, (
                SignalLayout("nmt_state", 0, 7, choices=_NMT_STATES),
            ), *to_host),
            FrameLayout(f"SDO_TX_{n}", SDO_TX_BASE + n, 8, _SDO_FIELDS, *to_host),
            FrameLayout(f"SDO_RX_{n}", SDO_RX_BASE + n, 8, _SDO_FIELDS, *to_drive),
        ]  # fmt: skip
    return out


_NMT_COMMANDS = {NMT_START: "START", 0x02: "STOP", NMT_PRE_OPERATIONAL: "PRE_OPERATIONAL",
                 0x81: "RESET_NODE", 0x82: "RESET_COMMUNICATION"}  # fmt: skip
_NMT_STATES = {NMT_BOOTUP: "BOOTUP", NMT_STOPPED: "STOPPED", NMT_OPERATIONAL: "OPERATIONAL",
               0x7F: "PRE_OPERATIONAL"}  # fmt: skip
_SDO_FIELDS = (
    SignalLayout("command_specifier", 0, 8), SignalLayout("index", 8, 16),
    SignalLayout("subindex", 24, 8), SignalLayout("data", 32, 32),
)  # fmt: skip


PROFILE = DriveProfile(
    "cia402",
    "cia402",
    Cia402Config,
    make_io,
    "firmware_sim.cia402_node:make_node",
    "CANopen CiA 402 drives in cyclic synchronous torque mode (SDO set-up, PDO cycle)",
    frames,
    check,
    timing=timing,
    torque_limit=torque_limit,
    can_ids=can_ids,
    layouts=layouts,
)
