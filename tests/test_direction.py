"""A wrong transmission sign cannot take the arm out of its soft limits unseen.

With ``direction`` wrong on a joint the host reads ``−q`` and its torque acts negated: the
loop it sees is the right one, stable, converging to its target, while the arm goes to
the target's mirror image (measured before: the true joint 1 at −47.6° past a −20° soft
limit while the host saw +47.6°, no fault). Until ``hil calibrate`` has measured the
directions (``transmission.directions_verified``), a run keeps each joint inside its soft
limits for both signs: a target whose mirror image is outside is refused before anything
is sent, a pose whose mirror image leaves them latches UNVERIFIED_DIRECTION. The simulated
arm's own sign is ``sim.direction`` (the host's stays the config's).
"""

from __future__ import annotations

import math
import subprocess
import sys
from typing import Any

import pytest
from can_helpers import ROOT, rig_config

from hil.errors import ConfigError, StartupError
from hil.rig import run, summary_lines
from hil.runconfig import load_run_config
from hil.safety import FaultReason, Safety, SafetyConfig, sign_proof_limits

PROFILES = {"hil": "config/demo.toml", "mit": "config/sim_mit.toml"}
#: Every profile's simulated rig: a torque reversed against its encoder (the energy balance).
ALL_PROFILES = PROFILES | {
    p: f"config/sim_{p}.toml" for p in ("moteus", "odrive", "robstride", "cia402")
}
#: Asymmetric limits: each joint may go to 170/160 deg one way, only to −20 the other.
LIMITS = {"soft_limits_deg": [[-20.0, 170.0], [-20.0, 160.0]]}


def _flipped(j: int) -> list[int]:
    return [-1 if k == j else 1 for k in range(2)]


def _config(profile: str, q_d: list[float], flip: list[int], verified: bool) -> Any:
    """The profile's rig with :data:`LIMITS`; the arm's sign ``flip`` times the host's. The
    soft limits for either sign alone: the energy balance off, as where the robot file has
    no ``H(q)`` (where gravity tells the mirror image apart it may latch first:
    TORQUE_SIGN at 2.07 J, cycle 59 of the overshoot below)."""
    cfg = rig_config(
        PROFILES[profile],
        run={"duration_s": 1.0, "q_d_deg": q_d},
        safety={**LIMITS, "energy_margin_j": 0.0},
    )
    host = cfg.transmission.direction or (1, 1)
    return cfg.with_overrides(
        transmission={"directions_verified": verified},
        sim={"direction": [h * f for h, f in zip(host, flip)]},
    )


def _arm(box: dict[str, Any]) -> Any:
    """A sim hook keeping the true arm's lowest position per joint (degrees)."""
    box["lo"] = [math.inf, math.inf]

    def hook(node: Any) -> None:
        box["made"] = True
        plant = getattr(node.plant, "plant", node.plant)  # a JointView's arm
        advance = plant.advance

        def watched(dt: float, steps: int = 0) -> None:
            advance(dt, steps)
            box["lo"] = [min(a, math.degrees(q)) for a, q in zip(box["lo"], plant.q)]

        plant.advance = watched

    return hook


def test_the_limits_for_both_signs():
    assert sign_proof_limits([(-20.0, 170.0), (-160.0, 160.0)], False) == [
        (-20.0, 20.0),
        (-160.0, 160.0),
    ]
    assert sign_proof_limits([(-20.0, 170.0)], True) == [(-20.0, 170.0)]
    with pytest.raises(ConfigError, match=r"joint 1's soft limits \[10, 170\] deg exclude"):
        sign_proof_limits([(10.0, 170.0)], False)


def test_a_mirror_image_beyond_the_limits_is_its_own_fault():
    cfg = SafetyConfig(tau_max=(1.0,), soft_limits_deg=((-20.0, 170.0),))
    s = Safety(cfg, 0.01, directions_verified=False)
    s.check_feedback([math.radians(19.0)], True, "", 1, 0.01)
    assert not s.faulted
    s.check_feedback([math.radians(21.0)], True, "", 2, 0.02)
    assert s.reason is FaultReason.UNVERIFIED_DIRECTION
    assert "would be at -21.00 deg, outside its soft limits [-20, 170]" in s.detail
    s = Safety(cfg, 0.01, directions_verified=False)
    s.check_feedback([math.radians(-21.0)], True, "", 1, 0.01)
    assert s.reason is FaultReason.SOFT_LIMIT  # its own limit: the plain fault


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("profile", PROFILES)
def test_a_target_whose_mirror_is_beyond_the_limits_is_refused(profile: str, joint: int):
    """The issue's run: the target 45° inside the limits, its mirror −45° beyond −20°; with
    the sign wrong on the arm the host converged and the arm went to −45°. Refused now,
    before a bus is opened; with the directions verified it runs to the target."""
    cfg = _config(profile, [45.0, 45.0], _flipped(joint), verified=False)
    box: dict[str, Any] = {}
    with pytest.raises(ConfigError, match=r"run.q_d_deg\[0\] = 45 deg is outside \[-20, 20\]"):
        run(cfg, with_sim=True, quiet=True, record=False, sim_hook=_arm(box))
    assert "made" not in box  # no simulated drive was even made
    good = _config(profile, [45.0, 45.0], [1, 1], verified=True)
    rep = run(good, with_sim=True, quiet=True, record=False, sim_hook=_arm(box))
    assert not rep.stats.fault
    assert min(box["lo"]) > -20.0


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("profile", PROFILES)
def test_a_pose_whose_mirror_leaves_the_limits_latches(profile: str, joint: int):
    """Targets inside the limits for both signs, but the start's overshoot (joint 2 goes
    past 20° toward 15°) takes the arm, its sign wrong on ``joint``, past −20°: latched
    UNVERIFIED_DIRECTION as the host's reading passes +20°, the arm's is at −20°."""
    cfg = _config(profile, [15.0, 15.0], _flipped(joint), verified=False)
    box: dict[str, Any] = {}
    rep = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=_arm(box))
    s = rep.stats
    assert s.fault_reason is FaultReason.UNVERIFIED_DIRECTION, s.fault
    assert s.fault.startswith("joint 2 at 20.")


