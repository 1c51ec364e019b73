"""The energy balance is on by default: never tripped by a clean run, in real time too.

Clean real-time runs on a loaded machine once broke the balance by up to 12 J (it was
off by default for that): the host timed each position by its SYNC, while a drive samples
when the frame it answers arrives, a polled drive's last command up to a period before
the SYNC, and the central difference's kinetic energy grows with the square of the error.
The balance now takes the span each sample may have been taken in (the frame it answers
out, its reply in) or the drives' own velocity, and a torque reversed against its
encoder still latches TORQUE_SIGN before the arm reaches its soft limits.
"""

from __future__ import annotations

import math
import random
from typing import Any

import pytest
from can_helpers import REALTIME, ROOT, rig_config
from fault_cases import TIMING, watch_arm
from test_direction import ALL_PROFILES, _flipped

from firmware_sim.plant import Arm2DofPlant
from hil.model import make_model
from hil.rig import run
from hil.runconfig import load_run_config
from hil.safety import EnergyCheck, FaultReason, SafetyConfig

PERIOD = 0.0025
DEFAULT_MARGIN = SafetyConfig(tau_max=(1.0,), soft_limits_deg=((-1.0, 1.0),)).energy_margin_j


def _swing(
    width: float, spans: bool, velocity: bool, clip: float = math.inf, told: bool = True
) -> float:
    """The demo arm swinging freely from (1.2, −0.8) rad, no torque, 2 s: each sample taken
    at a random time up to ``width`` after its stamp, the balance told that span
    (``spans``) or the stamp alone, the plant's velocity (``velocity``) or none, that
    velocity as frames carrying at most ``clip`` rad/s report it (the balance ``told``
    so). Its peak."""
    cfg = load_run_config(ROOT / "config/demo.toml")
    model = make_model(cfg.robot)
    dyn = model.dynamics()
    assert dyn is not None
    energy = EnergyCheck(model, dyn.inertia, [0, 0], 40, 1e9)
    if told:
        energy.dq_limit = [clip, clip]
    plant = Arm2DofPlant(cfg.robot.plant, cfg.robot.torque_bounds)
    plant.reset([1.2, -0.8])
    rng = random.Random(7)
    t = 0.0
    for k in range(800):
        stamp = k * PERIOD
        at = stamp + rng.uniform(0.0, width)
        plant.advance(at - t)
        t = at
        energy.sent([0.0, 0.0])
        energy.sample(
            list(plant.q), stamp, stamp + width if spans else stamp,
            [max(-clip, min(clip, v)) for v in plant.dq] if velocity else None,
        )  # fmt: skip
    return energy.peak


def test_a_passive_arm_sampled_at_unknown_times_gains_nothing():
    """An arm under no torque, viscous friction only, cannot gain energy: the balance's
    largest gain beyond its slack is not positive, however late in its span each sample
    was taken. Timed by the stamps alone (what the host did) the same swing, sampled up
    to 0.9 periods late as a loaded polled rig's are, gained far beyond the margin."""
    width = 0.9 * PERIOD
    assert _swing(width, spans=True, velocity=False) <= 0.0
    assert _swing(width, spans=False, velocity=True) <= 0.0  # no sample time needed
    assert _swing(0.0, spans=False, velocity=False) <= 0.0  # exact stamps, as in lockstep
    assert _swing(width, spans=False, velocity=False) > 3 * DEFAULT_MARGIN  # the old cause


def test_a_velocity_at_its_frames_limit_is_no_measurement():
    """MIT and Robstride frames carry ±v_max (MIT's AK70-10 behind an 8:1 gear: 6.25 rad/s
    at the joint, which a tuned run of sim_mit reached: 5.9 J of false gain where the arm
    was faster). The swing is faster than 1 rad/s: clipped there, the balance breaks
    unless it knows the limit; told, a sample at it restarts the window."""
    assert _swing(0.0, spans=False, velocity=True, clip=1.0, told=False) > DEFAULT_MARGIN
    assert _swing(0.0, spans=False, velocity=True, clip=1.0) <= 0.0


def test_the_balance_is_on_by_default():
    assert DEFAULT_MARGIN > 0
    cfg = load_run_config(ROOT / "config/demo.toml")
    assert cfg.safety.energy_margin_j == DEFAULT_MARGIN


class _Latch:
    """The loop's stale cycles and missed deadlines when its first fault latched."""

    def __init__(self) -> None:
        self.loaded = False

    def on_loop(self, loop: Any) -> None:
        trip = loop.safety.trip

        def watched(reason: FaultReason, detail: str) -> bool:
            if not loop.safety.faulted:
                self.loaded = bool(loop.stats.missed or loop.stats.stale_cycles)
            return trip(reason, detail)

        loop.safety.trip = watched


