"""The fixed-rate control loop: SYNC, collect, compute, clamp, send, record.

Runs in its own thread (the caller's main thread does the UI and signals).
Time slots are on absolute deadlines ``t0 + k T_s``: the loop sleeps, then
spins the last part; a slot whose start was missed is counted and skipped,
never caught up in a burst. The cycle counter is the slot number, so a
skipped slot shows on the wire too. Nothing in a cycle allocates beyond a few
floats, blocks past the cycle's receive deadline, or holds the GIL for long:
records go to a shared-memory ring read by another process.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .clock import Clock
from .controllers import Controller
from .drives.base import JointIO
from .record import LoopState, RecordLayout, RecordRing
from .safety import FaultReason, Safety
from .settling import SettleTracker

_NAN = float("nan")  # a joint whose drive does not measure a feedback field

EventSink = Callable[[float, str, str, str], None]


@dataclass(frozen=True)
class LoopTiming:
    period_s: float
    rx_deadline_fraction: float = 0.6  # positions must arrive this far into the period
    lockstep: bool = False
    lockstep_rx_timeout_s: float = 0.25
    shutdown_timeout_s: float = 0.5
    exit_on_fault: bool = True
    dry_run: bool = False
    record_wait_s: float = 10.0  # lockstep: how long a full ring may go unread (then LogError)


@dataclass
class LoopStats:
    """What the loop measured; read by the UI thread while it runs (plain attributes)."""

    cycles: int = 0
    missed: int = 0  # slots skipped plus cycles that ended after their slot
    late_wakes: int = 0  # wake-ups a period or more late (each skips one or more slots)
    overruns: int = 0  # cycles that ended after their slot
    stale_cycles: int = 0
    clamp_events: int = 0
    max_abs_u: list[float] = field(default_factory=list)
    min_margin: list[float] = field(default_factory=list)
    #: Every cycle's settling, as :mod:`hil.settling` defines it (what the summary says).
    settle: SettleTracker = field(default_factory=SettleTracker)
    t: float = 0.0
    state: LoopState = LoopState.STARTING
    fault: str = ""
    fault_reason: FaultReason = FaultReason.NONE
    fault_cycle: int = -1
    cpu_s: float = 0.0  # CPU time of the loop thread
    lateness_us: Any = None  # array('d') ring of the last N cycles
    latency_us: Any = None  # SYNC sent -> last torque frame sent
    compute_us: Any = None
    host_us: Any = None  # SYNC sent -> record written, less the inline drives' time (optional)
    busy_s: float = 0.0  # with host_us: the cycles' work, SYNC sent -> record written, drives in

    @property
    def last_unsettled_s(self) -> float:
        """Time of the last cycle that did not count toward settling (-1: none yet)."""
        t = self.settle.last_out_t
        return -1.0 if t is None else t


def _asked(asked_at: float, t_sync: float) -> float:
    """When this cycle's positions were asked for: a polled drive's last request
    (``JointIO.asked_at``), else (NaN) the SYNC; the earlier where both are."""
    return asked_at if asked_at < t_sync else t_sync


def percentiles(values: Any, n: int) -> dict[str, float]:
    """Nearest-rank percentiles of the first ``n`` samples of one of :class:`LoopStats`' rings."""
    data = sorted(abs(v) for v in values[:n]) or [0.0]

    def q(p: float) -> float:
        return float(data[min(len(data) - 1, int(p * len(data)))])

    return {"p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": float(data[-1])}


def _state_list(controller: Controller, name: str, width: int) -> list[float]:
    """A declared state field's list, checked once: the record copies it whole each cycle."""
    values = getattr(controller, name)
    if not isinstance(values, list) or len(values) != width:
        raise TypeError(
            f"controller {controller.name!r}: state field {name!r} must be a list of {width} "
            f"floats (state_layout()), got {values!r:.60}"
        )
    return values


