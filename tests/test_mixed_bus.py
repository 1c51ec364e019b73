"""One bus, two drive profiles: a CiA 402 drive (joint 1) beside a default-protocol drive
(joint 2), both simulated, in one run (config/sim_mixed.toml)."""

from __future__ import annotations

import math
import time

import can
from can_helpers import ROOT, until

from hil.plugins import load_simulator
from hil.rig import run
from hil.runconfig import load_run_config


def test_mixed_bus_regulates_each_joint_and_neither_drive_obeys_the_other():
    cfg = load_run_config(ROOT / "config/sim_mixed.toml").with_overrides(
        run={"lockstep": True, "duration_s": 5.0},
        log={"enabled": False},
        bus={"channel": "test-mixed-bus"},
    )
    assert [g.profile for g in cfg.groups] == ["cia402", "hil"]
    nodes = []
    report = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=nodes.append)
    assert not report.faulted, report.stats.fault
    cia, dflt = nodes
    assert [d.node for d in cia.drives] == [1] and [d.node for d in dflt.drives] == [2]
    # Each joint within the paper's 1 degree band of q_d after 5 s (it settles in ~1.3 s).
    q = cia.plant.plant.q  # the arm both views act on
    for i, qd in enumerate(cfg.q_d):
        assert abs(math.degrees(q[i] - qd)) < 1.0, (i, math.degrees(q[i]))
    # Every frame of the other profile reached each drive and was ignored: counted as
    # foreign (at least the other host's SYNC each cycle), never as one of its own frames
    # that was bad (a CANopen drive answers a malformed SYNC with EMCY 0x8240).
    for node in (cia, dflt):
        c = node.counters
        assert c.foreign_frames > report.stats.cycles, (type(node).__name__, c)
        assert c.bad_frames == 0, (type(node).__name__, c)
    assert dflt.counters.rejected_setpoints == 0
    # |u| stayed inside the SP-SDc-ga bound on both joints (no clamp, no saturation).
    assert report.stats.clamp_events == 0
    assert all(m > 0 for m in report.stats.min_margin)


def test_another_twins_heartbeats_do_not_keep_a_dead_hosts_motor_alive():
    """Lockstep, an ODrive axis and an MIT motor on one bus: the host arms both, then dies.
    The axis' heartbeats go on (wall time) and reach the MIT twin, but they are not the
    host's: after silence_timeout_s of wall time the motor times out all the same."""
    from hil.protocols.mit import ENTER_MOTOR_MODE, MODELS, Codec
    from hil.protocols.odrive import AxisState, Cmd, decode_heartbeat, encode_u32, frame_id

    silence_s = 0.2
    cfg = load_run_config(ROOT / "config/sim_two_buses.toml").with_overrides(
        sim={"silence_timeout_s": silence_s, "heartbeat_period_s": 0.02},
        bus={"channel": "test-mixed-silence"},
    )
    ch = cfg.bus.channel
    host = can.Bus(interface="virtual", channel=ch)
    sim_buses = [can.Bus(interface="virtual", channel=ch) for _ in cfg.groups]
    odrive, mit = load_simulator().make_nodes(cfg, sim_buses, lockstep=True)
    threads = [node.start_thread() for node in (odrive, mit)]
    axis, motor = cfg.odrive.node_ids[0], cfg.mit.node_ids[0]
    codec = Codec(MODELS[cfg.mit.models[0]])
    try:
        for arb, data in [
            (frame_id(axis, Cmd.SET_AXIS_STATE), encode_u32(AxisState.CLOSED_LOOP_CONTROL)),
            (motor, ENTER_MOTOR_MODE),
            (motor, codec.encode_torque(1.0)),
        ]:
            host.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        assert until(lambda: mit.counters.commands == 1, 1.0)
        t_dead = time.monotonic()  # the host's last frame: it sends no more
        assert mit.motors[0].motor_mode and not mit.motors[0].timed_out
        assert until(lambda: mit.counters.timeouts == 1, silence_s + 1.0), mit.counters
        waited = time.monotonic() - t_dead
        assert waited >= silence_s, waited
        assert mit.plant.tau[0] == 0.0  # the motor's joint of the plant
        # the axis timed out too and kept reporting (IDLE, on wall time) meanwhile
        assert odrive.axes[0].state == AxisState.IDLE
        while host.recv(0) is not None:  # what the axis said while it was armed
            pass
        beats = []
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            msg = host.recv(0.05)
            if msg is not None and msg.arbitration_id == frame_id(axis, Cmd.HEARTBEAT):
                beats.append(decode_heartbeat(msg.data).state)
        assert beats and all(s == AxisState.IDLE for s in beats), beats
    finally:
        for node, t in zip((odrive, mit), threads):
            node.stop()
            t.join(2)
        for b in [host, *sim_buses]:
            b.shutdown()
