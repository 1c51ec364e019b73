"""Bad URDF robots: one line naming the problem, exit 2, nothing started (no frame sent)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_bad_input import taps

pytest.importorskip("pinocchio", reason="robots from a URDF need pin (pip install pin)")

from hil.cli import main

CONFIG = Path(__file__).resolve().parents[1] / "config"


def _rig(tmp_path: Path, urdf: str | None, robot_edit: tuple[str, str] = ("", "")) -> tuple:
    """config/arm3dof.toml on a channel of its own, with its URDF and robot file edited."""
    src = CONFIG / "robots"
    if urdf is not None:
        (tmp_path / "arm3dof.urdf").write_text(urdf)
    robot = (src / "arm3dof.toml").read_text().replace(*robot_edit)
    (tmp_path / "arm3dof.toml").write_text(robot)
    channel = f"bad-urdf-{tmp_path.name}"
    run = (CONFIG / "arm3dof.toml").read_text()
    run = run.replace('"robots/arm3dof.toml"', '"arm3dof.toml"')
    run = run.replace('"arm3dof_spsdc_ga.toml"', f'"{CONFIG / "arm3dof_spsdc_ga.toml"}"')
    run = run.replace('channel = "hil-arm3dof"', f'channel = "{channel}"')
    (tmp_path / "rig.toml").write_text(run)
    return tmp_path / "rig.toml", channel


URDF = (CONFIG / "robots" / "arm3dof.urdf").read_text()
CASES = {
    "missing URDF": (None, ("", ""), r"arm3dof\.urdf: file not found"),
    "malformed URDF": ("<robot name='x'><link", ("", ""), r"malformed URDF"),
    "joint the URDF lacks": (
        URDF,
        ('"elbow"]', '"wrist"]'),
        r"robot\.joints: 'wrist' is not a joint of arm3dof\.urdf \(movable joints: yaw, "
        r"shoulder, elbow\)",
    ),
    "prismatic joint": (
        URDF.replace('name="elbow" type="revolute"', 'name="elbow" type="prismatic"'),
        ("", ""),
        r"'elbow' in arm3dof\.urdf is a prismatic joint; the urdf model supports revolute",
    ),
    "continuous joint": (
        URDF.replace('name="yaw" type="revolute"', 'name="yaw" type="continuous"'),
        ("", ""),
        r"'yaw' in arm3dof\.urdf is a continuous joint",
    ),
    # |g_2| of the arm: (m2 lc2 + m3 (l2 + lc3)) g = (4 x 0.2 + 2 x 0.575) 9.81 = 19.13 N m
    # with the arm horizontal, which the shoulder's +-120 deg range reaches
    "torque bound below gravity": (
        URDF.replace('effort="60"', 'effort="15"'),
        ("", ""),
        r"robot\.torque_bounds\[1\] = 15 N m \(shoulder\) is below the gravity torque it must "
        r"hold: \|g_2\(q\)\| reaches 19\.1\d N m",
    ),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_urdf_robot_is_one_line_exit_2_and_nothing_sent(tmp_path, capsys, case):
    urdf, edit, pattern = CASES[case]
    rig, channel = _rig(tmp_path, urdf, edit)
    with taps(channel) as frames:
        code = main(["demo", "--config", str(rig), "--lockstep", "--duration", "1"])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert re.search(pattern, err), err
    assert frames == []


def test_tune_refuses_torque_bounds_that_cannot_cover_the_gravity_bound(tmp_path, capsys):
    """T_2 = 21 N m holds the nominal arm (19.1 N m) but not B^Ma_g2 (M_a = 1.1 x 1.2 theta)."""
    _rig(tmp_path, URDF.replace('effort="60"', 'effort="21"'))
    assert main(["tune", str(tmp_path / "arm3dof.toml")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert re.search(r"joint 2 \(shoulder\): T_2 = 21 N m cannot cover the gravity bound "
                     r"B\^Ma_g2 = [\d.]+ N m \(\(3b\)", err), err  # fmt: skip


def test_a_theta_bound_beside_the_links_uncertainty_is_refused_unless_it_is_the_computed_one():
    """A completed table (a log's recorded config) states the bound the uncertainty gives:
    loading it again is the same robot; any other stated bound is refused."""
    from hil.config import load_robot, load_robot_table
    from hil.errors import ConfigError
    from hil.runconfig import _jsonable

    path = CONFIG / "robots" / "ur5e.toml"
    robot = load_robot(path)
    table = _jsonable(robot)
    again = load_robot_table(table, path)
    assert again.theta_max == robot.theta_max and again.theta == robot.theta
    other = dict(table, theta_max=[2 * v for v in robot.theta_max])
    with pytest.raises(ConfigError, match="give the theta bound; do not also state theta_max"):
        load_robot_table(other, path)
