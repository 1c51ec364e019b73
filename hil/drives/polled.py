"""Drives without SYNC: positions that arrive after the cycle's frames went out.

A request/response drive (MIT) answers each command with a measurement; a drive with
cyclic feedback (ODrive's encoder estimates) sends one per period. Either way the frames
sent at cycle k bring the positions of cycle k + 1: a reading that arrives between
``send_torques`` and the next ``begin_cycle`` is kept for that cycle, one that arrives
during ``collect`` counts at once. A cycle in which nothing went out (a dry run) asks
for fresh readings with the profile's :meth:`PolledIO.poll`.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Sequence

import can

from ..errors import StartupError
from ..protocols.state import DriveState
from .base import JointIO


class PolledIO(JointIO):
    def __init__(self, bus: can.BusABC, n: int, joints: Sequence[int] | None = None) -> None:
        super().__init__(bus, n, joints)
        self._arrived = [False] * n  # a reading since the last frames, not yet a cycle's
        self._next_q = [0.0] * n
        self._collecting = False
        self._sent = False  # frames went out since the last begin_cycle

    @abstractmethod
    def poll(self) -> None:
        """Ask every drive for a reading without changing what it does."""

    @abstractmethod
    def _states(self) -> str:
        """Each drive's state as start-up errors name it."""

    def require_enabled(self, answered: bool, what: str) -> None:
        """After an enable exchange: every drive answered, ENABLED, none in fault."""
        if (
            not answered
            or self.drive_fault is not None
            or any(s is not DriveState.ENABLED for s in self.drive_state)
        ):
            why = self.drive_fault.text if self.drive_fault else self._states()
            raise StartupError(f"motors did not enter {what}: {why}")

    def frames_sent(self) -> None:
        """This cycle's frames are going out: readings from here on are the next cycle's."""
        self._collecting = False
        self._sent = True
        for j in range(self.n):
            self._arrived[j] = False

    def take_position(self, j: int, q: float) -> None:
        if self._collecting:
            self.q[j] = q
            if not self.fresh[j]:
                self.fresh[j] = True
                self._n_fresh += 1
        else:
            self._next_q[j] = q
            self._arrived[j] = True

    def begin_cycle(self, cycle: int) -> None:
        if not self._sent:
            self.poll()
        self._sent = False
        n_fresh = 0
        for j in range(self.n):
            got = self._arrived[j]
            self.fresh[j] = got
            if got:
                self.q[j] = self._next_q[j]
                n_fresh += 1
        self._n_fresh = n_fresh
        self._collecting = True
