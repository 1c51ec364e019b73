"""Config loading: every mistake is one ConfigError naming the file and the key."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
from conftest import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.errors import ConfigError
from hil.loaders import load_controller, load_experiment, load_robot


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_paper_configs_load(paper_experiment):
    exp = paper_experiment
    assert set(exp.controllers) == {"spsdc-ga", "l00", "sk97"}
    assert exp.period_s == 0.0025
    assert exp.q_d == pytest.approx((0.7853981633974483,) * 2)


@pytest.mark.parametrize(
    ("replace", "by", "expected"),
    [
        (
            "K_P = [2100.0, 225.0]",
            "K_P = [2100.0, 225.0]\nK_I = 3",
            "controller: unknown key 'K_I'",
        ),
        ("epsilon = 3.0", "", "controller.epsilon: missing required key"),
        ("epsilon = 3.0", 'epsilon = "3"', "controller.epsilon: expected a number"),
        ("K_D = [50.0, 8.0]", "K_D = [50.0, true]", "controller.K_D[1]: expected a number"),
        ('sat_P = "sat"', 'sat_P = "cubic"', "controller.sat_P: expected one of 'sat', 'tanh'"),
        ("M_P = [30.0, 3.0]", "M_P = [30.0]", "M_P must have 2 entries"),
        ("A = [80.0, 60.0]", "A = [80.0, -60.0]", "A must be all positive"),
        ("K_P = [2100.0, 225.0]", "K_P = [2100.0, 225.0", "malformed TOML"),
    ],
)
def test_controller_file_errors_name_file_and_key(tmp_path, root, replace, by, expected):
    text = (root / "config/spsdc_ga.toml").read_text()
    assert replace in text
    p = write(tmp_path, "c.toml", text.replace(replace, by))
    with pytest.raises(ConfigError) as ei:
        load_controller(p)
    assert str(p) in str(ei.value)
    assert expected in str(ei.value)


def test_robot_file_errors(tmp_path, root):
    text = (root / "config/robot_arm2dof.toml").read_text()
    p = write(tmp_path, "r.toml", text.replace("mu_M = 2.533", "mu_M = 0.01"))
    with pytest.raises(ConfigError, match=r"robot.property1: need 0 < mu_m <= mu_M"):
        load_robot(p)
    p = write(tmp_path, "r.toml", text.replace("[robot.plant]", "[robot.plant]\nmass3 = 1"))
    with pytest.raises(ConfigError, match=r"robot.plant: unknown key 'mass3'"):
        load_robot(p)
    p = write(tmp_path, "r.toml", text + "\n[extra]\nx = 1\n")
    with pytest.raises(ConfigError, match="unknown top-level key 'extra'"):
        load_robot(p)


def test_missing_and_mismatched_references(tmp_path, root):
    with pytest.raises(ConfigError, match="config file not found"):
        load_experiment(tmp_path / "nope.toml")
    exp = (root / "config/experiment_paper.toml").read_text()
    cfg = (root / "config").as_posix()
    exp = exp.replace('"robot_arm2dof.toml"', f'"{cfg}/robot_arm2dof.toml"')
    p = write(tmp_path, "e.toml", exp.replace('"spsdc_ga.toml"', f'"{cfg}/l00.toml"'))
    with pytest.raises(ConfigError, match="points to a 'l00' controller"):
        load_experiment(p)


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(max_size=300))
def test_config_fuzz_raises_only_config_errors(tmp_path, text):
    p = tmp_path / "fuzz.toml"
    p.write_text(text)
    for loader in (load_controller, load_robot, load_experiment):
        with contextlib.suppress(ConfigError):
            loader(p)


@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.dictionaries(
        st.sampled_from(["kind", "K_P", "K_D", "A", "B", "Gamma", "epsilon", "M_P", "M_D", "M_a"]),
        st.one_of(
            st.just("spsdc-ga"),
            st.floats(allow_nan=False),
            st.integers(),
            st.lists(st.floats(min_value=-10, max_value=10), max_size=3),
            st.booleans(),
        ),
    )
)
def test_structured_fuzz_raises_only_config_errors(tmp_path, table):
    import json

    lines = ["[controller]"] + [f"{k} = {json.dumps(v)}" for k, v in table.items()]
    p = tmp_path / "fuzz.toml"
    p.write_text("\n".join(lines).replace("Infinity", "inf"))
    with contextlib.suppress(ConfigError):
        load_controller(p)


# --------------------------------------------------------------------------- overrides


def test_an_override_in_python_is_converted_and_checked_as_toml_is():
    """``with_overrides`` (and ``hil.api.load``) once put ``"damping"`` into the config as
    a string, which the fault reaction compares against its enum: it braked with zero."""
    from hil.api import load
    from hil.runconfig import load_run_config
    from hil.safety import FaultReaction

    demo = ROOT / "config" / "demo.toml"
    cfg = load_run_config(demo)
    damping = {"fault_reaction": "damping", "damping": (40.0, 4), "damping_torque_max": [30, 3]}
    got = cfg.with_overrides(safety=damping).safety
    assert got.fault_reaction is FaultReaction.DAMPING
    assert got.damping == (40.0, 4.0) and got.damping_torque_max == (30.0, 3.0)
    assert all(type(v) is float for v in got.damping + got.damping_torque_max)
    bad = [
        ({"fault_reaction": "dampng"}, "safety.fault_reaction: expected one of 'zero'"),
        ({"fault_reaction": "damping"}, "safety.damping and safety.damping_torque_max need 2"),
        ({"tau_max": "150"}, "safety.tau_max: expected list of float"),
        ({"tau_max": (150.0, float("nan"))}, r"safety.tau_max\[1\]: expected a finite number"),
        ({"stale_limt": 3}, "safety: unknown key 'stale_limt'"),
    ]
    for fields, message in bad:
        with pytest.raises(ConfigError, match=message):
            cfg.with_overrides(safety=fields)
    with pytest.raises(ConfigError, match=r"run\.lockstep: expected true or false"):
        load(demo, run={"lockstep": 1})


def test_an_override_is_held_to_the_checks_across_tables_the_file_is():
    """``hil.load(path, safety={"tau_max": ...})`` once took a limit above the actuator's
    T_i (150 / 15 N m in the robot file) that the same key in the TOML file is refused
    for: the host clamp then let it through."""
    from hil.api import load

    demo = ROOT / "config" / "demo.toml"
    one = ((-170.0, 170.0),)
    bad = [
        ({"safety": {"tau_max": (1000.0, 10.0)}}, r"tau_max\[0\] = 1000 N m exceeds .* T = 150"),
        ({"safety": {"tau_max": (100.0,), "soft_limits_deg": one}}, "tau_max must have 2"),
        ({"run": {"q_d_deg": (200.0, 0.0)}}, r"run.q_d_deg\[0\] = 200 deg is outside the soft"),
        ({"safety": {"soft_limits_deg": ((-10.0, 10.0), *one)}}, "outside the soft limits"),
        ({"transmission": {"ratio": (1.0,)}}, "transmission.ratio"),
        ({"run": {"robot": "other.toml"}}, r"run.robot: the robot, controller and drives are"),
        ({"run": {"drives": ()}}, r"run.drives: the robot"),
    ]
    for tables, message in bad:
        with pytest.raises(ConfigError, match=message) as err:
            load(demo, **tables)
        assert str(err.value).startswith(f"{demo}: cannot override ")
    ok = load(demo, safety={"tau_max": (150.0, 15.0)}).safety.tau_max  # at the bound: allowed
    assert ok == (150.0, 15.0)


def test_soft_limits_beyond_the_arms_reachable_range_are_refused():
    """The regressor bounds (B_G, the certificate's) are computed over the reachable ranges
    (the URDF's limits here, ±120° on joint 2): soft limits beyond them once let an arm
    started fast leave the ranges before a trip, |u| past the printed bound and past T."""
    from hil.runconfig import load_run_config

    path = ROOT / "config" / "arm3dof.toml"
    cfg = load_run_config(path)
    inside = ((-165.0, 165.0), (-119.0, 119.0), (-145.0, 145.0))
    assert cfg.with_overrides(safety={"soft_limits_deg": inside})
    wide = ((-165.0, 165.0), (-125.0, 119.0), (-145.0, 145.0))
    message = (r"safety.soft_limits_deg\[1\] = \[-125, 119\] deg reaches beyond joint 2's "
               r"reachable range \[-119.977, 119.977\] deg")  # fmt: skip
    with pytest.raises(ConfigError, match=message):
        cfg.with_overrides(safety={"soft_limits_deg": wide})


@pytest.mark.parametrize(
    "old,new,message",
    [
        # each once started the rig and then died on a traceback, torque already sent
        ("g = 9.81", "g = 1e10", r"robot.plant: g must be in \[0, 100\]"),
        ("g = 9.81", "g = -9.81", r"robot.plant: g must be in \[0, 100\]"),
        ("viscous = [2.288, 0.175]", "viscous = [-50.0, -5.0]", "viscous must be >= 0"),
        ("substeps = 2 ", "substeps = 100000000 ", r"substeps must be in \[1, 1000\]"),
        ('joints = ["shoulder", "elbow"]', 'joints = ["a", "a"]', "'a' is named twice"),
        ('joints = ["shoulder", "elbow"]', 'joints = ["", "elbow"]', r"joints\[0\] is empty"),
    ],
)
def test_robot_values_no_arm_has_are_refused(tmp_path, root, old, new, message):
    text = (root / "config/robot_arm2dof.toml").read_text()
    assert old in text
    with pytest.raises(ConfigError, match=message):
        load_robot(write(tmp_path, "r.toml", text.replace(old, new)))


@pytest.mark.parametrize(
    "tables,message",
    [
        ({"sim": {"dq0_deg_s": (1e300, 0.0)}}, r"sim.dq0_deg_s entries must be within ±3600"),
        ({"sim": {"q0_deg": (1e6, 0.0)}}, r"sim.q0_deg entries must be within ±3600"),
        ({"transmission": {"ratio": (1e300, 1.0)}}, r"ratio must be in \[0.001, 10000\]"),
        ({"transmission": {"ratio": (1e-300, 1.0)}}, r"ratio must be in \[0.001, 10000\]"),
    ],
)
def test_run_values_no_rig_has_are_refused(root, tables, message):
    from hil.runconfig import load_run_config

    with pytest.raises(ConfigError, match=message):
        load_run_config(root / "config" / "demo.toml").with_overrides(**tables)


def test_two_bus_tables_on_one_channel_are_refused(tmp_path, root):
    """Each group's I/O would see the other's frames as a foreign node's: refused on load,
    not found out when the drives are enabled."""
    import shutil

    from hil.runconfig import load_run_config

    folder = shutil.copytree(root / "config", tmp_path / "config")
    rig = folder / "sim_two_buses.toml"
    rig.write_text(rig.read_text().replace('"hil-two-can1"', '"hil-two-can0"'))
    with pytest.raises(ConfigError, match=r"\[buses.can1\] and \[bus\] are both "
                       r"virtual channel 'hil-two-can0': one bus, one table"):  # fmt: skip
        load_run_config(rig)
