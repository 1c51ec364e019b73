"""The joint-I/O boundary between the control loop and a rig's drives.

A profile turns "start cycle k", "collect positions", "apply these torques"
into frames of one protocol (the default protocol, CANopen CiA 402, ...). The
loop sees only this interface, so the same loop runs on the simulated rig and
on real drives. Shared bookkeeping (freshness, counters, events, drive faults)
lives here; profiles only encode and decode.
"""

from __future__ import annotations

import math
import time
import warnings
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import can

from ..config import Vec
from ..errors import BusError, ConfigError
from ..protocols.fixedpoint import TorqueField
from ..protocols.state import DriveState
from ..safety import FaultReason

if TYPE_CHECKING:
    from ..plugins import DriveContext

#: How long a send may wait for room in the interface's queue: a full queue is a failed
#: send (counted), never a blocked loop.
_SEND_TIMEOUT_S = 0.0005


@dataclass(frozen=True)
class DriveFault:
    joint: int
    node: int
    state: DriveState
    code: int
    text: str


@dataclass(frozen=True)
class BusFault:
    """Something on the bus that is not our drives answering us (another node, a second
    master): latched by :meth:`hil.safety.Safety.check_io` as ``reason``."""

    reason: FaultReason
    joint: int  # this profile's joint it concerns, -1 for none in particular
    text: str


