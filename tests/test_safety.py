"""Host-side feedback checks, judged against the physics of the samples they see."""

from __future__ import annotations

import itertools
import math

import pytest

from hil.safety import FaultReason, Safety, SafetyConfig

PERIOD = 0.0025
CFG = SafetyConfig(
    tau_max=(150.0, 15.0), soft_limits_deg=((-180.0, 180.0), (-180.0, 180.0)), max_speed_deg_s=1000
)


def step_deg(safety: Safety, q_deg: float, slot: int, t_sync: float) -> None:
    q = math.radians(q_deg)
    safety.check_feedback([q, 0.0], True, "", slot, t_sync)


def test_a_jump_faster_than_the_speed_limit_in_one_period_trips():
    # 1000 deg/s over one 2.5 ms period allows 2.5 deg between samples.
    s = Safety(CFG, PERIOD)
    step_deg(s, 0.0, 0, 0.0)
    step_deg(s, 2.4, 1, PERIOD)
    assert not s.faulted
    step_deg(s, 5.0, 2, 2 * PERIOD)
    assert s.reason is FaultReason.POSITION_JUMP
    assert "limit 2.50 deg" in s.detail


def test_skipped_slots_widen_the_allowed_motion():
    s = Safety(CFG, PERIOD)
    step_deg(s, 0.0, 0, 0.0)
    step_deg(s, 9.0, 4, 4 * PERIOD)  # 4 periods: 10 deg allowed
    assert not s.faulted


@pytest.mark.parametrize(("t_sync", "trips"), [(PERIOD, True), (0.050, False)])
def test_a_late_sync_is_judged_on_the_time_the_drives_sampled(t_sync, trips):
    # The loop chose slot 1, then stalled 50 ms before its SYNC went out: the drives sampled
    # 50 ms after the previous SYNC, when 9 deg of motion is within 1000 deg/s (50 deg).
    s = Safety(CFG, PERIOD)
    step_deg(s, 0.0, 0, 0.0)
    step_deg(s, 9.0, 1, t_sync)
    assert s.faulted is trips


# A polled drive samples when its request reaches it: after the request went out (``a``,
# the previous cycle's command) and before its reply came in (``b``), on the spans' own
# clock (perf_counter: its origin is not the loop's, ``PERF0`` here). Request k out at
# (k − 0.8) T, reply k in at (k + 0.1) T; the loop's SYNC stamps are k T.
PERF0 = 1000.0


def span(k: int) -> tuple[float, float]:
    return PERF0 + (k - 0.8) * PERIOD, PERF0 + (k + 0.1) * PERIOD


def sampled_at(k: int) -> float:
    """Even samples as early as their span allows, odd ones as late: every other pair is
    (k + 0.1) − (k − 1 − 0.8) = 1.9 periods apart, not one."""
    a, b = span(k)
    return a if k % 2 == 0 else b


def polled_step(s: Safety, q_deg: float, k: int, realtime: bool = True) -> None:
    s.check_feedback(
        [math.radians(q_deg), 0.0], True, "", k, k * PERIOD, span(k) if realtime else None
    )


@pytest.mark.parametrize("realtime", [True, False], ids=["real-time", "lockstep"])
def test_a_fast_arm_sampled_late_in_its_span_is_no_jump(realtime):
    """An arm at 900 deg/s (below the 1000 limit) sampled early, then late, in its spans:
    4.275° between two samples one SYNC (2.5° at the limit) apart, and no jump, as the
    samples can be 1.9 periods apart. In lockstep the drives sample on the SYNC: the same
    readings are a jump."""
    speed = 900.0
    s = Safety(CFG, PERIOD)
    q = [speed * (sampled_at(k) - PERF0) for k in range(8)]
    for k, v in enumerate(q):
        polled_step(s, v, k, realtime)
    # beyond one period at the limit
    assert max(b - a for a, b in itertools.pairwise(q)) > CFG.max_speed_deg_s * PERIOD
    assert s.faulted is not realtime
    if not realtime:
        assert s.reason is FaultReason.POSITION_JUMP


def test_a_stale_cycle_between_late_samples_widens_the_span():
    """Sample 0 early, cycle 1 stale, sample 2 late: 2.9 periods apart at most, 2 by the
    slots; 900 deg/s over 2.9 periods is 6.5° (5° allowed by the slots)."""
    s = Safety(CFG, PERIOD)
    polled_step(s, 0.0, 0)
    s.check_feedback([0.0, 0.0], False, "joint 1", 1, PERIOD, span(1))
    polled_step(s, 900.0 * (span(2)[1] - span(0)[0]), 2)
    assert not s.faulted


@pytest.mark.parametrize(("beyond", "trips"), [(0.98, False), (1.02, True)])
def test_a_jump_beyond_the_longest_span_still_latches(beyond, trips):
    """A reading that moved further than 1000 deg/s allows over the longest the samples can
    be apart (sample 0's request out to sample 1's reply in, 1.9 periods: 4.75°) is a jump."""
    s = Safety(CFG, PERIOD)
    polled_step(s, 0.0, 0)
    longest = span(1)[1] - span(0)[0]
    polled_step(s, beyond * CFG.max_speed_deg_s * longest, 1)
    assert s.faulted is trips
    if trips:
        assert s.reason is FaultReason.POSITION_JUMP
        assert "limit 4.75 deg" in s.detail, s.detail
