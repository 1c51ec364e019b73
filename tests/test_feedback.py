"""Feedback beyond position: velocity and torque through the transmission, both ways."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.transmission import Transmission, TransmissionConfig

RATIOS = st.floats(0.1, 200.0)
DIRS = st.sampled_from((1, -1))


@given(r=RATIOS, d=DIRS, q=st.floats(-3.0, 3.0), dq=st.floats(-20.0, 20.0))
def test_velocity_is_the_derivative_of_the_position_map(r, d, q, dq):
    """``joint_velocity`` of the motor's velocity (the time derivative of its reading,
    by a central difference of ``motor_position``) is the joint velocity."""
    tr = Transmission(TransmissionConfig(ratio=(r,), direction=(d,), offset_deg=(12.0,)), 1)
    h = 1e-6
    v_motor = (tr.motor_position(0, q + h * dq) - tr.motor_position(0, q - h * dq)) / (2 * h)
    assert tr.joint_velocity(0, v_motor) == pytest.approx(dq, rel=1e-6, abs=1e-6)


@given(r=RATIOS, d=DIRS, tau=st.floats(-500.0, 500.0))
def test_a_reported_motor_torque_maps_back_to_the_joint_torque(r, d, tau):
    """What the motor is sent for joint torque τ, reported back by the motor, is τ again
    (the torque a drive measures is torque at the motor, never its current)."""
    tr = Transmission(TransmissionConfig(ratio=(r,), direction=(d,)), 1)
    assert tr.joint_torque_measured(0, tr.motor_command(0, tau)) == pytest.approx(tau)


def test_power_is_the_same_on_both_sides():
    """Ideal gearing: τ_j · q̇_j = τ_m · q̇_m for a 9:1 reversed stage."""
    tr = Transmission(TransmissionConfig(ratio=(9.0,), direction=(-1,)), 1)
    tau_m, v_m = 2.0, 30.0
    p_joint = tr.joint_torque_measured(0, tau_m) * tr.joint_velocity(0, v_m)
    assert math.isclose(p_joint, tau_m * v_m)


# --------------------------------------------------------------------------- the record


def _logged_run(tmp_path, config, **overrides):
    from can_helpers import rig_config

    from hil.rig import run
    from hil.telemetry.mcap_io import read_log

    out = tmp_path / "run.mcap"
    cfg = rig_config(config, log={"enabled": True, "path": str(out)}, **overrides)
    rep = run(cfg, with_sim=True, quiet=True)
    return rep, read_log(out)


@pytest.mark.parametrize("profile", ["robstride", "moteus"])
def test_joint_state_carries_the_measured_feedback(tmp_path, profile):
    """A Robstride or moteus run records velocity, torque and temperature in /joint_state
    (the log's schema says so; moteus' query reads them, registers 0x002, 0x003, 0x00e);
    the joint velocity follows the recorded positions."""
    rep, log = _logged_run(tmp_path, f"config/sim_{profile}.toml", run={"duration_s": 0.5})
    assert not rep.stats.fault
    msgs = log.messages("/joint_state")
    assert len(msgs) == 200
    for m in msgs[1:]:
        assert len(m["dq"]) == len(m["tau_meas"]) == len(m["temp_c"]) == 2
        assert m["temp_c"] == [30.0, 30.0]
    # each cycle's dq and q come from the same feedback frame: the mean velocity over a
    # stretch equals the position change over it (to the position field's resolution)
    k0, k1 = 40, 120
    dt = (k1 - k0) * 0.0025
    for j in range(2):
        mean_dq = sum(m["dq"][j] for m in msgs[k0:k1]) / (k1 - k0)
        dq_pos = (msgs[k1]["q"][j] - msgs[k0]["q"][j]) / dt
        assert abs(mean_dq - dq_pos) < 0.05 * abs(dq_pos) + 0.01


@pytest.mark.parametrize(
    ("profile", "fields"),
    [("mit", ("dq", "tau_meas", "temp_c")), ("odrive", ("dq",)),
     ("moteus", ("dq", "tau_meas", "temp_c")), ("robstride", ("dq", "tau_meas", "temp_c"))],
)  # fmt: skip
def test_every_polled_profile_declares_the_feedback_its_replies_carry(profile, fields):
    """What each profile's replies carry beside the position (its vendor's reference: MIT
    velocity, torque and, in CubeMars' 8 bytes, temperature; ODrive's encoder estimates,
    velocity; moteus' query, velocity, torque and temperature; Robstride's all three): the
    record's optional fields."""
    from can_helpers import rig_config

    from hil.rig import feedback_fields

    assert feedback_fields(rig_config(f"config/sim_{profile}.toml")) == fields


def test_joint_state_keeps_its_contract_without_feedback(tmp_path):
    """The default protocol measures none of it: /joint_state is what it always was."""
    _, log = _logged_run(tmp_path, "config/demo.toml", run={"duration_s": 0.1})
    m = log.messages("/joint_state")[-1]
    assert set(m) == {"t", "cycle", "q", "q_d", "q_err"}


def test_the_monitor_shows_the_feedback_it_is_given():
    from hil.telemetry.monitor import MonitorView, render

    view = MonitorView("r")
    state = {"t": 1.0, "cycle": 400, "q": [0.1, 0.2], "q_d": [0.0, 0.0], "q_err": [0.1, 0.2]}
    view.latest = {"state": state | {"dq": [1.0, None], "temp_c": [41.5, None]}}
    plain = render(view, colour=False)
    assert "dq [deg/s]" in plain and "temp [°C]" in plain and "tau_m" not in plain
    assert "+57.3" in plain and "41.5" in plain  # 1 rad/s in deg/s
    view.latest = {"state": state}
    assert "temp" not in render(view, colour=False)


def test_two_profiles_fill_what_each_measures(tmp_path):
    """ODrive (velocity only) on joint 1, a CubeMars MIT motor on joint 2 (velocity,
    torque, temperature): the ODrive's joint has null torque and temperature in the log."""
    rep, log = _logged_run(tmp_path, "config/sim_two_buses.toml", run={"duration_s": 0.2})
    assert not rep.stats.fault
    m = log.messages("/joint_state")[-1]
    assert m["temp_c"][0] is None and m["temp_c"][1] == 30.0
    assert m["tau_meas"][0] is None and isinstance(m["tau_meas"][1], float)
    assert all(isinstance(v, float) for v in m["dq"])


def test_max_temperature_is_validated_at_load():
    from can_helpers import rig_config

    from hil.errors import ConfigError

    with pytest.raises(ConfigError, match="max_temperature_c"):
        rig_config("config/sim_robstride.toml", safety={"max_temperature_c": -5.0})