def _reversed(profile: str, joint: int, realtime: bool) -> tuple[Any, Any, dict, _Latch]:
    ov: dict[str, dict[str, Any]] = {"run": {"duration_s": 0.6, "exit_on_fault": True}}
    if realtime:
        for k, v in REALTIME.items():
            ov.setdefault(k, {}).update(v)
    ov.setdefault("sim", {})["torque_direction"] = _flipped(joint)
    cfg = rig_config(ALL_PROFILES[profile], **ov)
    arm: dict[str, list[float]] = {}
    latch = _Latch()
    rep = run(
        cfg, with_sim=True, quiet=True, record=False, on_loop=latch.on_loop,
        sim_hook=lambda node: watch_arm(getattr(node.plant, "plant", node.plant), arm),
    )  # fmt: skip
    return cfg, rep, arm, latch


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("profile", ALL_PROFILES)
def test_a_reversed_torque_latches_in_real_time_before_the_limits(profile: str, joint: int):
    """The default config, real time at 10 ms with the drives in a thread of their own:
    the torque reversed on ``joint`` latches TORQUE_SIGN, the true arm inside its soft
    limits all along (the reaction's fall included). A run whose loop missed a deadline
    or a position before the latch is the machine's (the balance restarts there) and is
    run again; so is one that latched a timing fault."""
    for _ in range(3):
        cfg, rep, arm, latch = _reversed(profile, joint, realtime=True)
        if not latch.loaded and rep.stats.fault_reason not in TIMING:
            break
    else:
        pytest.skip(f"three real-time runs spoiled by the machine's load: {rep.stats.fault}")
    s = rep.stats
    assert s.fault_reason is FaultReason.TORQUE_SIGN, s.fault
    assert s.fault_cycle * cfg.run.period_s <= 0.15
    for lo, hi, (a, b) in zip(arm["lo"], arm["hi"], cfg.safety.soft_limits_deg):
        assert a < lo and hi < b


#: The shipped 2-DOF rigs but arm2dof_urdf: the demo arm's 10 ms gains are not its own,
#: and a loop missing deadlines sets its arm swinging until POSITION_JUMP (6 of 8 runs
#: beside two CPU burners), no clean run (bench/energy_peaks.py runs it all the same).
CLEAN = [
    "config/demo.toml", "config/sim_mit.toml", "config/sim_moteus.toml",
    "config/sim_odrive.toml", "config/sim_robstride.toml", "config/sim_cia402.toml",
    "config/sim_mixed.toml", "config/sim_two_buses.toml",
]  # fmt: skip


#: The polled profiles at their own 2.5 ms too: a drive samples as the last command
#: arrives, up to a period before the SYNC's stamp (before: gains of 6 to 12 J).
OWN_PERIOD = ["config/sim_mit.toml", "config/sim_moteus.toml", "config/sim_odrive.toml",
              "config/sim_robstride.toml"]  # fmt: skip


@pytest.mark.parametrize(
    ("path", "slow"), [(p, True) for p in CLEAN] + [(p, False) for p in OWN_PERIOD]
)
def test_clean_real_time_runs_stay_clear_of_the_default_margin(path: str, slow: bool):
    """Every shipped 2-DOF rig, 1.5 s from rest to its target in real time (at 10 ms, or
    its own period) with the default config: the balance on, never tripped, its largest
    gain beyond the slack under a third of the margin. A timing fault the machine's load
    latched is run again; any other fault ends the run, the peak until then judged."""
    ov: dict[str, dict[str, Any]] = {
        "run": {"duration_s": 1.5, "lockstep": False, "inline_sim": False}
    }
    for k, v in REALTIME.items() if slow else ():
        ov.setdefault(k, {}).update(v)
    cfg = rig_config(path, **ov)
    for _ in range(3):
        loops: list[Any] = []
        rep = run(cfg, with_sim=True, quiet=True, record=False, on_loop=loops.append)
        if rep.stats.fault_reason not in TIMING:
            break
    else:
        pytest.skip(f"three real-time runs spoiled by the machine's load: {rep.stats.fault}")
    energy = loops[0].safety.energy
    assert energy is not None
    assert rep.stats.fault_reason is not FaultReason.TORQUE_SIGN, rep.stats.fault
    assert energy.peak < cfg.safety.energy_margin_j / 3
