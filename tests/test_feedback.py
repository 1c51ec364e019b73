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
