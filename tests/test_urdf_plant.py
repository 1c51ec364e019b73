"""The n-DOF simulated plant from a URDF (firmware_sim/pin_plant.py) and the 6-DOF rig."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="robots from a URDF need pin (pip install pin)")

from firmware_sim.plant import Arm2DofPlant
from hil.cli import main
from hil.loaders import load_robot
from hil.plugins import load_simulator

CONFIG = Path(__file__).resolve().parents[1] / "config"


def _robot_without_damping(tmp_path: Path, name: str):
    """The shipped robot with its URDF's <dynamics> removed (no friction of any kind) and
    its limits beyond reach (no end stop)."""
    src = CONFIG / "robots"
    urdf = re.sub(r"<dynamics[^>]*/>", "", (src / f"{name}.urdf").read_text())
    urdf = re.sub(r'lower="[^"]*" upper="[^"]*"', 'lower="-100" upper="100"', urdf)
    (tmp_path / f"{name}.urdf").write_text(urdf)
    toml = (src / f"{name}.toml").read_text()
    toml += "\n[robot.property1]\nmu_m = 0.01\nmu_M = 10.0\nk_c = 5.0\nf_m = 0.1\nf_M = 1.0\n"
    (tmp_path / f"{name}.toml").write_text(toml)
    return load_robot(tmp_path / f"{name}.toml")


@pytest.mark.parametrize("name", ["arm3dof", "ur5e"])
def test_energy_conserved_without_friction_or_torque(tmp_path, name):
    robot = _robot_without_damping(tmp_path, name)
    plant = load_simulator().make_plant(robot)
    plant.reset([0.4 + 0.2 * i for i in range(plant.n)], [0.5] * plant.n)
    e0 = plant.energy()
    for _ in range(400):  # 1 s at 2.5 ms
        plant.advance(0.0025)
    assert abs(plant.energy() - e0) < 1e-5 * max(1.0, abs(e0))
    assert max(abs(v) for v in plant.dq) > 0.1  # it did move


def test_paper_arm_from_its_urdf_moves_like_the_hand_coded_plant():
    urdf_robot = load_robot(CONFIG / "robots" / "arm2dof_urdf.toml")
    plant = load_simulator().make_plant(urdf_robot)
    ref = Arm2DofPlant(load_robot(CONFIG / "robot_arm2dof.toml").plant, (150.0, 15.0))
    for p in (plant, ref):
        p.reset([0.3, -0.5])
    for k in range(400):
        u = [40.0 * math.sin(7.0 * k * 0.0025), 5.0 * math.cos(3.0 * k * 0.0025)]
        for p in (plant, ref):
            p.apply(u)
            p.advance(0.0025)
    assert np.allclose(plant.q, ref.q, atol=1e-6)
    assert np.allclose(plant.dq, ref.dq, atol=1e-5)


def test_end_stop_holds_the_joint_near_its_limit():
    robot = load_robot(CONFIG / "robots" / "arm3dof.toml")
    plant = load_simulator().make_plant(robot)
    hi = math.radians(robot.joint_ranges_deg[1][1])
    plant.reset([0.0, hi - 0.05, 0.0])
    for _ in range(800):
        plant.apply([0.0, 60.0, 0.0])  # the full torque bound, into the stop
        plant.advance(0.0025)
    assert hi < plant.q[1] < hi + 60.0 / 1e4 * 1.5  # penetration about T / k, no further
    assert abs(plant.dq[1]) < 1e-2


def test_actuator_bound_holds():
    plant = load_simulator().make_plant(load_robot(CONFIG / "robots" / "ur5e.toml"))
    plant.apply([1e3, -1e3, 10.0, 1e3, -1e3, 0.0])
    assert plant.tau == [150.0, -150.0, 10.0, 28.0, -28.0, 0.0]


@pytest.mark.slow
def test_ur5e_demo_regulates_six_joints_in_lockstep(capsys, tmp_path):
    """Through the whole stack: six simulated drives on the bus, the URDF plant, SP-SDc-ga."""
    assert (
        main(
            [
                "demo",
                "--config",
                str(CONFIG / "ur5e.toml"),
                "--lockstep",
                "--duration",
                "10",
                "--out",
                str(tmp_path / "ur5e.mcap"),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    settled = re.search(r"settled within 1 deg of q_d on every joint at t = ([\d.]+) s", out)
    assert settled and float(settled.group(1)) < 10.0  # within the run
    final = [line for line in out.splitlines() if "STOPPED" in line][-1]
    errs = [float(v) for v in re.search(r"err\[deg\]=(.*?)tau", final).group(1).split()]
    assert len(errs) == 6 and max(map(abs, errs)) < 1.0
    max_u = re.search(r"max \|u\| \[N m\] (.*?) \(bounds", out).group(1)
    assert all(u < t for u, t in zip(map(float, max_u.split(",")), (150, 150, 150, 28, 28, 28)))


def test_coulomb_friction_with_stiction_on_a_gravity_free_joint(tmp_path):
    """arm3dof's yaw axis is vertical: 0.4 N m against its 0.5 N m friction holds it at rest;
    0.8 N m breaks it away with q̈ = (0.8 − 0.5)/H_11 at first (H_11 from Pinocchio's CRBA)."""
    text = (CONFIG / "robots" / "arm3dof.toml").read_text()
    text = text.replace('urdf = "arm3dof.urdf"', f'urdf = "{CONFIG / "robots" / "arm3dof.urdf"}"')
    (tmp_path / "r.toml").write_text(
        text.replace("coulomb_enabled = false", "coulomb_enabled = true")
    )
    robot = load_robot(tmp_path / "r.toml")
    plant = load_simulator().make_plant(robot)
    hold = [0.0, 0.0, 0.0]  # upright: no gravity torque on any joint
    plant.reset(hold)
    for _ in range(200):
        plant.apply([0.4, 0.0, 0.0])
        plant.advance(0.0025)
    assert plant.q == hold and plant.dq == [0.0, 0.0, 0.0]
    h11 = plant.pin.crba(plant.model, plant.data, np.zeros(3))[0, 0]
    plant.apply([0.8, 0.0, 0.0])
    plant.advance(0.001)
    assert plant.dq[0] == pytest.approx((0.8 - 0.5) / h11 * 0.001, rel=0.02)


@pytest.mark.parametrize("name", ["arm3dof", "ur5e"])
def test_a_urdf_robots_log_reruns_to_the_same_torques(tmp_path, capsys, name):
    """The log's config names the URDF by its resolved path and the model's table: a rerun
    from the log alone rebuilds the controller and reproduces every logged u exactly. The
    UR5e's theta bound comes from its links' uncertainty (robot.params): the log records
    the bound computed, which loading the recorded table once refused as stated twice."""
    log = tmp_path / f"{name}.mcap"
    rig = ["demo", "--config", str(CONFIG / f"{name}.toml"), "--lockstep", "--duration", "0.5"]
    assert main([*rig, "--out", str(log)]) == 0
    capsys.readouterr()
    assert main(["replay", str(log), "--rerun"]) == 0
    out = capsys.readouterr().out
    assert "200 of 200 cycles through spsdc-ga, max |u - logged u| = 0 N m" in out
