"""What "settled" means, once: the run summary, ``hil replay`` and the trajectory summary
all use this module, so they cannot disagree on the same run.

A cycle *counts* when the loop was RUNNING on it, every joint's feedback was fresh, and
every ``|q_i − q_di| <= band`` (a NaN is outside). A run has **settled at** ``t_s`` when
every cycle from the one at ``t_s`` to the run's last counts and the one before it (if
any) did not; a run whose last cycle does not count has **never** settled. So a run that
ended with a fault latched (its last cycles are FAULT) never reports settled, nor does
one whose feedback went stale at the end, whatever position it last held.

The loop feeds its cycles to a :class:`SettleTracker` as it runs
(:class:`hil.loop.LoopStats`); ``hil replay`` feeds the logged cycles, with the state and
staleness the loop recorded for each, to another. :func:`settle_line` and
:func:`final_error_line` word the result the same for both; the run's end (a fault
latched at the end, a stop before the configured duration) comes from
:func:`stopped_early` and the last cycle's state, which the log holds too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from .record import LoopState

#: The band of the settle time (the paper's 1°), in degrees and radians.
SETTLE_BAND_DEG = 1.0
SETTLE_BAND_RAD = math.radians(SETTLE_BAND_DEG)

#: A run whose last cycle is this many slots or fewer short of its configured duration
#: reached it: a real-time loop that wakes late at the end skips its last slots.
END_SLACK_CYCLES = 8


class SettleTracker:
    """The settling bookkeeping of one run, fed one cycle at a time (no allocation after
    the first cycle, so the control loop can call it every cycle)."""

    __slots__ = (
        "band",
        "cycles",
        "fault_t",
        "final_err",
        "first_t",
        "last_fresh",
        "last_fresh_t",
        "last_inside",
        "last_out_t",
        "last_state",
        "last_t",
        "since",
    )

    def __init__(self, band: float = SETTLE_BAND_RAD) -> None:
        self.band = band
        self.cycles = 0
        self.first_t = math.nan
        self.last_t = math.nan
        self.since: float | None = None  # the first cycle of the trailing run that counts
        self.last_out_t: float | None = None  # the last cycle that did not count
        self.last_fresh_t: float | None = None  # the last cycle with every joint fresh
        self.fault_t: float | None = None  # the first cycle of the trailing FAULT cycles
        self.last_state: LoopState | None = None
        self.last_fresh = False
        self.last_inside = False
        self.final_err: list[float] = []  # q − q_d of the last cycle, rad

    def update(
        self,
        t: float,
        q: Sequence[float],
        q_d: Sequence[float],
        state: LoopState | None,
        fresh: bool,
    ) -> None:
        """One cycle at ``t``: its positions, targets, the loop's state (None: unknown)
        and whether every joint's feedback was fresh."""
        err = self.final_err
        n = len(q)
        if len(err) != n:
            err[:] = [0.0] * n
        band = self.band
        inside = True
        for i in range(n):
            e = q[i] - q_d[i]
            err[i] = e
            if not abs(e) <= band:  # NaN is outside
                inside = False
        if self.cycles == 0:
            self.first_t = t
        self.cycles += 1
        self.last_t = t
        self.last_state, self.last_fresh, self.last_inside = state, fresh, inside
        if fresh:
            self.last_fresh_t = t
        if state is LoopState.FAULT:
            if self.fault_t is None:
                self.fault_t = t
        else:
            self.fault_t = None
        if inside and fresh and state is LoopState.RUNNING:
            if self.since is None:
                self.since = t
        else:
            self.since = None
            self.last_out_t = t

    @property
    def settle_time_s(self) -> float | None:
        """When the run settled (see the module), or None: it never did."""
        return self.since

    @property
    def faulted_at_end(self) -> bool:
        return self.last_state is LoopState.FAULT


def stopped_early(last_cycle: int, period_s: float, duration_s: float) -> bool:
    """Whether a run whose last cycle (slot number; -1: none) is ``last_cycle`` ended
    before its configured duration (0: until stopped, which is always a stop)."""
    if duration_s <= 0:
        return True
    return last_cycle + 1 + END_SLACK_CYCLES < round(duration_s / period_s)


def settle_line(
    tr: SettleTracker,
    *,
    fault_reason: str = "",
    stopped_early: bool = False,
    band_deg: float = SETTLE_BAND_DEG,
) -> str:
    """The summary's settling sentence. ``fault_reason`` names the fault latched at the
    end (the tracker tells whether there is one); ``stopped_early``: the run ended before
    its duration (:func:`stopped_early`), by a signal or a stop request."""
    head = f"settled within {band_deg:g} deg of q_d on every joint"
    if tr.cycles == 0:
        return f"{head}: never (no cycle ran)"
    end = f"t = {tr.last_t:.3f} s"
    if tr.since is not None:
        when = "from the start" if tr.last_out_t is None else f"at t = {tr.since:.3f} s"
        return f"{head} {when}" + (f" (the run was interrupted at {end})" if stopped_early else "")
    if tr.faulted_at_end:
        at = tr.fault_t if tr.fault_t is not None else tr.last_t
        return f"{head}: never: a fault ({fault_reason or 'FAULT'}) latched at t = {at:.3f} s"
    if tr.last_state is not LoopState.RUNNING:
        why = f"the loop was {tr.last_state.name if tr.last_state else 'in an unknown state'}"
    elif not tr.last_fresh:
        why = "no fresh feedback"
    else:
        why = "still outside"
    if stopped_early:
        return f"{head}: never: interrupted at {end} before settling ({why})"
    return f"{head}: never ({why} at the end, {end})"


def final_error_line(tr: SettleTracker) -> str:
    """The summary's final-error sentence: ``q − q_d`` of the run's last cycle, saying
    when the feedback it holds went stale."""
    if tr.cycles == 0:
        return "final error [deg]: none (no cycle ran)"
    err = ", ".join(f"{math.degrees(e):+.3f}" for e in tr.final_err)
    line = f"final error [deg] {err} at t = {tr.last_t:.3f} s"
    if not tr.last_fresh:
        line += (
            " (no fresh feedback in the run)"
            if tr.last_fresh_t is None
            else f" (feedback stale: the last fresh was at t = {tr.last_fresh_t:.3f} s)"
        )
    return line


def settling_lines(
    tr: SettleTracker,
    *,
    fault_reason: str,
    last_cycle: int,
    period_s: float,
    duration_s: float | None,
) -> list[str]:
    """The summary's settling and final-error sentences, as the run summary and ``hil
    replay`` both print them: ``fault_reason`` names the fault latched at the end (if the
    last cycle is FAULT), ``last_cycle`` is the last cycle's slot number (-1: none),
    ``duration_s`` the configured duration (None: unknown, the run is not called short)."""
    early = duration_s is not None and stopped_early(last_cycle, period_s, duration_s)
    return [
        settle_line(tr, fault_reason=fault_reason, stopped_early=early),
        final_error_line(tr),
    ]