@dataclass
class IOCounters:
    stale_frames: int = 0  # a position answering an older SYNC
    foreign_frames: int = 0  # ids that are not ours to read (29-bit ones too)
    bad_frames: int = 0  # ours, but undecodable
    error_frames: int = 0  # CAN error frames
    send_errors: int = 0
    rx_frames: int = 0
    master_frames: int = 0  # frames only a host sends (or RTRs on our ids): another master's
    conflicting_frames: int = 0  # a second, different position for a joint and cycle
    unacked_setpoints: int = 0  # set-points a drive reports it never received
    duplicate_frames: int = 0  # a reply identical to the one taken for its request: a copy
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        """Every counter by name, the profile's own (``extra``) among them."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        out.update(self.extra)
        return out


class JointIO(ABC):
    """Positions in, torques out, for ``n`` joints; never blocks past the deadline it is given."""

    #: When (``time.perf_counter``) the frames that the positions of the next collect
    #: answer went out, where that is not the cycle's :meth:`begin_cycle` (a polled drive
    #: answers the last torque command): no drive sampled them before. NaN: the SYNC.
    asked_at = math.nan

    def __init__(self, bus: can.BusABC, n: int, joints: Sequence[int] | None = None) -> None:
        self.bus = bus
        self.n = n
        #: The rig's joint index (0-based) of each of this profile's joints, for messages.
        self.joints = tuple(joints) if joints is not None else tuple(range(n))
        self.q = [0.0] * n
        #: Feedback beyond position where the profile measures it (None where it does not),
        #: each joint's latest: velocity (rad/s), torque (N m), temperature (°C). A
        #: profile's own lists are motor side; :class:`CompositeIO` gives them in joint space.
        self.dq: list[float] | None = None
        #: The largest |velocity| the profile's frames carry, per joint (None: no bound): a
        #: velocity reported at it may be larger.
        self.dq_limit: list[float] | None = None
        self.tau_meas: list[float] | None = None
        self.temp_c: list[float] | None = None
        self.fresh = [False] * n
        self.drive_state = [DriveState.BOOT] * n
        self.heard = [False] * n  # any heartbeat or state since start-up began
        self.counters = IOCounters()
        self.events: deque[tuple[str, str, str]] = deque(maxlen=256)
        self.drive_fault: DriveFault | None = None
        self.bus_fault: BusFault | None = None
        self.bus_off = False
        self._send_fail_run = 0
        self._n_fresh = 0  # joints with a position answering the current cycle

    def __init_subclass__(cls, **kw: object) -> None:
        """A profile written against API 0.x named its frame hook ``_dispatch``: still
        served, with a DeprecationWarning (it goes in API 2.0)."""
        super().__init_subclass__(**kw)
        old = cls.__dict__.get("_dispatch")
        if old is not None and "on_frame" not in cls.__dict__:
            warnings.warn(
                f"{cls.__qualname__}._dispatch is deprecated since hil API 1.0: name the "
                "frame hook on_frame",
                DeprecationWarning,
                stacklevel=2,
            )
            cls.on_frame = old  # type: ignore[method-assign]

    # ---------------------------------------------------------------- freshness
    @property
    def n_fresh(self) -> int:
        """Joints with a position answering the current cycle."""
        return self._n_fresh

    def mark_fresh(self, j: int) -> None:
        """Joint ``j``'s position answers the current cycle (:meth:`collect` waits for all)."""
        if not self.fresh[j]:
            self.fresh[j] = True
            self._n_fresh += 1

    def mark_stale(self) -> None:
        """A new cycle: no position answers it yet (a profile's :meth:`begin_cycle`)."""
        fresh = self.fresh
        for j in range(self.n):
            fresh[j] = False
        self._n_fresh = 0

    # ---------------------------------------------------------------- shared helpers
    def event(self, level: str, code: str, text: str) -> None:
        self.events.append((level, code, text))

    def report_drive_state(self, joint: int, node: int, state: DriveState, code: int) -> None:
        """Record a drive's state; FAULT or TIMEOUT becomes :attr:`drive_fault` (first wins)."""
        self.drive_state[joint] = state
        self.heard[joint] = True
        if state in (DriveState.FAULT, DriveState.TIMEOUT) and self.drive_fault is None:
            what = "timed out (its watchdog expired)" if state is DriveState.TIMEOUT else "faulted"
            self.drive_fault = DriveFault(
                joint,
                node,
                state,
                code,
                f"drive of {self.label(joint)} (node {node}) {what}, code {code:#06x}",
            )

    def report_bus_fault(self, reason: FaultReason, joint: int, code: str, text: str) -> None:
        """An attack or a second master seen on the bus (first wins; the loop's fault
        event says so); a warning event each time."""
        self.event("warning", code, text)
        if self.bus_fault is None:
            self.bus_fault = BusFault(reason, joint, text)

    def spoofed(self, joint: int, text: str) -> None:
        """A second, different reading for ``joint`` where its drive sends one."""
        self.counters.conflicting_frames += 1
        self.report_bus_fault(
            FaultReason.SPOOFED_FEEDBACK,
            joint,
            "spoofed_feedback",
            f"{text}: another node sends as the drive of {self.label(joint)}",
        )

    def foreign_master(self, msg: can.Message, name: str) -> None:
        """A frame only a host sends that this host did not, or an RTR on one of our ids
        (the protocol has none: someone asks our drives to talk): another master."""
        self.counters.master_frames += 1
        arb = msg.arbitration_id
        text = (
            f"remote frame (RTR) on {arb:#05x} ({name}): the protocol sends none"
            if msg.is_remote_frame
            else f"{name} frame {arb:#05x} that only a host sends, and this host did not"
        )
        self.report_bus_fault(
            FaultReason.FOREIGN_MASTER, -1, "foreign_master", text + ": another master on the bus"
        )

    def error_frame(self, msg: can.Message) -> None:
        self.counters.error_frames += 1
        if msg.arbitration_id & 0x40:  # CAN_ERR_BUSOFF (linux/can/error.h)
            self.bus_off = True
        self.event("warning", "can_error_frame", f"CAN error frame, class {msg.arbitration_id:#x}")

    def send(self, msg: can.Message) -> bool:
        """Send without blocking the loop; failures are counted, never raised per frame."""
        try:
            self.bus.send(msg, timeout=_SEND_TIMEOUT_S)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc)
            return False
        self._send_fail_run = 0
        return True

    def send_all(self, msgs: Sequence[can.Message]) -> None:
        """:meth:`send` for each of a cycle's frames, in one call."""
        send = self.bus.send
        for msg in msgs:
            try:
                send(msg, timeout=_SEND_TIMEOUT_S)
            except (can.CanError, OSError) as exc:
                self._send_failed(exc)
            else:
                self._send_fail_run = 0

    def _send_failed(self, exc: Exception) -> None:
        self.counters.send_errors += 1
        self._send_fail_run += 1
        if self._send_fail_run in (1, 100):
            self.event("error", "send_failed", f"CAN send failed: {exc}")

    @property
    def send_failing(self) -> int:
        return self._send_fail_run

    def clear_fault(self) -> None:
        self.drive_fault = None
        self.bus_fault = None
        self.bus_off = False

    def missing_joints(self) -> str:
        return ", ".join(self.label(i) for i, f in enumerate(self.fresh) if not f) or "none"

    def expect_lag(self, cycles: int) -> None:
        """The loop tolerates ``cycles`` cycles in a row without a position (the run's
        ``safety.stale_limit``): a profile that pairs replies by order expects the replies
        of that many given-up requests, late, rather than call them another node's."""
        del cycles  # a profile whose replies carry their cycle needs no such expectation

    def label(self, j: int) -> str:
        """``joint k`` as the rig numbers it (1-based), for this profile's joint ``j``."""
        return f"joint {self.joints[j] + 1}"

    def wait_until(self, pred: object, timeout_s: float) -> bool:
        """Receive and dispatch frames until ``pred()`` holds or ``timeout_s`` passes (start-up)."""
        assert callable(pred)
        end = time.monotonic() + timeout_s
        while not pred():
            remaining = end - time.monotonic()
            if remaining <= 0:
                return False
            self.receive(min(remaining, 0.05))
        return True

    # ---------------------------------------------------------------- the profile's part
    def receive(self, timeout_s: float) -> bool:
        """Dispatch at most one frame, waiting up to ``timeout_s``; True if one came."""
        msg = self.bus.recv(timeout=timeout_s)
        if msg is None:
            return False
        self.on_frame(msg)
        return True

    @abstractmethod
    def startup(self, timeout_s: float, enable: bool) -> None:
        """Wait for every drive and a valid position; enable them unless ``enable`` is False.

        Raises :class:`StartupError` naming the drive that is missing or not ready.
        """

    @abstractmethod
    def begin_cycle(self, cycle: int) -> None:
        """Send SYNC ``cycle`` and mark every position stale."""

    def collect(self, cycle: int, timeout_s: float) -> bool:
        """Receive until every joint has a position answering ``cycle``; False at the deadline."""
        perf = time.perf_counter
        end = perf() + timeout_s
        recv, dispatch, n = self.bus.recv, self.on_frame, self.n
        while self._n_fresh < n:
            # Past the deadline, frames already queued still count: a late wake-up of the
            # loop must not turn positions that did arrive in time into stale ones.
            left = end - perf()
            msg = recv(left if left > 0.0 else 0.0)
            if msg is None:
                return False
            dispatch(msg)
        return True

    @abstractmethod
    def on_frame(self, msg: can.Message) -> None:
        """Decode one received frame into the shared bookkeeping (a position answering the
        current cycle: :meth:`mark_fresh`)."""

    @abstractmethod
    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        """One torque set-point per joint, answering ``cycle``."""

    @abstractmethod
    def enable(self, timeout_s: float) -> None: ...

    @abstractmethod
    def disable(self, timeout_s: float) -> None:
        """Torque off on every drive; best effort, never raises on a dead bus."""

    @abstractmethod
    def reset(self, timeout_s: float) -> None:
        """Clear latched drive faults (the operator's explicit reset)."""

    def close(self) -> None:
        try:
            self.bus.shutdown()
        except (can.CanError, OSError) as exc:  # pragma: no cover - depends on the interface
            raise BusError(f"closing the CAN bus failed: {exc}") from None


