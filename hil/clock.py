"""Injected time, so the loop, the watchdogs and replay run the same in tests and on a rig.

:class:`MonotonicClock` sleeps then spins to an absolute deadline (the OS wakes
us late by up to a scheduler tick; the spin takes up the last ``spin_s``).
:class:`ManualClock` only moves when told: lockstep runs and unit tests are
deterministic and as fast as the CPU allows.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod


class Clock(ABC):
    @abstractmethod
    def now(self) -> float:
        """Seconds on a monotonic time base."""

    @abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return at (or as soon as possible after) time ``t``."""


class MonotonicClock(Clock):
    def __init__(self, spin_s: float = 200e-6) -> None:
        self.spin_s = spin_s

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t:
            pass


class ManualClock(Clock):
    def __init__(self, start: float = 0.0) -> None:
        self.t = start

    def now(self) -> float:
        return self.t

    def sleep_until(self, t: float) -> None:
        if t > self.t:
            self.t = t

    def advance(self, dt: float) -> None:
        self.t += dt
