"""The damping fault reaction: ``τ = clamp(−D q̇, ±τ_d)`` from the last two fresh positions.

A drive faults while the arm is moving; feedback stays fresh, so for ``reaction_time_s``
the host brakes every joint with viscous torque before it disables the drives. The
velocity is the finite difference of the two latest fresh samples over one period, so each
recorded torque is computed here again from the recorded positions alone.
"""

from __future__ import annotations

import numpy as np
from can_helpers import demo_config, run_recorded

from hil.safety import FaultReason

DAMPING = (40.0, 4.0)  # N m s / rad
DAMPING_MAX = (30.0, 3.0)  # N m, below tau_max = 150 / 15


def test_damping_brakes_with_the_finite_difference_velocity():
    cfg = demo_config(run={"duration_s": 1.0})
    cfg = cfg.with_overrides(
        safety={"fault_reaction": "damping", "damping": DAMPING,
                "damping_torque_max": DAMPING_MAX, "reaction_time_s": 0.05},
        faults={"drive_fault_at_cycle": 150, "drive_joint": 2},
    )  # fmt: skip
    rep, rec = run_recorded(cfg)
    assert rep.faulted and rep.stats.fault_reason is FaultReason.DRIVE_FAULT
    k0 = rep.stats.fault_cycle
    Ts = cfg.run.period_s
    q, tau, cycle = rec["q"], rec["tau"], rec["cycle"].astype(int)
    assert np.array_equal(cycle, np.arange(len(cycle)))  # every slot, all fresh (lockstep)
    assert rep.stats.stale_cycles == 0
    react = np.arange(k0, k0 + round(0.05 / Ts))  # reaction_time_s of cycles from the trip
    v = (q[react] - q[react - 1]) / Ts
    want = np.clip(-np.asarray(DAMPING) * v, -np.asarray(DAMPING_MAX), DAMPING_MAX)
    assert np.abs(v[0]).min() > 0.1  # the arm was moving: the brake is not zero
    assert np.array_equal(tau[react], want)
    assert np.any(np.abs(want) == DAMPING_MAX)  # the bound was reached at least once
    assert np.all(tau[react[-1] + 1 :] == 0.0)  # then zero torque, the drives disabled
    assert np.all(tau[:k0] == rec["u"][:k0])  # and before the fault, u within tau_max
