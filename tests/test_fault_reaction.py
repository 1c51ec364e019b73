"""The damping fault reaction: ``τ = clamp(−D q̇, ±τ_d)`` from the last two fresh positions.

A drive faults while the arm is moving; feedback stays fresh, so for ``reaction_time_s``
the host brakes every joint with viscous torque before it disables the drives. The
velocity is the finite difference of the two latest fresh samples over one period, so each
recorded torque is computed here again from the recorded positions alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from can_helpers import demo_config, rig_config, run_recorded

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


def test_a_moteus_servo_stopped_by_the_fault_reaction_is_not_commanded_again():
    """A moteus torque frame is a position-mode command, and position mode is entered by
    that command alone (mjbots moteus reference, "Register 0x000 Mode"): the loop's zero
    torques after the reaction's stop once put both servos back into position mode with
    the damping torque, every cycle until the run ended."""
    from hil.protocols.moteus import Mode

    cfg = rig_config(
        "config/sim_moteus.toml",
        run={"duration_s": 1.0, "exit_on_fault": False},
        safety={"fault_reaction": "damping", "damping": DAMPING,
                "damping_torque_max": DAMPING_MAX, "reaction_time_s": 0.05},
    )  # fmt: skip
    obeyed: list[tuple[float, int]] = []  # (time, mode) of every command a servo took

    def watch(node: Any) -> None:
        command = node._command

        def logged(s: Any, mode: int, cmd: Any) -> None:
            command(s, mode, cmd)
            obeyed.append((node.now(), mode))

        node._command = logged

    def trip_at_150(loop: Any) -> None:
        begin = loop.io.begin_cycle

        def begin_cycle(k: int) -> None:
            if k == 150:  # a host-side fault (the soft limit's path): the drives are fine
                loop.safety.trip(FaultReason.SOFT_LIMIT, "injected")
            begin(k)

        loop.io.begin_cycle = begin_cycle

    rep, rec = run_recorded(cfg, sim_hook=watch, on_loop=trip_at_150)
    assert rep.stats.fault_reason is FaultReason.SOFT_LIMIT and rep.stats.cycles == 400
    k0, Ts = rep.stats.fault_cycle, cfg.run.period_s
    end = k0 + round(0.05 / Ts)  # the first cycle after the reaction
    assert np.any(rec["tau"][k0:end] != 0.0)  # it braked
    assert np.all(rec["tau"][end:] == 0.0)  # then zero torque, recorded as sent
    stops = [t for t, mode in obeyed if mode == Mode.STOPPED and t >= k0 * Ts - 1e-9]
    assert stops, "the reaction's end stopped no servo"
    after = [mode for t, mode in obeyed if t > stops[0]]
    assert Mode.POSITION not in after, f"{after.count(Mode.POSITION)} position commands obeyed"