class ControlLoop:
    def __init__(
        self,
        controller: Controller,
        io: JointIO,
        safety: Safety,
        clock: Clock,
        timing: LoopTiming,
        torque_bounds: tuple[float, ...],
        ring: RecordRing | None = None,
        on_event: EventSink | None = None,
        history: int = 1 << 16,
    ) -> None:
        self.controller = controller
        self.io = io
        self.safety = safety
        self.clock = clock
        self.timing = timing
        self.n = controller.n
        self.torque_bounds = list(torque_bounds)
        self.ring = ring
        self._on_event = on_event
        # the ring's layout, when there is one, says which feedback fields are recorded
        self.layout = RecordLayout(
            controller.n,
            controller.p,
            controller.state_layout(),
            ring.layout.feedback if ring is not None else (),
        )
        if ring is not None and ring.layout.fields() != self.layout.fields():
            raise ValueError(
                f"the record ring's rows ({ring.layout.fields()}) are not this loop's "
                f"({self.layout.fields()}): make its RecordLayout from this controller"
            )
        self._off = self.layout.offsets
        # (offset in a row, the controller's list) of each declared state field
        self._state_slots = tuple(
            (self._off[name][0], _state_list(controller, name, width))
            for name, width in self.layout.state
        )
        # the record row's per-cycle fields: offsets looked up once, not per cycle
        head = ("t", "cycle", "stamp_s", "stamp_ns", "q", "q_d", "u", "tau", "clamped", "margin")
        self._row_head = tuple(self._off[k][0] for k in head)
        self._row_tail = tuple(
            self._off[k][0]
            for k in ("lateness_us", "compute_us", "rx_wait_us", "missed", "stale", "state")
        )
        self._feedback_slots = tuple((self._off[k][0], k) for k in self.layout.feedback)
        # A cycle's row is put together here, then written to the ring in one conversion.
        self._row = [0.0] * self.layout.width
        self._no_feedback = [_NAN] * self.n
        self.tau = [0.0] * self.n
        self.velocity = [0.0] * self.n
        self._q_last = [0.0] * self.n
        self.stats = LoopStats(max_abs_u=[0.0] * self.n, min_margin=list(torque_bounds))
        self.history = history
        self.stats.lateness_us = array("d", bytes(8 * history))
        self.stats.latency_us = array("d", bytes(8 * history))
        self.stats.compute_us = array("d", bytes(8 * history))
        self.events: deque[tuple[float, str, str, str]] = deque(maxlen=1024)
        self._stop = threading.Event()
        self._reset_requested = threading.Event()
        self._disabled_after_fault = False
        self._next_slot = 0  # the slot after the last one begun: the shutdown's zero cycle
        self._last_event_t: dict[str, float] = {}
        #: Seconds spent so far in inline simulated drives (:func:`hil.inproc.handler_seconds`);
        #: with ``stats.host_us`` set, each cycle's host path is timed without them.
        self.drive_seconds: Callable[[], float] | None = None

    # ---------------------------------------------------------------- control from outside
    def stop(self) -> None:
        self._stop.set()

    def request_reset(self) -> None:
        """The operator's explicit reset: clear latched faults and re-enable (next cycle)."""
        self._reset_requested.set()

    def event(self, t: float, level: str, code: str, text: str, every_s: float = 0.0) -> None:
        """Queue an event for the UI and the log; ``every_s`` rate-limits a recurring code."""
        if every_s:
            last = self._last_event_t.get(code)
            if last is not None and t - last < every_s:
                return
            self._last_event_t[code] = t
        self.events.append((t, level, code, text))
        if self._on_event is not None:
            self._on_event(t, level, code, text)

    # ---------------------------------------------------------------- the cycle
    def _trip(self, reason: FaultReason, text: str, t: float, cycle: int) -> None:
        self.safety.trip(reason, text)
        self._report_fault(t, cycle)

    def _report_fault(self, t: float, cycle: int) -> None:
        """Publish a newly latched fault once: stats, state, event."""
        s = self.safety
        if not s.faulted or self.stats.fault:
            return
        self.stats.fault = s.detail
        self.stats.fault_reason = s.reason
        self.stats.fault_cycle = cycle
        self.stats.state = LoopState.FAULT
        self.event(t, "error", f"fault_{s.reason.name.lower()}", s.detail)

    def _record(
        self,
        t: float,
        cycle: int,
        stamp_ns: int,
        u: list[float],
        lateness_us: float,
        compute_us: float,
        rx_us: float,
        missed: int,
        stale: int,
    ) -> None:
        ring = self.ring
        if ring is None:
            return
        base = ring.claim_wait(self.timing.record_wait_s) if self.timing.lockstep else ring.claim()
        if base < 0:
            return
        row, n = self._row, self.n
        o_t, o_cyc, o_s, o_ns, o_q, o_qd, o_u, o_tau, o_cl, o_m = self._row_head
        row[o_t] = t
        row[o_cyc] = cycle
        row[o_s] = stamp_ns // 1_000_000_000
        row[o_ns] = stamp_ns % 1_000_000_000
        # Slices of lists n long: the row keeps its width (each source is n wide).
        row[o_q : o_q + n] = self.io.q
        row[o_qd : o_qd + n] = self.controller.q_d
        row[o_u : o_u + n] = u
        row[o_tau : o_tau + n] = self.tau
        row[o_cl : o_cl + n] = self.safety.clamped  # bools, stored as 1.0 / 0.0
        bounds = self.torque_bounds
        for i in range(n):
            row[o_m + i] = bounds[i] - abs(u[i])
        for o, values in self._state_slots:
            row[o : o + len(values)] = values
        for o, name in self._feedback_slots:
            fb = getattr(self.io, name)
            row[o : o + n] = fb if fb is not None else self._no_feedback
        o_late, o_comp, o_rx, o_missed, o_stale, o_state = self._row_tail
        row[o_late] = lateness_us
        row[o_comp] = compute_us
        row[o_rx] = rx_us
        row[o_missed] = missed
        row[o_stale] = stale
        row[o_state] = self.stats.state
        ring.write(base, row)
        ring.publish()

    def _handle_reset(self, t: float) -> None:
        self._reset_requested.clear()
        io = self.io
        try:
            io.reset(self.timing.shutdown_timeout_s * 4)
            if not self.timing.dry_run:
                io.enable(self.timing.shutdown_timeout_s * 4)
        except Exception as exc:  # a failed reset leaves the fault latched
            self.event(t, "error", "reset_failed", f"reset failed: {exc}")
            return
        self.safety.reset()
        self._disabled_after_fault = False
        self.stats.fault = ""
        self.stats.fault_reason = FaultReason.NONE
        self.stats.state = LoopState.DRY_RUN if self.timing.dry_run else LoopState.RUNNING
        self.event(t, "info", "reset", "fault reset by the operator; drives re-enabled")

    def run(self, duration_s: float | None = None) -> LoopStats:
        """Run until :meth:`stop`, the duration, or (with ``exit_on_fault``) a fault."""
        tm = self.timing
        Ts = tm.period_s
        clock, io, safety, ctrl, stats = (
            self.clock,
            self.io,
            self.safety,
            self.controller,
            self.stats,
        )
        n = self.n
        tau = self.tau
        zero_u = [0.0] * n
        lat, latency, comp = stats.lateness_us, stats.latency_us, stats.compute_us
        hist = self.history
        drive_s = self.drive_seconds if stats.host_us is not None else None
        host = stats.host_us
        d0 = 0.0
        end_slot = math.inf if duration_s is None else round(duration_s / Ts)
        stats.state = LoopState.DRY_RUN if tm.dry_run else LoopState.RUNNING
        perf = time.perf_counter
        wall_ns = time.time_ns
        cpu0 = time.thread_time()
        slot = 0
        t0 = clock.now()
        # Where every drive reports its velocity with its position, the energy balance takes
        # it (a composite's joint whose profile measures none is NaN throughout).
        dq = io.dq if io.dq is not None and all(v == v for v in io.dq) else None
        if dq is not None and safety.energy is not None:
            safety.energy.dq_limit = io.dq_limit
        self.event(
            0.0,
            "info",
            "start",
            f"loop started at {1 / Ts:g} Hz"
            + (" (dry run: drives disabled, no torque)" if tm.dry_run else ""),
        )
        q_last, q_prev = self._q_last, [0.0] * n
        fresh_samples = 0
        settle = stats.settle
        while not self._stop.is_set() and slot < end_slot:
            target = t0 + slot * Ts
            clock.sleep_until(target)  # a ManualClock (lockstep) just jumps there
            now = clock.now()
            late = now - target
            missed_now = 0
            if late >= Ts:  # this slot's start was missed: skip to the current one
                skipped = int(late // Ts)
                stats.late_wakes += 1
                slot += skipped
                missed_now = skipped
                stats.missed += skipped
                target = t0 + slot * Ts
                late = now - target
                if slot >= end_slot:
                    break
            safety.check_overrun(missed_now > 0)
            self._next_slot = slot + 1
            sent = False  # this cycle's torques (the fault path sends them before DISABLE)
            t = slot * Ts
            if self._reset_requested.is_set():
                self._handle_reset(t)
            t_sync = perf()
            if drive_s is not None:
                d0 = drive_s()
            t_sample = clock.now() - t0  # the drives sample on this SYNC
            stamp = wall_ns()  # and the log says when, on the host's wall clock
            io.begin_cycle(slot)
            if tm.lockstep:
                rx_timeout = tm.lockstep_rx_timeout_s
            else:
                rx_timeout = target + tm.rx_deadline_fraction * Ts - clock.now()
            all_fresh = io.collect(slot, rx_timeout)
            t_rx = perf()
            if not all_fresh:
                stats.stale_cycles += 1
            safety.check_feedback(
                io.q,
                all_fresh,
                io.missing_joints() if not all_fresh else "",
                slot,
                t_sample,
                None if tm.lockstep else (_asked(io.asked_at, t_sync), t_rx),
                dq,
            )
            if all_fresh:  # the last two fresh samples: the fault reaction's velocity
                q_prev[:] = q_last
                q_last[:] = io.q
                fresh_samples += 1
            safety.check_io(io, tm.dry_run)
            if safety.faulted:
                self._report_fault(t, slot)
            while io.events:
                level, code, text = io.events.popleft()
                self.event(t, level, code, text, every_s=1.0)
            if not safety.faulted:
                u = ctrl.step(io.q)
                if not ctrl.is_finite():
                    self._trip(
                        FaultReason.CONTROLLER_STATE,
                        "controller state is not finite (q_c, phi_c, theta_hat or u)",
                        t,
                        slot,
                    )
                    u = zero_u
                if tm.dry_run:
                    for i in range(n):
                        tau[i] = 0.0
                else:
                    safety.clamp_into(u, tau)
                    if safety.faulted:
                        self._report_fault(t, slot)
            else:
                u = zero_u
                if all_fresh and fresh_samples >= 2:
                    vel = self.velocity
                    for i in range(n):
                        vel[i] = (q_last[i] - q_prev[i]) / Ts
                active = safety.reaction_into(self.velocity if all_fresh else None, tau)
                if not active and not self._disabled_after_fault:
                    # This cycle's zero torques go out before DISABLE: a drive that misses
                    # the DISABLE holds zero until its watchdog, not the reaction's last.
                    if not tm.dry_run:
                        io.send_torques(tau, slot)
                    io.disable(0.0)
                    self._disabled_after_fault = True
                    self.event(
                        t,
                        "warning",
                        "drives_disabled",
                        f"fault reaction over; drives disabled ({safety.detail})",
                    )
                    if tm.exit_on_fault:
                        # The zero torques before DISABLE are this cycle's: timed and logged
                        # as every cycle is.
                        h, t_done = stats.cycles % hist, perf()
                        lat[h], latency[h] = late * 1e6, (t_done - t_sync) * 1e6
                        comp[h] = (t_done - t_rx) * 1e6
                        settle.update(t, io.q, ctrl.q_d, stats.state, all_fresh)
                        self._record(
                            t, slot, stamp, u, lat[h], comp[h], (t_rx - t_sync) * 1e6,
                            missed_now, 0 if all_fresh else 1,
                        )  # fmt: skip
                        stats.cycles += 1
                        stats.t = t  # the stop event comes after this cycle's, not before
                        break
                    sent = True
            if not tm.dry_run and not sent:
                io.send_torques(tau, slot)
            t_done = perf()
            if not tm.lockstep and clock.now() > target + Ts:
                stats.missed += 1
                stats.overruns += 1
                missed_now += 1
            h = stats.cycles % hist
            lat_us = late * 1e6
            comp_us = (t_done - t_rx) * 1e6
            lat[h] = lat_us
            latency[h] = (t_done - t_sync) * 1e6
            comp[h] = comp_us
            # every recorded cycle, as the log has it (the state the record carries)
            settle.update(t, io.q, ctrl.q_d, stats.state, all_fresh)
            max_u, margin, bounds = stats.max_abs_u, stats.min_margin, self.torque_bounds
            for i in range(n):
                a = abs(u[i])
                if a > max_u[i]:  # min(b - |u|) is b - max|u|: b - a falls as a grows
                    max_u[i] = a
                    margin[i] = bounds[i] - a
            stats.clamp_events = safety.clamp_events
            self._record(
                t,
                slot,
                stamp,
                u,
                lat_us,
                comp_us,
                (t_rx - t_sync) * 1e6,
                missed_now,
                0 if all_fresh else 1,
            )
            if drive_s is not None:
                span = perf() - t_sync
                stats.busy_s += span
                host[h] = (span - (drive_s() - d0)) * 1e6
            stats.cycles += 1
            stats.t = t
            slot += 1
        stats.cpu_s = time.thread_time() - cpu0
        return stats

    def shutdown(self) -> None:
        """Zero torque, then disable the drives; best effort on a dead bus.

        The zero torques go out in a cycle of their own (a new SYNC: a second, different
        set-point for the last cycle is a conflict to a drive), so the last set-point each
        drive holds is zero: a drive that misses the DISABLE holds no torque until its
        watchdog. Like any cycle it first reads the answers to the last one (a polled drive's
        reply to the last request; a period at most), so that none is given up as lost. Not
        after a fault reaction's DISABLE (zeros went out before it) or in a dry run (no
        torque was ever sent).
        """
        self.stats.state = LoopState.STOPPING
        for i in range(self.n):
            self.tau[i] = 0.0
        try:
            if not self.timing.dry_run and not self._disabled_after_fault:
                with contextlib.suppress(Exception):  # the DISABLE goes out whatever happens
                    tm = self.timing
                    wait = (
                        tm.lockstep_rx_timeout_s
                        if tm.lockstep
                        else tm.rx_deadline_fraction * tm.period_s
                    )
                    self.io.begin_cycle(self._next_slot)
                    self.io.collect(self._next_slot, wait)
                    self.io.send_torques(self.tau, self._next_slot)
            self.io.disable(self.timing.shutdown_timeout_s)  # the drives zero their torque
        finally:
            self.stats.state = LoopState.STOPPED
            self.event(
                self.stats.t,
                "info",
                "stop",
                f"stopped after {self.stats.cycles} cycles; drives disabled",
            )
