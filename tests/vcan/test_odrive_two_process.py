"""The ODrive CANSimple profile on real SocketCAN, as two processes: ``hil sim`` (the
simulated axes, firmware_sim/odrive_node.py, and the arm) and ``hil run`` (the host) on vcan0.

candump is decoded with the profile's own codec (hil/protocols/odrive.py) and the
``[transmission]`` table of the config: 40:1 and 10:1, torques and turns at the motor.
"""

from __future__ import annotations

import math
import signal
import time

import pytest
from rig import (
    CONFIG,
    KILL_WATCHDOG_S,
    KILLABLE,
    LOCKSTEP,
    TIMEOUT,
    VCAN_BUS,
    BusWatch,
    bus_order,
    fault_events,
    load_cfg,
    merged,
    realtime_sections,
    record_lockstep_run,
    start_holding_torque,
    stop_sim,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

BASE_CONFIG = CONFIG / "sim_odrive.toml"
RUN_S = 1.0  # 400 cycles: the numbers, not the settling (tests/test_odrive.py has that)


def _by_axis(frames, nodes, cmd):
    """Per axis, ``(t, data)`` of the frames with command id ``cmd`` (data None: an RTR)."""
    from hil.protocols.odrive import frame_id

    ids = {frame_id(n, cmd): n for n in nodes}
    out: dict[int, list] = {n: [] for n in nodes}
    for t, arb, data in frames:
        if arb in ids:
            out[ids[arb]].append((t, data))
    return out


@pytest.fixture(scope="module")
def odrive_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("odrive")
    sections = merged(LOCKSTEP, VCAN_BUS, {"run": {"duration_s": RUN_S}})
    cfg_path = write_config(tmp / "rig.toml", BASE_CONFIG, **sections)
    return record_lockstep_run(tmp, cfg_path, module_candump, "ODrive")


def test_odrive_two_processes_run_every_cycle_and_end_idle(odrive_run):
    cfg, log, run, sim = odrive_run["cfg"], odrive_run["log"], odrive_run["run"], odrive_run["sim"]
    steps = round(RUN_S / cfg.run.period_s)
    assert f"cycles {steps} " in run.stdout()
    assert "missed deadlines 0 (0 late wake-ups, 0 overruns), stale cycles 0" in run.stdout()
    assert log.complete and not fault_events(log)
    assert [d["state"] for d in sim["drives"]] == ["IDLE"] * 2, sim
    assert [d["torque"] for d in sim["drives"]] == [0.0, 0.0] and sim["tau"] == [0.0, 0.0]
    c = sim["counters"]
    assert c["torques"] == 2 * steps and c["ignored_torques"] == 0 and c["bad_frames"] == 0
    assert c["watchdog_trips"] == 0 and c["refused_states"] == 0, c
    host = summary(run)
    assert host["foreign"] == 0 and host["bad"] == 0 and host["stale"] == 0, host


def test_candump_decoded_by_the_odrive_codec_is_what_the_log_says(odrive_run):
    """Set_Input_Torque k carries cycle k's torque at the motor; the estimate answering the
    RTR of cycle k (start-up's for cycle 0) is its position, in turns at the motor."""
    from hil.protocols.odrive import Cmd, decode_estimates, decode_torque

    cfg, log = odrive_run["cfg"], odrive_run["log"]
    frames, moved = bus_order(odrive_run["frames"])
    steps = round(RUN_S / cfg.run.period_s)
    nodes = list(cfg.odrive.node_ids)
    torques = _by_axis(frames, nodes, Cmd.SET_INPUT_TORQUE)
    estimates = _by_axis(frames, nodes, Cmd.GET_ENCODER_ESTIMATES)
    logged_q = [m["q"] for m in log.messages("/joint_state")]
    logged_tau = [m["tau"] for m in log.messages("/control")]
    assert len(logged_q) == len(logged_tau) == steps
    ratio, direction = cfg.transmission.ratio, cfg.transmission.direction
    for j, node in enumerate(nodes):
        wire = [decode_torque(d) for _, d in torques[node]]
        assert len(wire) == steps, node
        # τ_motor = d · τ_joint / ratio, as float32: within half a float32 unit of it (a
        # double one ulp off the host's can round to the float32 beside it: 2^-23).
        want = [direction[j] * tau[j] / ratio[j] for tau in logged_tau]
        assert all(abs(w - x) <= 2**-23 * abs(x) for w, x in zip(wire, want)), node
        assert any(abs(w) > 0.5 for w in wire)  # real torques, not zeros
        rtrs = [t for t, d in estimates[node] if d is None]
        answers = [decode_estimates(d)[0] for _, d in estimates[node] if d is not None]
        assert len(rtrs) == len(answers) == steps, node  # one RTR per cycle, each answered
        joint = [direction[j] * p * 2 * math.pi / ratio[j] for p in answers]
        assert max(abs(a - q[j]) for a, q in zip(joint, logged_q)) < 1e-12, node
    print(f"\n  candump: {len(frames)} frames, {moved} out of send order in the log")


def test_sigkill_of_the_loop_trips_the_axis_watchdogs(hil, tmp_path, candump):
    """The axis watchdog, fed by Set_Input_Torque: after a SIGKILL of hil run each axis
    reports WATCHDOG_TIMER_EXPIRED and IDLE in its heartbeat within the watchdog timeout."""
    from hil.protocols.odrive import (
        WATCHDOG_TIMER_EXPIRED,
        AxisState,
        Cmd,
        decode_heartbeat,
        decode_torque,
        frame_id,
    )

    sections = merged(realtime_sections(BASE_CONFIG), VCAN_BUS, KILLABLE)
    cfg_path = write_config(tmp_path / "rig.toml", BASE_CONFIG, **sections)
    cfg = load_cfg(cfg_path)
    nodes = list(cfg.odrive.node_ids)
    ratio = {frame_id(n, Cmd.SET_INPUT_TORQUE): r for n, r in zip(nodes, cfg.transmission.ratio)}

    def torque_of(arb: int, data: bytes) -> float | None:
        return decode_torque(data) * ratio[arb] if arb in ratio else None  # |joint torque|

    watch = BusWatch(candump.path)
    sim, run = start_holding_torque(hil, cfg_path, watch, torque_of, tmp_path)
    run.kill(signal.SIGKILL)
    t_kill = time.time()  # candump's timestamps are wall-clock time too
    assert run.wait() == -signal.SIGKILL
    beat_ids = {frame_id(n, Cmd.HEARTBEAT): n for n in nodes}
    tripped: dict[int, float] = {}
    deadline = time.monotonic() + TIMEOUT
    while len(tripped) < len(nodes) and time.monotonic() < deadline:
        for ts, arb, data in watch.poll():
            if arb in beat_ids and decode_heartbeat(data).error & WATCHDOG_TIMER_EXPIRED:
                tripped.setdefault(beat_ids[arb], ts)
        time.sleep(0.1)
    assert len(tripped) == len(nodes), f"watchdog expired on {sorted(tripped)} only"
    time.sleep(0.5)  # a few heartbeats in IDLE
    report = stop_sim(sim)
    candump.stop()
    frames, _ = bus_order(candump.frames())
    torques = _by_axis(frames, nodes, Cmd.SET_INPUT_TORQUE)
    beats = _by_axis(frames, nodes, Cmd.HEARTBEAT)
    for node in nodes:
        t_last, last = torques[node][-1][0], decode_torque(torques[node][-1][1])
        assert t_last <= t_kill + 0.05, node  # nothing fed the watchdog after the kill
        hbs = [(t, decode_heartbeat(d)) for t, d in beats[node]]
        assert any(h.state == AxisState.CLOSED_LOOP_CONTROL for t, h in hbs if t < t_kill)
        assert tripped[node] > t_kill - 0.05
        delay = tripped[node] - t_last
        print(f"\n  axis {node}: last torque {last:+.3f} N m; watchdog {KILL_WATCHDOG_S} s, "
              f"WATCHDOG_TIMER_EXPIRED {delay:.3f} s after it")  # fmt: skip
        # expired after the timeout, reported within the heartbeat period plus the guest's slack
        assert KILL_WATCHDOG_S - 0.05 <= delay <= KILL_WATCHDOG_S + 1.0
        after = [h for t, h in hbs if t >= tripped[node]]
        assert after and all(h.state == AxisState.IDLE and h.error for h in after), after
    assert any(abs(decode_torque(torques[n][-1][1])) > 0.01 for n in nodes)
    assert report["counters"]["watchdog_trips"] == 2, report
    assert [d["state"] for d in report["drives"]] == ["IDLE"] * 2, report
    assert [d["torque"] for d in report["drives"]] == [0.0, 0.0] and report["tau"] == [0.0, 0.0]
