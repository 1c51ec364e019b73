"""The ``minidrive`` drive profile: a small torque protocol on 29-bit CAN ids, both sides.

One module and one entry-point line make a profile: this module holds the protocol
(pure encode and decode, no I/O), the host's :class:`MiniDriveIO` and the simulated
twin :class:`MiniDriveNode` that ``hil demo`` and ``hil sim`` put on the bus.

Every frame is an extended (29-bit) frame with id ``base_id | kind << 7 | node`` and
``base_id`` above 0x7FF, so no frame of this protocol carries an 11-bit id: a CANopen
device on the same bus, which gives the 11-bit ids their meanings (NMT 0x000, SYNC 0x080,
heartbeat 0x700 + node, ...), neither obeys nor misreads it.

======== ==== ========== ===================================================================
frame    kind direction  payload, little-endian
======== ==== ========== ===================================================================
SYNC     0    host → all ``<H`` cycle: the low 16 bits of the host's cycle counter
COMMAND  1    host → n   ``<B`` 1 enable, 2 disable, 3 reset; node 0 addresses every drive
SETPOINT 2    host → n   ``<iHB`` torque (``torque_lsb`` N m), the cycle it answers, check
FEEDBACK 3    n → host   ``<iHBB`` position (counts), the cycle it was sampled at, state, check
STATUS   4    n → host   ``<BHB`` state, fault (a CiA 301 error code, 0 none), counter;
                         every ``status period`` and at every change of state
======== ==== ========== ===================================================================

``check`` is an end-to-end byte over the node and the payload: CAN's CRC covers the wire,
not a gateway or a driver buffer on the way, and a drive that obeys a corrupted torque
is the one failure this protocol must not have.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import can

from firmware_sim.extend import BusNode, Drive, Event, NodeCounters, NodeTiming, Setpoint, TimeMode
from hil.extend import (
    CanId,
    DriveContext,
    DriveProfile,
    DriveState,
    FaultCode,
    JointIO,
    ProtocolError,
    StartupError,
    require,
)

# --------------------------------------------------------------------------- protocol

MAX_EXT_ID = 0x1FFF_FFFF
MAX_NODE = 127
_ID_SPAN = 8 << 7  # kinds 0..7, nodes 0..127 below base_id


class Kind(IntEnum):
    SYNC = 0
    COMMAND = 1
    SETPOINT = 2
    FEEDBACK = 3
    STATUS = 4


class Command(IntEnum):
    ENABLE = 1
    DISABLE = 2
    RESET = 3


_SYNC = struct.Struct("<H")
_COMMAND = struct.Struct("<B")
_SETPOINT = struct.Struct("<iHB")
_FEEDBACK = struct.Struct("<iHBB")
_STATUS = struct.Struct("<BHB")
_STATES = {int(s): s for s in DriveState}
_HOST_KINDS = (Kind.SYNC, Kind.COMMAND, Kind.SETPOINT)
_EVENTS = {Command.ENABLE: Event.ENABLE, Command.DISABLE: Event.DISABLE, Command.RESET: Event.RESET}


@dataclass(frozen=True)
class MiniDriveConfig:
    """The ``[minidrive]`` table of a run config; joint ``i`` is drive ``node_ids[i]``."""

    node_ids: tuple[int, ...] = (1, 2)
    base_id: int = 0x1F00_0000
    counts_per_rev: int = 1 << 20
    torque_lsb: float = 1e-4  # N m per bit

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one node")
        require(
            all(1 <= n <= MAX_NODE for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique and in 1..{MAX_NODE}, got {list(self.node_ids)}",
        )
        require(
            0x7FF < self.base_id <= MAX_EXT_ID - _ID_SPAN + 1 and self.base_id % _ID_SPAN == 0,
            f"base_id must be a 29-bit id above 0x7FF with its low 10 bits zero, "
            f"got {self.base_id:#x}",
        )
        require(self.counts_per_rev > 0, "counts_per_rev must be positive")
        require(
            math.isfinite(self.torque_lsb) and self.torque_lsb > 0,
            "torque_lsb must be a positive finite number",
        )


@dataclass(frozen=True, slots=True)
class Status:
    node: int
    state: DriveState
    fault: int
    counter: int


def _check(node: int, payload: bytes | bytearray | memoryview) -> int:
    return (0xA5 + node + sum(payload)) & 0xFF


class Codec:
    """Frames of one :class:`MiniDriveConfig`: ids, scaling, encode and decode; no I/O."""

    def __init__(self, cfg: MiniDriveConfig) -> None:
        self.cfg = cfg
        self._rad_per_count = 2 * math.pi / cfg.counts_per_rev
        addressed = {Kind.SYNC: (0,), Kind.COMMAND: (0, *cfg.node_ids)}
        self._route = {
            self.frame_id(kind, node): (kind, node)
            for kind in Kind
            for node in addressed.get(kind, cfg.node_ids)
        }

    def frame_id(self, kind: Kind, node: int = 0) -> int:
        return self.cfg.base_id | kind << 7 | node

    def route(self, msg: can.Message) -> tuple[Kind, int] | None:
        """The kind and node of a received frame; None for another protocol's (no error:
        a shared bus carries them, and neither side may read them as its own)."""
        if not msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        return self._route.get(msg.arbitration_id)

    def _torque_raw(self, torque_nm: float) -> int:
        if not math.isfinite(torque_nm):
            raise ProtocolError(f"SETPOINT: cannot send non-finite torque {torque_nm!r}")
        return max(-(1 << 31), min((1 << 31) - 1, round(torque_nm / self.cfg.torque_lsb)))

    def encode_sync(self, cycle: int) -> bytes:
        return _SYNC.pack(cycle & 0xFFFF)

    def decode_sync(self, data: bytes | bytearray) -> int:
        return int(_unpack(_SYNC, "SYNC", data)[0])

    def encode_command(self, command: Command) -> bytes:
        return _COMMAND.pack(command)

    def decode_command(self, data: bytes | bytearray) -> Command:
        (value,) = _unpack(_COMMAND, "COMMAND", data)
        try:
            return Command(value)
        except ValueError:
            raise ProtocolError(f"COMMAND: {value} is not a command") from None

    def encode_setpoint(self, node: int, torque_nm: float, cycle: int) -> bytes:
        body = _SETPOINT.pack(self._torque_raw(torque_nm), cycle & 0xFFFF, 0)[:-1]
        return body + bytes((_check(node, body),))

    def decode_setpoint(self, node: int, data: bytes | bytearray) -> tuple[float, int]:
        """``(torque N m, cycle)``; a payload whose check byte disagrees is refused."""
        raw, cycle, check = _unpack(_SETPOINT, "SETPOINT", data)
        if check != _check(node, data[:-1]):
            raise ProtocolError(f"SETPOINT for node {node}: check byte {check:#04x} is wrong")
        return raw * self.cfg.torque_lsb, cycle

    def encode_feedback(self, node: int, rad: float, cycle: int, state: DriveState) -> bytes:
        counts = round(rad / self._rad_per_count)
        try:
            body = _FEEDBACK.pack(counts, cycle & 0xFFFF, state, 0)[:-1]
        except struct.error:
            raise ProtocolError(f"FEEDBACK: position {rad!r} rad does not fit int32") from None
        return body + bytes((_check(node, body),))

    def decode_feedback(self, node: int, data: bytes | bytearray) -> tuple[float, int, DriveState]:
        """``(position rad, cycle, state)`` of a FEEDBACK payload."""
        counts, cycle, state, check = _unpack(_FEEDBACK, "FEEDBACK", data)
        if check != _check(node, data[:-1]):
            raise ProtocolError(f"FEEDBACK from node {node}: check byte {check:#04x} is wrong")
        return counts * self._rad_per_count, cycle, _state(state, "FEEDBACK")

    def encode_status(self, st: Status) -> bytes:
        return _STATUS.pack(st.state, st.fault, st.counter & 0xFF)

    def decode_status(self, node: int, data: bytes | bytearray) -> Status:
        state, fault, counter = _unpack(_STATUS, "STATUS", data)
        return Status(node, _state(state, "STATUS"), fault, counter)


def _unpack(s: struct.Struct, name: str, data: bytes | bytearray) -> tuple[Any, ...]:
    if len(data) != s.size:
        raise ProtocolError(f"{name}: expected {s.size} bytes, got {len(data)}")
    return s.unpack(data)


def _state(value: int, frame: str) -> DriveState:
    try:
        return _STATES[value]
    except KeyError:
        raise ProtocolError(f"{frame}: state {value} is not a drive state") from None


# --------------------------------------------------------------------------- host side


class MiniDriveIO(JointIO):
    """The host's side: SYNC, collect FEEDBACK, one SETPOINT per joint; STATUS as drive state."""

    def __init__(self, bus: can.BusABC, codec: Codec, joints: Sequence[int] | None = None) -> None:
        super().__init__(bus, len(codec.cfg.node_ids), joints)
        self.codec = codec
        self.nodes = codec.cfg.node_ids
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        self._cycle16 = -1
        # Preallocated frames for what is sent every cycle; only .data changes.
        self._sync = can.Message(
            arbitration_id=codec.frame_id(Kind.SYNC), is_extended_id=True, dlc=_SYNC.size
        )
        self._setpoints = [
            can.Message(
                arbitration_id=codec.frame_id(Kind.SETPOINT, n),
                is_extended_id=True,
                dlc=_SETPOINT.size,
            )
            for n in self.nodes
        ]

    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        hit = self.codec.route(msg)
        if hit is None:
            self.counters.foreign_frames += 1
            return
        kind, node = hit
        if kind in _HOST_KINDS:
            self.counters.foreign_frames += 1
            self.event("warning", "foreign_master", f"a host's frame {msg.arbitration_id:#x}")
            return
        j = self._joint_of[node]
        try:
            if kind is Kind.FEEDBACK:
                q, cycle16, state = self.codec.decode_feedback(node, msg.data)
                if state is not self.drive_state[j] or not self.heard[j]:
                    self.report_drive_state(j, node, state, 0)
                if cycle16 != self._cycle16:
                    self.counters.stale_frames += 1
                    return
                self.mark_fresh(j)
                self.q[j] = q
            else:
                st = self.codec.decode_status(node, msg.data)
                self.report_drive_state(j, node, st.state, st.fault)
        except ProtocolError as exc:
            self.counters.bad_frames += 1
            self.event("warning", "bad_frame", str(exc))

    def begin_cycle(self, cycle: int) -> None:
        self.mark_stale()
        self._cycle16 = cycle & 0xFFFF
        self._sync.data = bytearray(self.codec.encode_sync(cycle))
        self.send(self._sync)

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        enc = self.codec.encode_setpoint
        for i, node in enumerate(self.nodes):
            m = self._setpoints[i]
            m.data = bytearray(enc(node, tau[i], cycle))
            self.send(m)

    def _command(self, command: Command) -> None:
        arb = self.codec.frame_id(Kind.COMMAND, 0)
        data = self.codec.encode_command(command)
        self.send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))

    def _states(self) -> str:
        return ", ".join(
            f"{self.label(i)} (node {n}): {s.name if self.heard[i] else 'silent'}"
            for i, (n, s) in enumerate(zip(self.nodes, self.drive_state))
        )

    def _await(self, command: Command, done: DriveState, timeout_s: float) -> bool:
        self._command(command)
        return self.wait_until(lambda: all(s is done for s in self.drive_state), timeout_s)

    def startup(self, timeout_s: float, enable: bool) -> None:
        if not self.wait_until(lambda: all(self.heard), timeout_s):
            raise StartupError(
                f"no STATUS within {timeout_s:g} s: {self._states()}; is each drive powered, "
                "on this bus, with this node id?"
            )
        if any(
            s in (DriveState.BOOT, DriveState.FAULT, DriveState.TIMEOUT) for s in self.drive_state
        ):
            raise StartupError(f"drives not ready: {self._states()}; run 'hil reset' first")
        self.begin_cycle(0)
        if not self.wait_until(lambda: self.n_fresh == self.n, timeout_s):
            raise StartupError(f"no position from {self.missing_joints()} within {timeout_s:g} s")
        if enable:
            self.enable(timeout_s)

    def enable(self, timeout_s: float) -> None:
        if not self._await(Command.ENABLE, DriveState.ENABLED, timeout_s):
            raise StartupError(f"drives did not enable within {timeout_s:g} s: {self._states()}")

    def disable(self, timeout_s: float) -> None:
        self._command(Command.DISABLE)
        self.wait_until(lambda: DriveState.ENABLED not in self.drive_state, timeout_s)

    def reset(self, timeout_s: float) -> None:
        if not self._await(Command.RESET, DriveState.DISABLED, timeout_s):
            raise StartupError(f"drives did not clear their faults: {self._states()}")
        self.clear_fault()


