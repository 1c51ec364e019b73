"""The tuning checker against the paper's inequalities (3a), (3b), (5) and (8)."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import pytest
from conftest import ROOT

from hil.errors import TuningError
from hil.tuning import check


def test_paper_gains_pass_with_the_papers_bounds(paper_experiment):
    exp = paper_experiment
    rep = check(exp.robot, exp.controllers["spsdc-ga"], exp.period_s, exp.q_d)
    # Section 5: B^Ma_gi = Σ_j B_Gij M_aj with B_G = [[1, 1], [0, 1]] (sup |G_ij| of eq. 14),
    # M_a = (50, 3)
    assert rep.regressor_bounds == ((1.0, 1.0), (0.0, 1.0))
    assert rep.gravity_bound == pytest.approx((53.0, 3.0))
    assert rep.input_bound == pytest.approx((30 + 50 + 53.0, 3 + 6 + 3.0))
    assert all(b < t for b, t in zip(rep.input_bound, rep.torque_bounds))


def test_epsilon_max_of_eq_8_and_a_warning_not_a_refusal(paper_experiment):
    exp = paper_experiment
    rep = check(exp.robot, exp.controllers["spsdc-ga"])
    mu_m, mu_M, k_c, f_m, f_M = 0.088, 2.533, 0.1455, 0.175, 2.288
    beta_P = 2100.0  # max_i σ'_PiM k_Pi with σ' = 1 for sat
    B_P = math.hypot(30.0, 3.0)
    beta_M = k_c * B_P + mu_M * beta_P
    eps0 = math.sqrt(mu_m / (beta_P * mu_M**2))
    eps1 = f_m / (beta_M + f_M**2 / 2)
    eps2 = 2 * min(80 / (20 * 50), 60 / (20 * 8))
    assert rep.epsilon_max == pytest.approx(min(eps0, eps1, eps2))
    assert rep.epsilon_max == pytest.approx(3.3e-5, rel=0.02)  # controller.md's figure
    assert rep.warnings and "(8)" in rep.warnings[0]


def test_breaking_5_is_refused_with_the_numbers(paper_experiment):
    exp = paper_experiment
    bad = dataclasses.replace(exp.controllers["spsdc-ga"], M_D=(50.0, 9.5))
    with pytest.raises(TuningError) as ei:
        check(exp.robot, bad)
    msg = str(ei.value)
    assert "joint 2" in msg and "(5)" in msg
    assert "3 + 9.5 = 12.5" in msg and "15 - 3 = 12" in msg


def test_breaking_3a_and_3b(paper_experiment):
    exp = paper_experiment
    # (3a) against the robot's stated bound, 1.2 θ1 = 46.158, not against θ1 itself
    with pytest.raises(
        TuningError, match=r"\(3a\).*46.16 \(robot.theta_uncertainty = 0.2\) >= M_a1 = 30"
    ):
        check(exp.robot, dataclasses.replace(exp.controllers["spsdc-ga"], M_a=(30.0, 3.0)))
    with pytest.raises(TuningError, match=r"joint 2.*\(3b\).*B\^Ma_g = 16 >= T = 15"):
        check(exp.robot, dataclasses.replace(exp.controllers["spsdc-ga"], M_a=(50.0, 16.0)))


def test_hil_check_refuses_a_bad_file_with_one_line(tmp_path, root):
    cfg = root / "config"
    (tmp_path / "bad.toml").write_text(
        (cfg / "spsdc_ga.toml").read_text().replace("M_D = [50.0, 6.0]", "M_D = [50.0, 10.0]")
    )
    exp = (cfg / "experiment_paper.toml").read_text()
    exp = exp.replace('"robot_arm2dof.toml"', f'"{(cfg / "robot_arm2dof.toml").as_posix()}"')
    exp = exp.replace('"spsdc_ga.toml"', '"bad.toml"')
    exp = exp.replace('"l00.toml"', f'"{(cfg / "l00.toml").as_posix()}"')
    exp = exp.replace('"sk97.toml"', f'"{(cfg / "sk97.toml").as_posix()}"')
    (tmp_path / "exp.toml").write_text(exp)
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "check", str(tmp_path / "exp.toml")],
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "joint 2" in lines[0] and "(5)" in lines[0]


def test_a_tau_max_below_the_guaranteed_bound_is_said(tmp_path, capsys):
    """Allowed (commissioning runs with a low limit), but hil check and the run's start say
    so: there the host clamp may cut u, which the certificate's |u| < T assumes it never
    does (the demo's joint 1 bound is M_P1 + M_D1 + B^Ma_g1 = 133 N m, its tau_max 150)."""
    from hil.cli import main
    from hil.rig import preflight
    from hil.runconfig import load_run_config

    demo = ROOT / "config" / "demo.toml"
    assert main(["check", str(demo)]) == 0
    assert "host clamp may cut u" not in capsys.readouterr().out
    low = load_run_config(demo).with_overrides(safety={"tau_max": (60.0, 15.0)})
    (said,) = [w for w in preflight(low) if "host clamp" in w]
    assert said.startswith("safety.tau_max[0] = 60 N m is below joint 1's guaranteed |u| bound")
    assert "bound 133 N m" in said
