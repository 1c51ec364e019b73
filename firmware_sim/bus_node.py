"""What every simulated drive node does with its bus, whatever protocol it speaks.

A node either serves the bus from its own thread (:meth:`BusNode.run`: real time,
or lockstep across threads or processes) or is attached inline to a
``hil_inproc`` bus (:meth:`BusNode.attach_inline`: lockstep in one thread). Both
call the protocol's :meth:`handle` for each frame and :meth:`timers` after it,
told whether the frame was the host's (:meth:`from_host`): only those show that a
lockstep host is alive, not the frames of other devices on the bus.
"""

from __future__ import annotations

import enum
import math
import threading
import time
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import can

from .plant import Plant

if TYPE_CHECKING:
    from hil.plugins import DriveContext

_N = TypeVar("_N", bound="BusNode")


class TimeMode(enum.Enum):
    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


@dataclass(frozen=True)
class NodeTiming:
    """A twin's time base and timeouts, the same for every protocol: from ``[run]`` and
    ``[sim]`` (:meth:`from_sim`), or by hand in tests."""

    period_s: float
    mode: TimeMode
    silence_timeout_s: float = 1.0
    watchdog_s: float = 0.02  # the drives' command watchdog (or CAN timeout)
    heartbeat_period_s: float = 0.1

    @classmethod
    def from_sim(cls, ctx: DriveContext, lockstep: bool) -> NodeTiming:
        sim = ctx.cfg.sim
        return cls(
            period_s=ctx.cfg.run.period_s,
            mode=TimeMode.LOCKSTEP if lockstep else TimeMode.REALTIME,
            silence_timeout_s=sim.silence_timeout_s,
            watchdog_s=sim.watchdog_timeout_s,
            heartbeat_period_s=sim.heartbeat_period_s,
        )


#: The hooks and services API 0.x named with an underscore: a twin that still defines
#: or calls one gets a DeprecationWarning (they go in API 2.0).
_RENAMED = {
    "_integrate_to": "integrate_to", "_advance_realtime": "advance_realtime",
    "_watchdogs": "watchdogs", "_expire": "expire", "_from_host": "from_host",
}  # fmt: skip


