"""Transmissions: joint space at the loop, motor space on the wire (hil/transmission.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from can_helpers import WireTap, demo_config, run_recorded
from hypothesis import given
from hypothesis import strategies as st

from hil.drives.base import JointIO
from hil.transmission import Transmission, TransmissionConfig

GEARED = {
    "ratio": (9.0, 6.0),
    "direction": (1, -1),
    "offset_deg": (0.0, 30.0),
    "motor_wrap_rad": (math.pi, 0.0),  # joint 1: a single-turn motor encoder (±pi)
}


@given(
    q=st.floats(-3.0, 3.0),
    tau=st.floats(-150.0, 150.0),
    ratio=st.floats(0.1, 100.0),
    d=st.sampled_from([1, -1]),
    off=st.floats(-90.0, 90.0),
    kt=st.sampled_from([0.0, 0.05, 2.0]),
)
def test_round_trips(q, tau, ratio, d, off, kt):
    tr = Transmission(TransmissionConfig((ratio,), (d,), (off,), (kt,)), 1)
    assert tr.joint_position(0, tr.motor_position(0, q)) == pytest.approx(q, abs=1e-9)
    assert tr.joint_torque(0, tr.motor_command(0, tau)) == pytest.approx(tau, rel=1e-12)
    # Power is conserved by an ideal gear: tau_j dq_j = tau_m dq_m (torque-taking drive).
    if kt == 0.0:
        dq_m = ratio * d * 1.0  # motor speed for 1 rad/s at the joint
        assert tr.motor_command(0, tau) * dq_m == pytest.approx(tau, rel=1e-12)


def test_a_wrapping_motor_is_unwrapped_over_many_turns():
    tr = Transmission(TransmissionConfig((9.0,), (-1,), (0.0,), (), (math.pi,)), 1)
    sim = Transmission(TransmissionConfig((9.0,), (-1,), (0.0,), (), (math.pi,)), 1)
    # 0 -> 90 deg at the joint in steps of 1 deg: 2.25 motor turns, the reading wraps twice
    for q in np.radians(np.arange(0.0, 90.5, 1.0)):
        m = sim.motor_position(0, q)
        assert -math.pi <= m < math.pi
        assert tr.joint_position(0, m) == pytest.approx(q, abs=1e-12)


def test_a_geared_rig_regulates_in_joint_space_and_the_wire_carries_motor_torque():
    """Same arm, gains and limits; motors behind 9:1 and 6:1 gears, one reversed, one
    offset, one with a single-turn encoder that wraps on the way to 45 deg (405 deg at the
    motor)."""
    base = {"run": {"lockstep": True, "duration_s": 3.0}}
    _, plain = run_recorded(demo_config(**base))
    cfg = demo_config(**base, transmission=GEARED)
    tap = WireTap(cfg)
    try:
        rep, geared = run_recorded(cfg)
        wire = tap.torques()
    finally:
        tap.close()
    assert not rep.faulted, rep.stats.fault
    # Joint space at the loop: the same closed loop, up to the motor-space quantisation
    # (encoder counts per motor turn, torque LSB per motor N m).
    assert np.max(np.abs(geared["q"] - plain["q"])) < math.radians(0.05)
    assert abs(math.degrees(geared["q"][-1, 0] - math.pi / 4)) < 1.0
    # On the wire: tau_motor = direction * tau_joint / ratio, rounded toward zero.
    lsb = cfg.protocol.torque_lsb
    ratio, direction = GEARED["ratio"], GEARED["direction"]
    by_cycle = {int(c) % 65536: k for k, c in enumerate(geared["cycle"])}
    checked = 0
    for node, c16, tau_m in wire:
        k = by_cycle.get(c16)
        if k is None:
            continue
        j = cfg.protocol.node_ids.index(node)
        expect = direction[j] * geared["tau"][k, j] / ratio[j]
        assert abs(tau_m) <= abs(expect) + 1e-12
        assert tau_m == pytest.approx(expect, abs=lsb)
        checked += 1
    assert checked > 1000


class _Member(JointIO):
    """A profile's joint I/O without frames: what a CompositeIO reads of its members."""

    def __init__(self, n: int) -> None:
        super().__init__(None, n)  # type: ignore[arg-type]
        self.sent: list[float] = []

    def startup(self, timeout_s: float, enable: bool) -> None: ...
    def begin_cycle(self, cycle: int) -> None: ...
    def on_frame(self, msg: object) -> None: ...
    def enable(self, timeout_s: float) -> None: ...
    def disable(self, timeout_s: float) -> None: ...
    def reset(self, timeout_s: float) -> None: ...

    def collect(self, cycle: int, timeout_s: float) -> bool:
        self._n_fresh = sum(self.fresh)
        return self._n_fresh == self.n

    def send_torques(self, tau, cycle: int) -> None:
        self.sent = list(tau)


@pytest.mark.parametrize("wrap", [False, True])
@pytest.mark.parametrize("geared", [False, True])
def test_a_composite_maps_unevenly_spread_joints_both_ways(geared, wrap):
    """Joints 1, 3, 4 on one member and 2 on another (not one slice): each reading lands
    on its joint through d·m/r + offset, each torque goes out as d·τ/(r·k_t), the members'
    states and counters come through."""
    from hil.drives.composite import CompositeIO
    from hil.protocols.state import DriveState

    cfg = TransmissionConfig(
        (5.0, 2.0, 9.0, 1.5) if geared else (),
        (-1, 1, -1, 1) if geared else (),
        (10.0, 0.0, -20.0, 5.0) if geared else (),
        (0.0, 0.1, 0.0, 0.0) if geared else (),
        (math.pi, 0.0, 0.0, 0.0) if wrap else (),
    )
    a, b = _Member(3), _Member(1)
    io = CompositeIO([(a, (0, 2, 3)), (b, (1,))], 4, Transmission(cfg, 4))
    a.q[:] = [0.3, -1.2, 2.5]
    b.q[:] = [0.7]
    a.fresh[:] = [True, False, True]
    b.fresh[:] = [True]
    a.drive_state[:] = [DriveState.ENABLED, DriveState.FAULT, DriveState.ENABLED]
    b.drive_state[:] = [DriveState.DISABLED]
    a.counters.rx_frames, b.counters.rx_frames, b.counters.bad_frames = 7, 5, 2
    io.collect(0, 0.0)
    r = cfg.ratio or (1.0,) * 4
    d = cfg.direction or (1,) * 4
    off = [math.radians(o) for o in (cfg.offset_deg or (0.0,) * 4)]
    kt = cfg.torque_constant or (0.0,) * 4
    motor = {0: 0.3, 2: -1.2, 3: 2.5, 1: 0.7}
    for j, m in motor.items():
        assert io.q[j] == pytest.approx(d[j] * m / r[j] + off[j], abs=1e-15)
    assert io.fresh == [True, True, False, True]
    assert io.drive_state == [DriveState.ENABLED, DriveState.DISABLED, DriveState.FAULT,
                              DriveState.ENABLED]  # fmt: skip
    assert (io.counters.rx_frames, io.counters.bad_frames) == (12, 2)
    tau = [4.0, -3.0, 2.0, -1.0]
    io.send_torques(tau, 0)

    def command(j: int) -> float:
        return d[j] * tau[j] / r[j] / (kt[j] or 1.0)

    assert a.sent == pytest.approx([command(0), command(2), command(3)], rel=1e-15)
    assert b.sent == pytest.approx([command(1)], rel=1e-15)