def check_torque_range(
    path: object, tau_max: Vec, lsb: Sequence[float], what: Sequence[str], top: int
) -> None:
    """Refuse a torque scale whose field (``±top`` units of ``lsb``) cannot carry ``tau_max``.

    Beyond its range the wire would cap the torque silently (the log recording what was
    asked); a unit above ``tau_max`` would send every torque as 0 (toward zero).
    """
    for i, (tm, q, name) in enumerate(zip(tau_max, lsb, what)):
        if top * q < tm:
            raise ConfigError(
                f"{path}: {name}: the torque field reaches only ±{top * q:.4g} N m, below "
                f"safety.tau_max[{i}] = {tm:g} N m (it needs at least {tm / top:.3g} N m per unit)"
            )
        if q > tm:
            raise ConfigError(
                f"{path}: {name}: one unit is more than safety.tau_max[{i}] = {tm:g} N m, "
                "so every torque would go out as 0"
            )


INT32_MAX = 2**31 - 1


def check_position_range(ctx: DriveContext, counts_per_rev: int, key: str) -> None:
    """Every joint angle within the soft limits, as its motor's encoder reads it, must fit
    the int32 position field: beyond it the count wraps, and a position the host cannot
    trust starts no run (a 99999999999999 counts_per_rev once enabled the drives). And one
    count must be a smaller joint step than the jump check lets through in a cycle
    (``safety.max_speed_deg_s`` times the period): a reading that moves by one count would
    latch POSITION_JUMP (``counts_per_rev = 4`` settled, then latched)."""
    cfg, tr = ctx.cfg, ctx.cfg.transmissions()
    jump_deg = cfg.safety.max_speed_deg_s * cfg.run.period_s
    for j in ctx.joints:
        step_deg = 360.0 / (counts_per_rev * abs(tr.ratio[j]))
        if step_deg >= jump_deg:
            raise ConfigError(
                f"{cfg.path}: {key} = {counts_per_rev}: one count is {step_deg:.3g} deg of "
                f"joint {j + 1}, not under the jump limit of {jump_deg:.3g} deg a cycle "
                "(safety.max_speed_deg_s times run.period_s): a reading that moves by one "
                f"count would latch POSITION_JUMP; raise {key}"
            )
        for deg in cfg.safety.soft_limits_deg[j]:
            counts = abs(tr.motor_position(j, math.radians(deg))) * counts_per_rev / (2 * math.pi)
            if counts > INT32_MAX:
                raise ConfigError(
                    f"{cfg.path}: {key} = {counts_per_rev}: joint {j + 1} at its soft limit "
                    f"{deg:g} deg reads {counts:.3g} counts, beyond the int32 position field "
                    f"(±{INT32_MAX}); lower {key} or the soft limits"
                )


def check_motor_torque(
    ctx: DriveContext, fields: Sequence[TorqueField], models: Sequence[str]
) -> None:
    """``tau_max`` (motor units) within each motor's torque field ``±t_max``, and above ten
    of its steps nearest zero (a request/response motor's fixed-point torque field)."""
    for i, (tm, f, model) in enumerate(zip(ctx.tau_max, fields, models)):
        j, node = ctx.joints[i], ctx.section.node_ids[i]
        if tm > f.t_max:
            raise ConfigError(
                f"{ctx.cfg.path}: safety.tau_max[{j}] is {tm:.4g} N m at motor {node}, "
                f"beyond the {model}'s ±{f.t_max:g} N m (lower tau_max or gear it)"
            )
        if tm < 10 * f.floor:
            raise ConfigError(
                f"{ctx.cfg.path}: safety.tau_max[{j}] is {tm:.4g} N m at motor {node}, under "
                f"ten steps of the {model}'s {f.bits}-bit torque field ({f.floor:.3g} N m each)"
            )