def test_hil_demo_refuses_in_one_line(tmp_path):
    for f in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        (tmp_path / f).write_text((ROOT / "config" / f).read_text())
    text = (ROOT / "config/demo.toml").read_text()
    text = text.replace(
        "soft_limits_deg = [[-170.0, 170.0], [-160.0, 160.0]]",
        "soft_limits_deg = [[-20.0, 170.0], [-160.0, 160.0]]",
    )
    path = tmp_path / "rig.toml"
    path.write_text(text)
    assert load_run_config(path).safety.soft_limits_deg[0] == (-20.0, 170.0)
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "demo", "--config", str(path), "--lockstep",
         "--duration", "0.1", "--no-telemetry"],
        capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL, cwd=tmp_path,
    )  # fmt: skip
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "outside [-20, 20] deg" in lines[0] and "hil calibrate" in lines[0]


def test_a_start_pose_whose_mirror_is_beyond_is_refused():
    cfg = rig_config(
        "config/demo.toml",
        run={"duration_s": 0.1, "q_d_deg": [10.0, 10.0]},
        safety=LIMITS,
        sim={"q0_deg": [25.0, 0.0]},
    )
    with pytest.raises(StartupError, match=r"joint 1 is at 25.00 deg, outside \[-20, 20\] deg"):
        run(cfg, with_sim=True, quiet=True, record=False)


# ---------------------------------------------------------------- a torque reversed


@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("profile", ALL_PROFILES)
def test_a_drive_whose_torque_is_reversed_latches_before_the_limits(profile: str, joint: int):
    """A drive's torque reversed against its encoder (``sim.torque_direction``): the loop
    pushes that joint away and it ran into its soft limit (measured before: SOFT_LIMIT at
    cycle 200 with the arm at −229° beyond −170°; joint 2: POSITION_JUMP, the arm at
    −226° beyond −160°). The energy balance, on by default, latches TORQUE_SIGN within
    0.1 s, the arm inside its limits all along (the fault reaction's fall included)."""
    cfg = rig_config(ALL_PROFILES[profile], sim={"torque_direction": _flipped(joint)})
    box: dict[str, Any] = {}
    rep = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=_arm(box))
    s = rep.stats
    assert s.fault_reason is FaultReason.TORQUE_SIGN, s.fault
    assert s.fault_cycle * cfg.run.period_s <= 0.1
    for lo, (limit, _) in zip(box["lo"], cfg.safety.soft_limits_deg):
        assert lo > limit


@pytest.mark.parametrize(
    "path",
    ["config/demo.toml", "config/sim_mit.toml", "config/sim_moteus.toml",
     "config/sim_odrive.toml", "config/sim_robstride.toml", "config/sim_cia402.toml",
     "config/sim_mixed.toml", "config/sim_two_buses.toml", "config/arm2dof_urdf.toml",
     "config/arm3dof.toml", "config/ur5e.toml"],
)  # fmt: skip
def test_the_energy_balance_holds_on_every_shipped_rig(path: str):
    """Every shipped simulated rig, 2 s from rest to its target, the default config: the
    arm never gains more than a tenth of the margin beyond the slack (measured: at most
    0.007 J), as the summary says."""
    cfg = rig_config(path, run={"duration_s": 2.0})
    box: dict[str, Any] = {}
    rep = run(cfg, with_sim=True, quiet=True, record=False, on_loop=lambda lp: box.update(lp=lp))
    assert not rep.stats.fault
    energy = box["lp"].safety.energy
    assert energy is not None
    assert energy.peak < 0.1 * cfg.safety.energy_margin_j
    (line,) = [x for x in summary_lines(cfg, rep) if x.startswith("energy balance")]
    assert f"at most {energy.peak:.3f} J beyond the slack" in line