# --------------------------------------------------------------------------- simulated twin


class MiniDriveNode(BusNode):
    """The drives of one group, as strict as their firmware: the shared :class:`Drive` state
    machine (torque only while ENABLED, only from a set-point answering the latest SYNC,
    bounded by ``T_i``, a watchdog fed by nothing else), this protocol on the wire."""

    def __init__(self, bus: can.BusABC, codec: Codec, plant: Any, timing: NodeTiming) -> None:
        super().__init__(bus, plant, timing)
        self.codec = codec
        nodes = codec.cfg.node_ids
        self.drives = [Drive(n, t, timing.watchdog_s) for n, t in zip(nodes, plant.torque_bounds)]
        self._joint_of = {d.node: i for i, d in enumerate(self.drives)}
        self.counters = NodeCounters()
        self._last_cycle: int | None = None
        self._status_due = 0.0  # node time of the next periodic STATUS ...
        self._status_wall = 0.0  # ... and wall time: a lockstep node also reports when idle
        self._counter = 0
        self._feedback = [
            can.Message(
                arbitration_id=codec.frame_id(Kind.FEEDBACK, n),
                is_extended_id=True,
                dlc=_FEEDBACK.size,
            )
            for n in nodes
        ]

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1

    def _status(self) -> None:
        # Rescheduled before sending: inline on hil_inproc, a send runs the other nodes'
        # handlers, whose frames run ours, whose timers must then find nothing due.
        self._status_due = self.now() + self.heartbeat_period_s
        self._status_wall = time.monotonic() + self.heartbeat_period_s
        self._counter = (self._counter + 1) & 0xFF
        for d in self.drives:
            data = self.codec.encode_status(Status(d.node, d.state, int(d.fault), self._counter))
            arb = self.codec.frame_id(Kind.STATUS, d.node)
            self._send(can.Message(arbitration_id=arb, data=data, is_extended_id=True))

    def _event(self, d: Drive, event: Event, now: float, code: FaultCode = FaultCode.NONE) -> None:
        if d.handle(event, now, code):
            self.plant.apply_joint(self._joint_of[d.node], d.torque)
            self._status()

    def advance_realtime(self) -> None:
        """Integrate to now, cutting each expired watchdog's torque at its own deadline."""
        now = self.now()
        while True:
            enabled = [d for d in self.drives if d.state is DriveState.ENABLED]
            deadline = min((d.deadline for d in enabled), default=now)
            self.integrate_to(min(now, deadline))
            if deadline >= now:
                return
            for d in enabled:
                if d.deadline <= deadline:
                    self._event(d, Event.WATCHDOG, deadline)

    def inject_fault(self, joint: int, code: FaultCode = FaultCode.INTERNAL) -> None:
        """A drive-internal fault, reported as the firmware would (for tests)."""
        self._event(self.drives[joint], Event.FAULT, self.now(), code)

    def boot(self) -> None:
        for d in self.drives:
            d.handle(Event.BOOTED, self.now())
        self._status()

    def _on_sync(self, cycle16: int) -> None:
        self.counters.syncs += 1
        if self.mode is TimeMode.LOCKSTEP:
            if self._last_cycle is not None:
                periods = (cycle16 - self._last_cycle) & 0xFFFF
                if periods:
                    self.step_lockstep(periods * self.period_s)
            self._last_cycle = cycle16
        else:
            self.advance_realtime()
        now = self.now()
        for d in self.drives:
            if d.watchdog_expired(now):
                self._event(d, Event.WATCHDOG, now)
        q = self.plant.q
        for i, d in enumerate(self.drives):
            d.on_sync(cycle16)
            msg = self._feedback[i]
            msg.data = bytearray(self.codec.encode_feedback(d.node, q[i], cycle16, d.state))
            self._send(msg)

    def _on_setpoint(self, node: int, data: bytearray) -> None:
        torque, cycle16 = self.codec.decode_setpoint(node, data)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        d = self.drives[self._joint_of[node]]
        if d.setpoint(torque, cycle16, self.now()) is Setpoint.APPLIED:
            self.plant.apply_joint(self._joint_of[node], d.torque)
        else:
            self.counters.rejected_setpoints += 1

    def _on_command(self, node: int, data: bytearray) -> None:
        event = _EVENTS[self.codec.decode_command(data)]
        for d in self.drives:
            if node in (0, d.node):
                self._event(d, event, self.now())
        self._status()  # always answer a command, so the host sees the outcome

    def handle(self, msg: can.Message) -> None:
        hit = self.codec.route(msg)
        if hit is None:
            self.counters.foreign_frames += 1
            return
        kind, node = hit
        try:
            if kind is Kind.SYNC:
                self._on_sync(self.codec.decode_sync(msg.data))
            elif kind is Kind.SETPOINT:
                self._on_setpoint(node, msg.data)
            elif kind is Kind.COMMAND:
                self._on_command(node, msg.data)
            # FEEDBACK and STATUS are other drives' frames: not ours to obey.
        except ProtocolError:
            self.counters.bad_frames += 1

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for d in self.drives:  # the host vanished: lockstep time stands still, wall time not
                if d.state is DriveState.ENABLED:
                    self._event(d, Event.WATCHDOG, self.now())
        if self.mode is TimeMode.REALTIME and not received:
            self.advance_realtime()
        if self.now() >= self._status_due or wall >= self._status_wall:
            self._status()

    def poll_s(self) -> float:
        return min(0.05, self.heartbeat_period_s / 2, self.drives[0].watchdog_s / 4)


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> MiniDriveIO:
    return MiniDriveIO(bus, Codec(ctx.section), ctx.joints)


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> MiniDriveNode:
    """The simulated drives of one group (``DriveProfile.sim_node``), timed by ``[run]`` and
    ``[sim]``."""
    return MiniDriveNode.from_sim(ctx, bus, plant, lockstep, Codec(ctx.section))


def can_ids(ctx: DriveContext) -> list[CanId]:
    """The block of every kind and node under ``base_id`` (its low 10 bits free), and each
    kind's frames with their role (what fault injection's ``frames`` name)."""
    base = ctx.section.base_id
    out = [CanId(base, "minidrive frames", extended=True, mask=~(_ID_SPAN - 1))]
    for kind, role in _ROLES.items():
        out.append(
            CanId(base | kind << 7, f"minidrive {kind.name}", extended=True, mask=~0x7F, role=role)
        )
    return out


_ROLES = {Kind.SYNC: "sync", Kind.COMMAND: "command", Kind.SETPOINT: "torque",
          Kind.FEEDBACK: "state", Kind.STATUS: "heartbeat"}  # fmt: skip


PROFILE = DriveProfile(
    "minidrive",
    "minidrive",
    MiniDriveConfig,
    make_io,
    make_node,
    "an example: SYNC-driven torque drives on 29-bit ids (tests/plugin_example)",
    can_ids=can_ids,
)
