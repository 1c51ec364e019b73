"""Several drive profiles in one rig, and the transmissions: one joint-space ``JointIO``.

Each group has its own bus handle (on SocketCAN, its own socket on the same
interface), so one profile's start-up never consumes another's frames; each
reads the others' traffic as foreign (counted). The members work in motor space
(what their drives read and take); the loop sees joint space
(:mod:`hil.transmission`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable, Sequence

import can

from ..transmission import Transmission, TransmissionConfig
from .base import IOCounters, JointIO


class CompositeIO(JointIO):
    """``members[k] = (io, joints)``: ``io``'s joint ``i`` is the rig's joint ``joints[i]``."""

    def __init__(
        self,
        members: Sequence[tuple[JointIO, tuple[int, ...]]],
        n: int,
        transmission: Transmission | None = None,
    ) -> None:
        super().__init__(members[0][0].bus, n)
        self.members = list(members)
        self.tr = transmission or Transmission(TransmissionConfig(), n)
        self._tau = [[0.0] * len(joints) for _, joints in self.members]
        # Per cycle every joint's state is copied and every reading and torque converted:
        # the index maps are built once, a member whose joints are evenly spaced is one slice.
        self._plan = [
            (io, joints, _slice_of(tuple(joints)), tuple(enumerate(joints)))
            for io, joints in members
        ]
        nan = float("nan")  # a joint whose profile does not measure it
        ios = [io for io, _ in self.members]
        self.dq = [nan] * n if any(io.dq is not None for io in ios) else None
        if any(io.dq_limit is not None for io in ios):
            self.dq_limit = [math.inf] * n
            for io, joints in self.members:
                for i, j in enumerate(joints):
                    if io.dq_limit is not None:
                        self.dq_limit[j] = abs(self.tr.joint_velocity(j, io.dq_limit[i]))
        self.tau_meas = [nan] * n if any(io.tau_meas is not None for io in ios) else None
        self.temp_c = [nan] * n if any(io.temp_c is not None for io in ios) else None

    @property
    def counters(self) -> IOCounters:
        """The members' counters, summed when read (the summary, a status line), not per
        cycle."""
        return _sum(io.counters for io, _ in self.members)

    @counters.setter
    def counters(self, value: IOCounters) -> None:
        """JointIO's own counters: a composite has none of its own to count in."""

    @property
    def asked_at(self) -> float:  # type: ignore[override]
        """The earliest member's: no drive sampled before it."""
        return min((t for t in (io.asked_at for io, _ in self.members) if t == t), default=math.nan)

    def _gather(self) -> None:
        """Copy the members' per-joint state, events and faults into the rig's view."""
        n_fresh = 0
        bus_off = False
        q, positions_into = self.q, self.tr.joint_positions_into
        for io, joints, sl, pairs in self._plan:
            if sl is not None:
                self.fresh[sl] = io.fresh
                self.drive_state[sl] = io.drive_state
                self.heard[sl] = io.heard
            else:
                fresh, state, heard = io.fresh, io.drive_state, io.heard
                for i, j in pairs:
                    self.fresh[j] = fresh[i]
                    self.drive_state[j] = state[i]
                    self.heard[j] = heard[i]
            positions_into(q, pairs, io.q)
            self._gather_feedback(io, joints)
            n_fresh += io._n_fresh
            events = io.events
            while events:
                self.events.append(events.popleft())
            if self.drive_fault is None and io.drive_fault is not None:
                self.drive_fault = io.drive_fault
            if self.bus_fault is None and io.bus_fault is not None:
                self.bus_fault = io.bus_fault
            bus_off = bus_off or io.bus_off
        self._n_fresh = n_fresh
        self.bus_off = bus_off

    def _gather_feedback(self, io: JointIO, joints: tuple[int, ...]) -> None:
        """Velocity, torque and temperature in joint space, where the member measures them."""
        tr = self.tr
        if io.dq is not None and self.dq is not None:
            for i, j in enumerate(joints):
                self.dq[j] = tr.joint_velocity(j, io.dq[i])
        if io.tau_meas is not None and self.tau_meas is not None:
            for i, j in enumerate(joints):
                self.tau_meas[j] = tr.joint_torque_measured(j, io.tau_meas[i])
        if io.temp_c is not None and self.temp_c is not None:
            for i, j in enumerate(joints):
                self.temp_c[j] = io.temp_c[i]

    @property
    def send_failing(self) -> int:
        worst = 0
        for io, _ in self.members:
            if io.send_failing > worst:
                worst = io.send_failing
        return worst

    def receive(self, timeout_s: float) -> bool:
        got = any([io.receive(timeout_s / len(self.members)) for io, _ in self.members])
        self._gather()
        return got

    def on_frame(self, msg: can.Message) -> None:  # pragma: no cover - members dispatch
        raise TypeError("CompositeIO has no bus of its own")

    def startup(self, timeout_s: float, enable: bool) -> None:
        for io, _ in self.members:
            io.startup(timeout_s, enable)
        self._gather()

    def begin_cycle(self, cycle: int) -> None:
        for io, _ in self.members:
            io.begin_cycle(cycle)

    def collect(self, cycle: int, timeout_s: float) -> bool:
        end = time.perf_counter() + timeout_s
        ok = True
        for io, _ in self.members:
            ok = io.collect(cycle, max(0.0, end - time.perf_counter())) and ok
        self._gather()
        return ok

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        commands_into = self.tr.motor_commands_into
        for (io, _, _, pairs), sub in zip(self._plan, self._tau):
            commands_into(sub, pairs, tau)
            io.send_torques(sub, cycle)

    def enable(self, timeout_s: float) -> None:
        for io, _ in self.members:
            io.enable(timeout_s)
        self._gather()

    def disable(self, timeout_s: float) -> None:
        for io, _ in self.members:
            io.disable(timeout_s)
        self._gather()

    def reset(self, timeout_s: float) -> None:
        for io, _ in self.members:
            io.reset(timeout_s)
        self.clear_fault()
        self._gather()

    def clear_fault(self) -> None:
        super().clear_fault()
        for io, _ in self.members:
            io.clear_fault()

    def close(self) -> None:
        for io, _ in self.members:
            io.close()


def _slice_of(joints: tuple[int, ...]) -> slice | None:
    """``joints`` as a slice of the rig's joints where they are evenly spaced, else None."""
    if not joints:
        return None
    step = joints[1] - joints[0] if len(joints) > 1 else 1
    if step > 0 and joints == tuple(range(joints[0], joints[-1] + 1, step)):
        return slice(joints[0], joints[-1] + 1, step)
    return None


_COUNTS = tuple(f.name for f in dataclasses.fields(IOCounters) if f.name != "extra")


def _sum(counters: Iterable[IOCounters]) -> IOCounters:
    total = IOCounters()
    for c in counters:
        for name in _COUNTS:
            setattr(total, name, getattr(total, name) + getattr(c, name))
        for k, v in c.extra.items():
            total.extra[k] = total.extra.get(k, 0) + v
    return total
