"""The simulated drive node: every joint's drive over one plant, on a CAN bus.

Real-time mode integrates the plant over wall-clock time with the torque held
from each set-point's arrival. Lockstep mode advances the plant by exactly the
period on each SYNC that advances the counter, so a whole CAN-stack run is
deterministic and as fast as the CPU allows. A real drive cannot jump time, nor does
its twin: a counter more than one ahead (SYNCs lost, an old one replayed before the
next) still integrates one period; one that goes back or jumps beyond
:data:`MAX_LOCKSTEP_PERIODS` (a restarted host, another master) is a new time base,
not time to integrate; each is counted (``time_jumps``). A wall-clock silence timeout
still trips the drives' watchdogs when the host vanishes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

from hil.errors import ProtocolError
from hil.protocols.default import (
    Codec,
    DriveCommand,
    DriveState,
    Emergency,
    FaultCode,
    FrameKind,
    Heartbeat,
    TorqueLimit,
    TorqueLimitAck,
)

from .bus_node import BusNode, NodeTiming, TimeMode
from .drive import COMMAND_EVENTS, Drive, Event, Setpoint
from .plant import Plant

#: A lockstep host advances its counter by one per cycle; a jump back, or ahead by more
#: than this many periods, is not its cadence and is not integrated (a smaller jump ahead:
#: one period, as every SYNC of the host's).
MAX_LOCKSTEP_PERIODS = 100

if TYPE_CHECKING:
    from hil.plugins import DriveContext


@dataclass
class NodeCounters:
    syncs: int = 0
    bad_frames: int = 0
    foreign_frames: int = 0
    rejected_setpoints: int = 0
    duplicate_setpoints: int = 0  # copies of a set-point already applied: ignored
    conflicting_setpoints: int = 0  # a different second set-point for a cycle: drive FAULT
    time_jumps: int = 0  # lockstep: SYNC counters not one ahead (one period at most)
    send_errors: int = 0


_ENABLED = DriveState.ENABLED
_HOST_KINDS = (FrameKind.SYNC, FrameKind.TORQUE, FrameKind.COMMAND, FrameKind.LIMIT)  # the host's


class SimNode(BusNode):
    """Serves ``drives[i]`` (joint ``i``) over ``plant``; :meth:`run` in a thread or process."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        plant: Plant,
        timing: NodeTiming,
        encoder_counts_per_rev: int = 0,
        actuation_delay: int = 0,
    ) -> None:
        super().__init__(bus, plant, timing)
        self.codec = codec
        nodes = codec.cfg.node_ids
        self.drives = [Drive(n, t, timing.watchdog_s) for n, t in zip(nodes, plant.torque_bounds)]
        self._by_node = {d.node: d for d in self.drives}
        self._joint_of = {d.node: i for i, d in enumerate(self.drives)}
        self._state_ids = [codec.state_id(n) for n in nodes]
        self.counters = NodeCounters()
        self._last_cycle: int | None = None
        self._hb_counter = 0
        self._step = 2 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev else 0.0
        self._tx = [can.Message(arbitration_id=0, is_extended_id=False, dlc=8) for _ in nodes]
        #: Fault injection: ``(cycle, joint, counts) -> counts`` to alter, or None to drop.
        self.state_hook: Callable[[int, int, int], int | None] | None = None
        #: Fault injection: an object whose ``admit(msg)`` says whether a frame is handled.
        self.gate: Any = None
        #: Lockstep: sample ``k`` (the k-th SYNC) taken ``late(k)`` s late; the plant runs
        #: that long on the previous torque first (:mod:`hil.sample_faults`).
        self.late: Callable[[int], float] | None = None
        self._late_prev = 0.0
        self._first_cycle = 0
        #: A one-period actuation delay: set-points wait here for the next SYNC.
        self._pending: list[float] | None = [0.0] * len(nodes) if actuation_delay else None

    # ---------------------------------------------------------------- time
    def advance_realtime(self) -> None:
        """:meth:`BusNode.advance_realtime` without its per-call list: this one runs on
        every frame."""
        now = self.now()
        drives = self.drives
        while True:
            deadline = now  # the earliest enabled drive's deadline, if before now
            for d in drives:
                if d.state is _ENABLED and d.deadline < deadline:
                    deadline = d.deadline
            self.integrate_to(deadline)
            if deadline >= now:
                return
            for d in drives:  # faulting one drive changes no other's state or deadline
                if d.state is _ENABLED and d.deadline <= deadline:
                    self._fault(d, Event.WATCHDOG, FaultCode.WATCHDOG_TIMEOUT, deadline)

    # ---------------------------------------------------------------- frames out
    def _send(self, arb: int, data: bytes, slot: int | None = None) -> None:
        msg = self._tx[slot] if slot is not None else can.Message(is_extended_id=False)
        msg.arbitration_id = arb
        msg.data = bytearray(data)
        msg.dlc = len(data)
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1

    def send_heartbeats(self) -> None:
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        for d in self.drives:
            arb, data = self.codec.encode(Heartbeat(d.node, d.state, d.fault, self._hb_counter))
            self._send(arb, data)

    def _emergency(self, d: Drive, code: FaultCode, data: int = 0) -> None:
        arb, payload = self.codec.encode(Emergency(d.node, code, d.state, data))
        self._send(arb, payload)

    # ---------------------------------------------------------------- frame handling
    def boot(self) -> None:
        now = self.now()
        for d in self.drives:
            d.handle(Event.BOOTED, now)
        self.send_heartbeats()
        self.schedule_heartbeat()

    def _apply_torques(self) -> None:
        torque = [d.torque for d in self.drives]
        self.plant.apply(torque)
        if self._pending is not None:  # a drive that stops does so now, not a period late
            self._pending[:] = torque

    def _watchdog_due(self) -> bool:
        now = self.now()
        for d in self.drives:  # noqa: SIM110 - after every frame: no generator, no any()
            if d.state is _ENABLED and d.deadline <= now:
                return True
        return False

    def _check_watchdogs(self, now: float) -> None:
        for d in self.drives:
            if d.watchdog_expired(now):
                self._fault(d, Event.WATCHDOG, FaultCode.WATCHDOG_TIMEOUT, now)

    def _fault(self, d: Drive, event: Event, code: FaultCode, now: float) -> None:
        if d.handle(event, now, code):
            self._apply_torques()
            self._emergency(d, code)
            self.send_heartbeats()

    def inject_fault(self, joint: int, code: FaultCode = FaultCode.INTERNAL) -> None:
        """A drive-internal fault, as a real drive would report it (for tests)."""
        self._fault(self.drives[joint], Event.FAULT, code, self.now())

    def _on_sync(self, cycle: int) -> None:
        self.counters.syncs += 1
        if self.mode is TimeMode.LOCKSTEP:
            if self._last_cycle is not None:
                periods = (cycle - self._last_cycle) & 0xFFFFFFFF
                if periods > 1:
                    self.counters.time_jumps += 1
                if periods and periods <= MAX_LOCKSTEP_PERIODS:
                    self._advance_lockstep(cycle)
            else:
                self._first_cycle = cycle
                if self.late is not None:
                    self._late_prev = self.late(0)
                    if self._late_prev > 0.0:
                        self.plant.advance(self._late_prev)
            self._last_cycle = cycle
        else:
            self.advance_realtime()
        if self._pending is not None:  # the set-points of the cycle that just ended
            self.plant.apply(self._pending)
        now = self.now()
        self._check_watchdogs(now)
        q = self.plant.q
        c16 = cycle & 0xFFFF
        step = self._step
        codec = self.codec
        to_counts, encode, send, hook = (
            codec.rad_to_counts,
            codec.encode_state_fast,
            self._send,
            self.state_hook,
        )
        for i, (d, arb) in enumerate(zip(self.drives, self._state_ids)):
            flags = d.on_sync(c16)
            pos = round(q[i] / step) * step if step else q[i]
            counts = to_counts(pos)
            if hook is not None:
                altered = hook(cycle, i, counts)
                if altered is None:
                    continue
                counts = altered
            send(arb, encode(counts, c16, d.state, flags), slot=i)

    def _advance_lockstep(self, cycle: int) -> None:
        """One period, whatever the counter says: a drive's time runs at one speed."""
        Ts = self.period_s
        if self.late is None:
            self.plant.advance(Ts)
        else:  # the rest of the last period, then this sample's lateness (each its substeps)
            self.plant.advance(Ts - self._late_prev)
            self._late_prev = self.late((cycle - self._first_cycle) & 0xFFFFFFFF)
            if self._late_prev > 0.0:
                self.plant.advance(self._late_prev)
        self._sim_time += Ts

    def _on_torque(self, node: int, data: bytes | bytearray) -> None:
        raw, cycle16 = self.codec.decode_torque_fast(data)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        d = self._by_node[node]
        now = self.now()
        result = d.setpoint(self.codec.raw_to_torque(raw), cycle16, now)
        if result is Setpoint.APPLIED:
            if self._pending is not None:
                self._pending[self._joint_of[node]] = d.torque
            else:
                self.plant.apply_joint(self._joint_of[node], d.torque)
        elif result is Setpoint.DUPLICATE:
            self.counters.duplicate_setpoints += 1
        elif result is Setpoint.CONFLICT:
            self.counters.conflicting_setpoints += 1
            self._fault(d, Event.FAULT, FaultCode.SETPOINT_CONFLICT, now)
        else:
            self.counters.rejected_setpoints += 1

    def _on_limit(self, node: int, data: bytes | bytearray) -> None:
        """Take the host's torque limit (only while DISABLED) and answer with the one in force."""
        msg = self.codec.decode(self.codec.frame_id(FrameKind.LIMIT, node), data)
        assert isinstance(msg, TorqueLimit)
        d = self._by_node[node]
        lsb = self.codec.cfg.torque_lsb
        if not d.set_limit(msg.raw, lsb):
            self.counters.rejected_setpoints += 1
        arb, payload = self.codec.encode(TorqueLimitAck(node, d.limit_in_force(lsb)))
        self._send(arb, payload)

    def _on_command(self, data: bytes | bytearray) -> None:
        msg = self.codec.decode(self.codec.cfg.command_id, data)
        assert isinstance(msg, DriveCommand)
        event = COMMAND_EVENTS[msg.command]
        now = self.now()
        changed = False
        for d in self.drives:
            if msg.node in (0, d.node):
                was_fault = d.state in (DriveState.FAULT, DriveState.TIMEOUT)
                if d.handle(event, now):
                    changed = True
                    if was_fault:
                        self._emergency(d, FaultCode.NONE)  # "fault cleared"
        if changed:
            self._apply_torques()
        self.send_heartbeats()  # always answer a command, so the host sees the outcome

    def from_host(self, msg: can.Message) -> bool:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return False
        try:
            kind, _ = self.codec.node_of(msg.arbitration_id)
        except ProtocolError:
            return False
        return kind in _HOST_KINDS

    def handle(self, msg: can.Message) -> None:
        if self.gate is not None and not self.gate.admit(msg):
            return
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        try:
            kind, node = self.codec.node_of(msg.arbitration_id)
        except ProtocolError:  # not an id of this protocol's nodes: another device's frame
            self.counters.foreign_frames += 1
            return
        try:
            if kind is FrameKind.SYNC:
                if len(msg.data) != 4:
                    raise ProtocolError("SYNC: expected 4 bytes")
                self._on_sync(int.from_bytes(msg.data, "little"))
            elif kind is FrameKind.TORQUE:
                self._on_torque(node, msg.data)
            elif kind is FrameKind.COMMAND:
                self._on_command(msg.data)
            elif kind is FrameKind.LIMIT:
                self._on_limit(node, msg.data)
            # STATE / HEARTBEAT / EMCY / LIMIT_ACK are other drives' frames: not ours to obey.
        except ProtocolError:
            self.counters.bad_frames += 1

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for d in self.drives:
                if d.state is DriveState.ENABLED:
                    self._fault(d, Event.WATCHDOG, FaultCode.WATCHDOG_TIMEOUT, self.now())
        if self.mode is TimeMode.REALTIME and (not received or self._watchdog_due()):
            # A watchdog fires at its own deadline. After a SYNC or torque frame the plant
            # is already at now; integrating the few µs since is left to the next frame.
            self.advance_realtime()
        if self.heartbeat_due(wall):
            self.send_heartbeats()

    def poll_s(self) -> float:
        return min(0.05, self.heartbeat_period_s / 2, self.drives[0].watchdog_s / 4)

    def install_faults(self, cfg: Any, on_event: Any = None) -> Any:
        """Install the drives' part of ``[faults]`` on this node (:mod:`firmware_sim.faults`)."""
        from .faults import SimFaults

        faults = SimFaults(cfg, on_event)
        faults.install(self)
        return faults


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> SimNode:
    """The default protocol's simulated drives for one drive group (its ``[protocol]``)."""
    plant_cfg = ctx.cfg.robot.plant
    return SimNode.from_sim(
        ctx,
        bus,
        plant,
        lockstep,
        Codec(ctx.section),
        encoder_counts_per_rev=plant_cfg.encoder_counts_per_rev,
        actuation_delay=getattr(ctx.cfg.sim, "actuation_delay_periods", 0),
    )
