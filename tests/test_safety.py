"""Host-side feedback checks, judged against the physics of the samples they see."""

from __future__ import annotations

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
