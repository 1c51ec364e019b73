"""One simulated direct-drive drive: state machine, watchdog, torque limit.

The state machine is the protocol's table (:mod:`hil.protocols.drive_states`), which
``docs/protocol.md`` shows.

Like a real drive it trusts nothing: torque is applied only while ENABLED,
only from a frame that answers the latest SYNC, and only until its watchdog
(fed by nothing but such fresh set-points) expires; then torque is zero and
TIMEOUT stays latched until an explicit RESET. One set-point per cycle: a copy
is ignored, a different second one is a conflict (two masters on the bus) and
faults the drive. Every set-point is held to the torque limit the host gave
(DRIVE_LIMIT, taken only while DISABLED) and to the actuator's bound, and the
next JOINT_STATE says what was done with it (:class:`SetpointAck`).
"""

from __future__ import annotations

import enum
import math

from hil.protocols.default import ACK_CYCLE_MASK, DriveState, FaultCode, SetpointAck
from hil.protocols.drive_states import COMMAND_EVENTS, ENABLE_GRACE_S, TRANSITIONS, Event

__all__ = ["COMMAND_EVENTS", "ENABLE_GRACE_S", "TRANSITIONS", "Drive", "Event", "Setpoint"]


class Setpoint(enum.Enum):
    """What became of one set-point."""

    APPLIED = "applied"
    DUPLICATE = "duplicate"  # a copy of the one applied this cycle: ignored
    LATE = "late"  # answers the SYNC before the latest: refused, the host was late
    REFUSED = "refused"  # not ENABLED, or answers no recent SYNC of this drive
    CONFLICT = "conflict"  # another set-point for this cycle: the caller faults the drive


class Drive:
    """State and set-point of one joint's drive; time is the node's (sim or wall) seconds."""

    def __init__(self, node: int, torque_bound: float, watchdog_s: float) -> None:
        self.node = node
        self.torque_bound = torque_bound
        self.watchdog_s = watchdog_s
        self.state = DriveState.BOOT
        self.fault = FaultCode.NONE
        self.torque = 0.0
        self.torque_limit = torque_bound  # N m; DRIVE_LIMIT lowers it while DISABLED
        self.limit_raw: int | None = None  # that limit in wire units, None: never given
        self.limited = False  # the last set-point applied was beyond the limit
        self.flags = 0  # the JOINT_STATE flags answering the latest SYNC
        self.deadline = 0.0  # while ENABLED: when the watchdog expires without a set-point
        self.sync_cycle = -1  # low 16 bits of the latest SYNC
        self.prev_sync = -1  # and of the one before
        self._applied: float | None = None  # the set-point taken for sync_cycle, as sent
        self._ack = SetpointAck.NONE  # what was done since the latest SYNC
        self.accepted = 0
        self.rejected = 0

    def handle(self, event: Event, now: float, code: FaultCode = FaultCode.NONE) -> bool:
        """Apply ``event``; True when the state changed."""
        nxt = TRANSITIONS.get((self.state, event))
        if nxt is None:
            return False
        changed = nxt is not self.state
        self.state = nxt
        if nxt is not DriveState.ENABLED:
            self.torque = 0.0
        if nxt is DriveState.ENABLED and changed:
            self.deadline = now + max(self.watchdog_s, ENABLE_GRACE_S)
        if event in (Event.WATCHDOG, Event.FAULT):
            self.fault = FaultCode.WATCHDOG_TIMEOUT if event is Event.WATCHDOG else code
        elif event is Event.RESET:
            self.fault = FaultCode.NONE
        return changed

    def on_sync(self, cycle16: int) -> int:
        """A new cycle: returns (and keeps in :attr:`flags`) the acknowledgement of the
        set-points since the previous SYNC, for the JOINT_STATE answering this one."""
        self.flags = (self.sync_cycle & ACK_CYCLE_MASK) | (self._ack << 6)  # encode_ack, inline
        self._ack = SetpointAck.NONE
        if cycle16 != self.sync_cycle:  # a repeated counter does not reopen the cycle
            self._applied = None
        self.prev_sync, self.sync_cycle = self.sync_cycle, cycle16
        return self.flags

    def setpoint(self, torque: float, cycle16: int, now: float) -> Setpoint:
        """Take a set-point if it is the first answering the latest SYNC (see :class:`Setpoint`)."""
        if self.state is not DriveState.ENABLED or cycle16 != self.sync_cycle:
            self.rejected += 1
            if self.state is not DriveState.ENABLED:
                return Setpoint.REFUSED
            if cycle16 == self.prev_sync:
                return Setpoint.LATE
            if self._ack is SetpointAck.NONE:
                self._ack = SetpointAck.REFUSED
            return Setpoint.REFUSED
        if self._applied is not None:
            return Setpoint.DUPLICATE if torque == self._applied else Setpoint.CONFLICT
        self._applied = torque
        lim = self.torque_limit
        self.limited = torque > lim or torque < -lim
        self.torque = lim if torque > lim else (-lim if torque < -lim else torque)
        self._ack = SetpointAck.LIMITED if self.limited else SetpointAck.APPLIED
        self.deadline = now + self.watchdog_s
        self.accepted += 1
        return Setpoint.APPLIED

    def set_limit(self, raw: int, lsb: float) -> bool:
        """Take a torque limit of ``raw`` units of ``lsb`` N m, capped at the actuator's bound;
        only while DISABLED (never raised under an enabled arm) and only if positive."""
        if self.state is not DriveState.DISABLED or raw <= 0:
            return False
        self.limit_raw = min(raw, self.bound_raw(lsb))
        self.torque_limit = self.limit_raw * lsb
        return True

    def limit_in_force(self, lsb: float) -> int:
        """The torque limit in wire units, as DRIVE_LIMIT_ACK reports it."""
        return self.bound_raw(lsb) if self.limit_raw is None else self.limit_raw

    def bound_raw(self, lsb: float) -> int:
        return math.floor(self.torque_bound / lsb + 1e-9)

    def power_up(self) -> None:
        """A restart: BOOT, torque off, the host's limit forgotten (as on a power cycle)."""
        self.state = DriveState.BOOT
        self.fault = FaultCode.NONE
        self.torque = 0.0
        self.torque_limit = self.torque_bound
        self.limit_raw = None
        self.limited = False
        self.flags = 0
        self.sync_cycle = self.prev_sync = -1
        self._applied = None
        self._ack = SetpointAck.NONE

    def watchdog_expired(self, now: float) -> bool:
        return self.state is DriveState.ENABLED and now > self.deadline
