"""The loop's record row, field by field, against what each field means.

The loop puts a cycle's row together and writes it to the ring in one conversion; every
field must land where :class:`~hil.record.RecordLayout` says, each checked here against an
independent computation: the clamp and the margin from ``u`` and the bounds, the slot
times from the period, and the controller's state by a second controller of the same
gains stepped offline over the recorded positions (the paper's SP-SDc-ga).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from can_helpers import demo_config, run_recorded

from hil.controllers import make_controller
from hil.controllers.base import adaptive_state
from hil.loop import ControlLoop, LoopTiming
from hil.model import make_model
from hil.record import RecordLayout, RecordRing


@pytest.fixture(scope="module")
def recorded():
    # A demo run from far off its target: large errors, so the torques clamp at first.
    cfg = demo_config(run={"duration_s": 1.0})
    cfg = cfg.with_overrides(safety={"tau_max": [60.0, 8.0]})
    rep, rec = run_recorded(cfg)
    assert not rep.faulted and rep.stats.cycles == round(1.0 / cfg.run.period_s)
    return cfg, rec


def test_slot_time_and_wall_stamp(recorded):
    cfg, rec = recorded
    k = np.arange(len(rec["cycle"]))
    assert np.array_equal(rec["cycle"], k)
    assert np.allclose(rec["t"], k * cfg.run.period_s, rtol=0, atol=1e-12)
    assert np.all((rec["stamp_ns"] >= 0) & (rec["stamp_ns"] < 1e9))
    stamp = rec["stamp_s"].astype(np.int64) * 10**9 + rec["stamp_ns"].astype(np.int64)
    assert np.all(np.diff(stamp) >= 0) and stamp[0] > 10**18  # a wall clock after 2001


def test_clamp_and_margin_follow_u(recorded):
    cfg, rec = recorded
    u, tau = rec["u"], rec["tau"]
    tau_max = np.asarray(cfg.safety.tau_max)
    bounds = np.asarray(cfg.robot.torque_bounds)
    assert np.array_equal(tau, np.clip(u, -tau_max, tau_max))
    assert np.array_equal(rec["clamped"], (np.abs(u) > tau_max).astype(float))
    assert rec["clamped"].any() and not rec["clamped"].all()  # both cases were exercised
    assert np.array_equal(rec["margin"], bounds - np.abs(u))
    assert np.all(rec["q_d"] == np.asarray(cfg.q_d))


def test_state_and_u_are_those_of_the_controller_stepped_offline(recorded):
    cfg, rec = recorded
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    names = [name for name, _ in ctrl.state_layout()]
    assert names  # SP-SDc-ga logs its auxiliary states and θ̂
    for k in range(len(rec["q"])):
        u = ctrl.step(list(rec["q"][k]))
        assert list(rec["u"][k]) == u, k
        for name in names:
            assert list(np.atleast_1d(rec[name][k])) == getattr(ctrl, name), (k, name)


def test_a_ring_of_other_rows_is_refused():
    """A ring made for another controller's state would shift every field after it."""
    cfg = demo_config()
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    n = cfg.robot.n
    ring = RecordRing(RecordLayout(n, cfg.robot.p, adaptive_state(n, cfg.robot.p + 1)), 8)
    try:
        with pytest.raises(ValueError, match="record ring's rows"):
            ControlLoop(ctrl, None, None, None, LoopTiming(period_s=0.001),  # type: ignore[arg-type]
                        tuple(cfg.robot.torque_bounds), ring=ring)  # fmt: skip
    finally:
        ring.close()


def test_a_state_field_of_the_wrong_width_is_refused():
    cfg = demo_config()
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    name, width = ctrl.state_layout()[0]
    setattr(ctrl, name, [math.nan] * (width + 1))
    with pytest.raises(TypeError, match=f"state field {name!r} must be a list of {width}"):
        ControlLoop(ctrl, None, None, None, LoopTiming(period_s=0.001),  # type: ignore[arg-type]
                    tuple(cfg.robot.torque_bounds))  # fmt: skip
