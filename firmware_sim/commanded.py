"""Twins of request/response motors (MIT, Robstride): commands that lapse without frames.

Such a motor holds its last command until its own CAN timeout cuts it; there is no SYNC
to pace time. In real time the plant is integrated to each frame's arrival and a motor
whose timeout falls in between is cut exactly there; in lockstep, where time stands
still while the host is silent, a host silent for ``silence_timeout_s`` of wall time
cuts every armed motor (the host vanished).
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Iterable
from typing import Any

from .bus_node import BusNode, TimeMode


def impedance(
    kp: float, p_des: float, p: float, kd: float, v_des: float, v: float, t_ff: float, lim: float
) -> float:
    """Both protocols' command law, ``kp (p_des − p) + kd (v_des − v) + t_ff``, within ±lim."""
    t = kp * (p_des - p) + kd * (v_des - v) + t_ff
    return lim if t > lim else (-lim if t < -lim else t)


class CommandedNode(BusNode):
    """The CAN timeout (``watchdog_s``) of each armed motor, as :class:`BusNode` watchdogs."""

    motors: list[Any]  # each with ``last_rx`` (node time) and ``timed_out``

    @abstractmethod
    def _armed(self, m: Any) -> bool:
        """``m`` obeys a command that its CAN timeout would cut."""

    @abstractmethod
    def _time_out(self, m: Any) -> None:
        """The motor's own reaction to its CAN timeout."""

    @abstractmethod
    def _apply(self) -> None:
        """Every motor's torque onto the plant."""

    def boot(self) -> None:
        for m in self.motors:
            m.last_rx = self.now()

    def watchdogs(self) -> Iterable[tuple[float, Any]]:
        return ((m.last_rx + self.watchdog_s, m) for m in self.motors if self._armed(m))

    def expire(self, drive: Any, deadline: float) -> None:
        self._time_out(drive)
        self._apply()

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for m in self.motors:
                if self._armed(m):
                    self._time_out(m)
            self._apply()
        if self.mode is TimeMode.REALTIME and not received:
            self.advance_realtime()

    def poll_s(self) -> float:
        return min(0.05, self.watchdog_s / 4)
