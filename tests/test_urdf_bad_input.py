"""Bad URDF robots: one line naming the problem, exit 2, nothing started (no frame sent)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_bad_input import taps

pytest.importorskip("pinocchio", reason="robots from a URDF need pin (pip install pin)")

from hil.cli import main
from hil.urdf import URDF_MAX_BYTES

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


def _edit(old: str, new: str) -> str:
    """arm3dof.urdf with the first ``old`` (in link 'column' or joint 'yaw') made ``new``."""
    assert old in URDF
    return URDF.replace(old, new, 1)


# Each once loaded (urdfdom printed errors, dropped the link's inertial, loaded the rest) or
# died on a message naming no key. Rules: ROS URDF XML spec, link/inertial, joint.
COLUMN = r"arm3dof\.urdf: link 'column' "
EDITS = {
    "mass not a number": ('"3.0"', '"heavy"', COLUMN + r'<mass value="heavy"> is not a finite'),
    "mass nan": ('"3.0"', '"nan"', COLUMN + r'<mass value="nan"> is not a finite number'),
    "mass missing": ('<mass value="3.0"/>', "", COLUMN + r"<inertial> needs one <mass>"),
    "mass zero": ('"3.0"', '"0"', COLUMN + r'<mass value="0"> is not > 0: give its mass in kg'),
    "mass negative": ('"3.0"', '"-3"', COLUMN + r'<mass value="-3"> is not > 0'),
    "inertia inf": ('iyy="0.0225"', 'iyy="inf"', COLUMN + r'<inertia iyy="inf"> is not a finite'),
    "inertia negative": ('iyy="0.0225"', 'iyy="-1"', COLUMN + r'<inertia iyy="-1"> is not > 0'),
    "inertia not positive definite": (
        'ixy="0"',
        'ixy="5"',
        COLUMN + r"<inertia> is not positive definite \(principal moments -4\.978",
    ),
    "inertia breaks the triangle inequality": (
        'izz="0.0225"',
        'izz="0.05"',
        COLUMN + r"<inertia> principal moments 0\.0225, 0\.0225, 0\.05 kg m\^2 break the tri",
    ),
    "inertial origin": ('"0 0 0.15"', '"0 0 nan"', COLUMN + r'<origin xyz="0 0 nan"> is not 3'),
    "axis zero": ('xyz="0 0 1"', 'xyz="0 0 0"', r"joint 'yaw' <axis xyz=\"0 0 0\"> is zero: give"),
    "limits reversed": (
        'lower="-2.967" upper="2.967"',
        'lower="2.967" upper="-2.967"',
        r"joint 'yaw' <limit lower=\"2\.967\" upper=\"-2\.967\"> is an empty range",
    ),
    "effort negative": (
        'effort="20"',
        'effort="-20"',
        r"joint 'yaw' <limit effort=\"-20\"> is not",
    ),
    # past hil's checks, urdfdom's own report (7 lines on fd 2) is one line's detail
    "urdfdom's error": (
        '<child link="column"/>',
        '<child link="colum"/>',
        r"malformed URDF \(Failed to build tree: child link \[colum\] of joint \[yaw\] not found",
    ),
}
CASES |= {k: (_edit(old, new), ("", ""), pattern) for k, (old, new, pattern) in EDITS.items()}
CASES["not a robot"] = (
    URDF.replace("<robot ", "<robt ").replace("</robot>", "</robt>"),
    ("", ""),
    r"malformed URDF, root <robt>: a URDF is one <robot>",
)
CASES["duplicate joint"] = (URDF, ('"elbow"]', '"shoulder"]'), r"'shoulder' is named twice")
# Well-formed, and just past the cap: refused by its size before it is parsed
PAD = "<!-- " + "x" * (URDF_MAX_BYTES - len(URDF)) + " -->\n"
CASES["beyond the size cap"] = (
    URDF.replace("<robot ", PAD + "<robot ", 1),
    ("", ""),
    r"arm3dof\.urdf: 4\.0 MB, beyond the 4 MB a robot's URDF needs",
)


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_urdf_robot_is_one_line_exit_2_and_nothing_sent(tmp_path, capfd, case):
    """capfd: urdfdom writes to file descriptor 2 itself, past sys.stderr."""
    urdf, edit, pattern = CASES[case]
    rig, channel = _rig(tmp_path, urdf, edit)
    with taps(channel) as frames:
        code = main(["demo", "--config", str(rig), "--lockstep", "--duration", "1"])
    err = capfd.readouterr().err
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
    from hil.errors import ConfigError
    from hil.loaders import load_robot, load_robot_table
    from hil.runconfig import _jsonable

    path = CONFIG / "robots" / "ur5e.toml"
    robot = load_robot(path)
    table = _jsonable(robot)
    again = load_robot_table(table, path)
    assert again.theta_max == robot.theta_max and again.theta == robot.theta
    other = dict(table, theta_max=[2 * v for v in robot.theta_max])
    with pytest.raises(ConfigError, match="give the theta bound; do not also state theta_max"):
        load_robot_table(other, path)


def test_chain_refuses_a_repeated_or_empty_joint_name():
    """Chain on its own (a robot table bypassing the loader): once an IndexError."""
    from hil.errors import ConfigError
    from hil.urdf import Chain

    path = CONFIG / "robots" / "arm3dof.urdf"
    with pytest.raises(ConfigError, match=r"robot\.joints\[1\]: 'yaw' is listed twice"):
        Chain(path, ("yaw", "yaw"))
    with pytest.raises(ConfigError, match=r"robot\.joints\[0\] is empty"):
        Chain(path, ("", "yaw"))


def test_an_inertial_pinocchio_lost_is_refused_after_loading(tmp_path, capfd, monkeypatch):
    """Defence in depth: with a laxer number check (Python's float reads 3_0 as 30, urdfdom
    refuses it and drops the inertial), the masses compared after loading still refuse."""
    import hil.urdf

    monkeypatch.setattr(hil.urdf, "_NUMBER", re.compile(r"\S+"))
    rig, channel = _rig(tmp_path, _edit('"3.0"', '"3_0"'))
    with taps(channel) as frames:
        code = main(["demo", "--config", str(rig), "--lockstep", "--duration", "1"])
    err = capfd.readouterr().err
    assert code == 2 and frames == []
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert re.search(r"link 'column': mass 30 kg in the XML, 0 kg in Pinocchio's model", err), err


def test_stderr_is_restored_after_a_refused_urdf(tmp_path, capfd):
    """fd 2 is redirected only around Pinocchio's parse: later output still reaches it."""
    import os

    from hil.errors import ConfigError
    from hil.urdf import Chain

    bad = tmp_path / "bad.urdf"
    bad.write_text(_edit('<child link="column"/>', '<child link="colum"/>'))
    with pytest.raises(ConfigError, match="child link"):
        Chain(bad, ("yaw",))
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "after\n"