class BusNode(ABC):
    """Bus service and time base shared by the simulated drive nodes.

    Lockstep time is the simulated seconds the SYNCs advanced; real time is wall-clock
    seconds since the node started, over which the plant is integrated.
    """

    def __init__(self, bus: can.BusABC, plant: Plant, timing: NodeTiming) -> None:
        self.bus = bus
        self.plant = plant
        self.period_s = timing.period_s  # attributes of their own: read on every frame
        self.mode = timing.mode
        self.silence_timeout_s = timing.silence_timeout_s
        self.watchdog_s = timing.watchdog_s
        self.heartbeat_period_s = timing.heartbeat_period_s
        self._sim_time = 0.0
        self._wall_t0 = time.monotonic()
        self._wall_last_rx = self._wall_t0
        self._hb_wall = 0.0  # the next periodic heartbeat, in wall time ...
        self._hb_node = 0.0  # ... and node time: a lockstep node also reports when idle
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.bad_rx = 0  # receive errors reported by the bus itself

    @classmethod
    def from_sim(
        cls: type[_N], ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool,
        *args: Any, **kw: Any,
    ) -> _N:  # fmt: skip
        """The twin of one drive group (``DriveProfile.sim_node``), timed by ``[run]`` and
        ``[sim]``: a twin's constructor takes the keywords ``plant`` and ``timing`` (a
        :class:`NodeTiming`); ``args`` and ``kw`` are its own."""
        make: Callable[..., _N] = cls  # each twin's own signature, not the base's
        return make(bus, *args, plant=plant, timing=NodeTiming.from_sim(ctx, lockstep), **kw)

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        for old, new in _RENAMED.items():
            fn = cls.__dict__.get(old)
            if fn is not None and new not in cls.__dict__:
                warnings.warn(
                    f"{cls.__qualname__}.{old} is deprecated since hil API 1.0: name it {new}",
                    DeprecationWarning,
                    stacklevel=2,
                )
                setattr(cls, new, fn)

    def __getattr__(self, name: str) -> Any:
        new = _RENAMED.get(name)
        if new is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        warnings.warn(
            f"BusNode.{name} is deprecated since hil API 1.0: call {new}",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(self, new)

    def step_lockstep(self, dt: float | None = None) -> None:
        """Lockstep: the plant and the drives' time ``dt`` on (one period by default), as
        the frame that starts a period does on the protocol's own clock."""
        dt = self.period_s if dt is None else dt
        self.plant.advance(dt)
        self._sim_time += dt

    def share_time(self, owner: BusNode) -> None:
        """Run on ``owner``'s wall-clock base: nodes sharing a plant share its time."""
        self._wall_t0 = owner._wall_t0
        self._wall_last_rx = owner._wall_last_rx

    def now(self) -> float:
        """The drives' time base: simulated seconds in lockstep, wall seconds in real time."""
        if self.mode is TimeMode.LOCKSTEP:
            return self._sim_time
        return time.monotonic() - self._wall_t0

    def integrate_to(self, t: float) -> None:
        """Advance the plant to node time ``t`` with the held torque.

        The step is at most ``period / substeps``, as in lockstep; the short spans between
        a SYNC and the torque frames that answer it take one RK4 step, not a period's worth.
        """
        dt = t - self.plant.time
        if dt > 1e-9:
            self.plant.advance(dt, math.ceil(dt * self.plant.substeps / self.period_s - 1e-9))

    def host_silent(self, wall: float, received: bool) -> bool:
        """Note a host frame's arrival; True once a lockstep host has sent nothing for
        ``silence_timeout_s`` of wall time (it vanished: lockstep time stands still, wall
        time does not), the twin's cue to act as its watchdog would."""
        if received:
            self._wall_last_rx = wall
            return False
        return self.mode is TimeMode.LOCKSTEP and wall - self._wall_last_rx > self.silence_timeout_s

    def schedule_heartbeat(self, wall: float | None = None) -> None:
        """The next periodic heartbeat one period from now, in node and wall time."""
        self._hb_wall = (time.monotonic() if wall is None else wall) + self.heartbeat_period_s
        self._hb_node = self.now() + self.heartbeat_period_s

    def heartbeat_due(self, wall: float) -> bool:
        """Whether a heartbeat period passed in node or wall time; the next one is scheduled
        before the caller sends (an inline send may re-enter)."""
        if wall >= self._hb_wall or self.now() >= self._hb_node:
            self.schedule_heartbeat(wall)
            return True
        return False

    def watchdogs(self) -> Iterable[tuple[float, Any]]:
        """``(deadline, drive)`` of each drive whose watchdog runs (node time; NaN: none)."""
        return ()

    def expire(self, drive: Any, deadline: float) -> None:
        """``drive``'s watchdog expired at ``deadline``: what its firmware then does."""
        raise NotImplementedError(f"{type(self).__name__} reports watchdogs: it must expire them")

    def advance_realtime(self) -> None:
        """Integrate up to now; a watchdog that expired meanwhile cuts its torque at its
        deadline, as a drive checking on its own clock would have, not when we look."""
        now = self.now()
        while True:
            live = [(t, d) for t, d in self.watchdogs() if t == t]
            deadline = min((t for t, _ in live), default=now)
            self.integrate_to(min(now, deadline))
            if deadline >= now:
                return
            for t, d in live:
                if t <= deadline:
                    self.expire(d, deadline)

    @abstractmethod
    def boot(self) -> None:
        """Power-up: states, first heartbeats."""

    @abstractmethod
    def handle(self, msg: can.Message) -> None:
        """One received frame."""

    def from_host(self, msg: can.Message) -> bool:
        """Whether ``msg`` is one the host sends to these drives: another twin's heartbeats
        or replies on a shared bus go on when the host is gone. Without this a twin takes
        every frame for the host's."""
        return True

    @abstractmethod
    def timers(self, wall: float, received: bool) -> None:
        """Watchdogs and heartbeats, after each frame or receive timeout; ``received``: the
        frame was the host's (:meth:`from_host`)."""

    @abstractmethod
    def poll_s(self) -> float:
        """How long :meth:`run` may block on the bus between timer checks."""

    def stop(self) -> None:
        """Stop serving; from another thread, return once :meth:`start_thread`'s thread has
        ended, so no frame is answered after (a test's "the twin is silent from here")."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(10.0)  # bounded: a wedged twin must not hang its host

    def run(self) -> None:
        """Serve the bus until :meth:`stop`; heartbeats keep going while the host is silent."""
        self.boot()
        poll = self.poll_s()
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=poll)
            except can.CanError:
                self.bad_rx += 1
                continue
            if msg is not None:
                self.handle(msg)
            self.timers(time.monotonic(), msg is not None and self.from_host(msg))

    def attach_inline(self) -> None:
        """Serve frames in the sender's thread (lockstep on ``hil_inproc``): no thread at all."""
        bus: Any = self.bus
        self.boot()

        def on_frame(msg: can.Message) -> None:
            self.handle(msg)
            self.timers(time.monotonic(), self.from_host(msg))

        bus.handler = on_frame

    def start_thread(self) -> threading.Thread:
        t = threading.Thread(
            target=self.run, name=f"firmware-sim-{type(self).__name__}", daemon=True
        )
        self._thread = t
        t.start()
        return t
