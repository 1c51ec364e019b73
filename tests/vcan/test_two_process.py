"""The two-process rig on real SocketCAN: ``hil sim`` and ``hil run`` as separate processes.

Each test starts its own ``hil sim`` (simulated drives and arm) and ``hil run`` (the
control loop) as python processes talking through python-can's socketcan interface
on vcan0, with a per-test config written into tmp_path from ``config/sim_vcan.toml``.
"""

from __future__ import annotations

import math
import re
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from rig import (
    CONFIG,
    KILL_WATCHDOG_S,
    KILLABLE,
    LOCKSTEP,
    TIMEOUT,
    BusWatch,
    all_described,
    assert_ran_every_cycle,
    cycles_line,
    fault_events,
    load_cfg,
    merged,
    realtime_sections,
    record_lockstep_run,
    start_holding_torque,
    start_rig,
    stop_sim,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

BASE_CONFIG = CONFIG / "sim_vcan.toml"
DBC = CONFIG / "hil_protocol.dbc"


# --------------------------------------------------------------------------- results


def reference(cfg):
    """The CAN-free closed loop with the wire's quantizers (as in tests/test_can_loop.py)."""
    from hil.controllers import make_controller
    from hil.experiment import closed_loop, quantizer
    from hil.model import make_model
    from hil.plugins import load_simulator

    model = make_model(cfg.robot)
    ctrl = make_controller(model, cfg.gains, cfg.run.period_s, cfg.q_d)
    plant = load_simulator().make_plant(cfg.robot)
    return closed_loop(
        ctrl,
        plant,
        [math.radians(v) for v in cfg.sim.q0_deg],
        round(cfg.run.duration_s / cfg.run.period_s),
        cfg.robot.torque_bounds,
        position_quantizer=quantizer(2 * math.pi / cfg.protocol.counts_per_rev),
        torque_quantizer=quantizer(cfg.protocol.torque_lsb, toward_zero=True),
    )


def assert_matches_reference(log, cfg) -> None:
    """Every cycle of the MCAP log equals the CAN-free reference to float precision."""
    import numpy as np

    from hil.telemetry.mcap_io import to_trajectory

    tr = to_trajectory(log)
    ref = reference(cfg)
    steps = len(ref.t)
    assert list(tr.meta["cycles"]) == list(range(steps))
    assert np.max(np.abs(tr.q - ref.q)) < 1e-12
    assert np.max(np.abs(tr.u - ref.u)) < 1e-9
    # The log's tau is the clamped torque before the wire's rounding toward zero: at most
    # one LSB more in magnitude than what the drive applied, never less.
    d = np.abs(tr.tau) - np.abs(ref.tau)
    assert d.min() >= -1e-9 and d.max() < cfg.protocol.torque_lsb + 1e-9
    assert np.max(np.abs(tr.theta_hat - ref.theta_hat)) < 1e-12
    assert np.max(np.abs(tr.phi_c - ref.phi_c)) < 1e-12


def lockstep_config(path: Path, duration_s: float, **extra: dict[str, Any]) -> Path:
    return write_config(
        path, BASE_CONFIG, **merged(LOCKSTEP, {"run": {"duration_s": duration_s}}, extra)
    )


# --------------------------------------------------------------------------- 1 + 3: lockstep


PAPER_S = 4.0  # simulated seconds: SP-SDc-ga settles in about 1 s


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory, module_candump):
    """The paper's experiment, hil sim --lockstep + hil run --lockstep, recorded by candump."""
    tmp = tmp_path_factory.mktemp("paper")
    return record_lockstep_run(
        tmp, lockstep_config(tmp / "rig.toml", PAPER_S), module_candump, "default profile"
    )


def test_lockstep_two_processes_reproduce_the_paper_experiment(paper_run):
    import numpy as np

    from hil.trajectory import summarize
    from hil.tuning import check

    cfg, log, run = paper_run["cfg"], paper_run["log"], paper_run["run"]
    steps = assert_ran_every_cycle(paper_run, PAPER_S)
    assert "stale cycles 0, clamp events 0" in run.stdout()
    assert_matches_reference(log, cfg)

    # SP-SDc-ga's claims (paper section 5, eq. 5): regulation in about one second, and
    # |u_i| <= M_Pi + M_Di + B^Ma_gi < T_i at every sample, so the actuators never saturate.
    from hil.telemetry.mcap_io import to_trajectory

    tr = to_trajectory(log)
    s = summarize(tr)
    assert s["settle_time_s"] is not None and 0.5 <= s["settle_time_s"] <= 2.0, s
    assert max(abs(e) for e in s["final_error_deg"]) < 1.0, s
    bound = np.array(check(cfg.robot, cfg.gains).input_bound)
    assert bound == pytest.approx([30 + 50 + 53, 3 + 6 + 3])
    assert np.all(bound < np.array(cfg.robot.torque_bounds))
    assert np.all(np.abs(tr.u) <= bound + 1e-9)
    assert s["clamp_events"] == 0

    # The drives obeyed every set-point and were disabled at the end.
    sim = paper_run["sim"]
    assert [d["state"] for d in sim["drives"]] == ["DISABLED", "DISABLED"], sim
    assert [d["torque"] for d in sim["drives"]] == [0.0, 0.0], sim
    assert sim["counters"]["syncs"] >= steps
    assert sim["counters"]["bad_frames"] == 0 and sim["counters"]["rejected_setpoints"] == 0, sim
    assert summary(run)["foreign"] == 0 and summary(run)["bad"] == 0


def test_candump_torque_frames_are_what_the_log_says_went_on_the_wire(paper_run):
    import cantools

    cfg, log, frames = paper_run["cfg"], paper_run["log"], paper_run["frames"]
    db = cantools.database.load_file(str(DBC))
    nodes = list(cfg.protocol.node_ids)
    torque_ids = {cfg.protocol.torque_base + n: n for n in nodes}
    on_wire: dict[tuple[int, int], float] = {}
    for f in frames:
        if f.arbitration_id in torque_ids:
            sig = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
            key = (torque_ids[f.arbitration_id], int(sig["cycle"]))
            assert key not in on_wire, f"two torque frames for node/cycle {key}"
            on_wire[key] = float(sig["torque"])
    logged: dict[tuple[int, int], float] = {}
    for m in log.messages("/control"):
        for node, tau in zip(nodes, m["tau"]):
            logged[(node, m["cycle"] & 0xFFFF)] = tau
    steps = round(PAPER_S / cfg.run.period_s)
    assert len(logged) == len(nodes) * steps
    # and the shutdown's cycle of zero set-points, after the last logged one, before DISABLE
    shutdown = {(n, steps & 0xFFFF) for n in nodes}
    assert on_wire.keys() == logged.keys() | shutdown
    assert all(on_wire[k] == 0.0 for k in shutdown)
    lsb = cfg.protocol.torque_lsb
    worst = max(abs(on_wire[k] - logged[k]) for k in logged)
    assert worst <= lsb * (1 + 1e-6), f"worst torque mismatch {worst} N m"
    assert any(abs(v) > 1.0 for v in on_wire.values())  # real torques, not zeros


# --------------------------------------------------------------------------- 4: injection


def test_foreign_and_garbage_frames_are_not_obeyed(hil, tmp_path, candump, cansend):
    from hil.telemetry.mcap_io import read_log

    cfg_path = lockstep_config(tmp_path / "rig.toml", 3.0)
    out = tmp_path / "run.mcap"
    watch = BusWatch(candump.path)
    sim, run = start_rig(hil, cfg_path, out, lockstep=True)
    watch.wait_sync(100, sim, run, timeout=3 * TIMEOUT)
    now16 = watch.last_sync & 0xFFFF
    # (A well-formed set-point for one of our drives is another master's: the host latches
    # FOREIGN_MASTER on it; tests/test_bus_attacks.py and the fault matrix cover that.)
    injected = [
        f"203#40420F00{now16 & 0xFF:02X}{now16 >> 8:02X}0000",  # node 3: not configured
        "201#DEADBE",  # a torque id with 3 bytes: not a torque frame
        "555#0011223344556677",  # nobody's id
    ]
    for frame in injected:
        cansend(frame)
    watch.poll()
    watch.wait_sync(watch.last_sync + 20, sim, run)  # the loop kept running after them all
    rc = run.wait(timeout=3 * TIMEOUT)
    report = stop_sim(sim)
    candump.stop()
    assert rc == 0, all_described([run, sim])
    print(f"\n  injected at SYNC {now16}: {cycles_line(run)}")

    # The injected frames were on the bus while the loop ran: SYNCs before and after each.
    frames = [(f.arbitration_id, f.data.hex().upper()) for f in candump.frames()]
    syncs = [i for i, (arb, _) in enumerate(frames) if arb == 0x010]
    for frame in injected:
        arb, data = frame.split("#")
        i = frames.index((int(arb, 16), data))
        assert syncs[0] < i < syncs[-1], frame

    # Nothing moved the arm: the trajectory is still the CAN-free reference, exactly.
    cfg, log = load_cfg(cfg_path), read_log(out)
    assert log.complete
    assert not fault_events(log)
    assert_matches_reference(log, cfg)

    # Both sides counted them: the drives dropped the torque frame they cannot decode and
    # read the two ids of no node of theirs as other devices' frames; the host saw two that
    # are not its to read and one torque id it cannot decode (a warning).
    counters = report["counters"]
    assert counters["rejected_setpoints"] == 0, report
    assert counters["bad_frames"] == 1 and counters["foreign_frames"] >= 2, report
    host = summary(run)
    assert host["foreign"] == 2 and host["bad"] == 1, host
    warned = [e for e in log.messages("/events") if e["code"] == "bad_frame"]
    assert warned and "0x201" in warned[0]["text"], log.messages("/events")
    assert [d["state"] for d in report["drives"]] == ["DISABLED", "DISABLED"], report


# --------------------------------------------------------------------------- real time


TIMING_FAULTS = ("FEEDBACK_LOST", "DRIVE_TIMEOUT", "OVERRUN")


def realtime_config(path: Path, duration_s: float, **extra: dict[str, Any]) -> Path:
    sections = merged(realtime_sections(BASE_CONFIG), {"run": {"duration_s": duration_s}}, extra)
    return write_config(path, BASE_CONFIG, **sections)


def test_real_time_two_processes_regulate_or_end_in_a_timing_fault(hil, tmp_path):
    import numpy as np

    from hil.telemetry.mcap_io import read_log, to_trajectory
    from hil.tuning import check

    cfg_path = realtime_config(tmp_path / "rig.toml", 4.0)
    out = tmp_path / "run.mcap"
    sim, run = start_rig(hil, cfg_path, out, lockstep=False)
    rc = run.wait(timeout=3 * TIMEOUT)
    report = stop_sim(sim)
    assert rc in (0, 4), all_described([run, sim])
    cfg = load_cfg(cfg_path)
    log = read_log(out)
    assert log.complete
    tr = to_trajectory(log)
    assert len(tr.t) > 0
    # Whatever the timing, |u| stays within the paper's bound and tau within tau_max.
    assert np.all(np.abs(tr.u) <= np.array(check(cfg.robot, cfg.gains).input_bound) + 1e-9)
    assert np.all(np.abs(tr.tau) <= np.array(cfg.safety.tau_max) + 1e-12)
    faults = fault_events(log)
    m = re.search(r"^FAULT latched \((\w+)\) at cycle (\d+)", run.stdout(), re.M)
    if rc == 0:
        assert m is None and not faults, run.describe()
        assert np.degrees(np.abs(tr.q_err[-1])).max() < 2.0, tr.q_err[-1]
    else:
        assert m is not None and m.group(1) in TIMING_FAULTS, run.describe()
        assert faults and faults[0]["code"] == f"fault_{m.group(1).lower()}", faults
        after = tr.meta["cycles"] >= int(m.group(2))
        assert np.all(tr.tau[after] == 0.0)  # the fault reaction: zero torque on the wire
    outcome = m.group(0) if m else "no fault"
    print(f"\n  real time: exit {rc}, {len(tr.t)} cycles logged, {outcome}")
    # Ended by the host (disabled) or by the drives' own watchdog: no torque either way.
    assert all(d["state"] in ("DISABLED", "TIMEOUT") for d in report["drives"]), report
    assert [d["torque"] for d in report["drives"]] == [0.0, 0.0] and report["tau"] == [0.0, 0.0]


def test_sigkill_of_the_loop_trips_the_drive_watchdogs(hil, tmp_path, candump):
    import cantools

    watchdog_s = KILL_WATCHDOG_S
    cfg_path = realtime_config(tmp_path / "rig.toml", 600.0, **KILLABLE)
    cfg = load_cfg(cfg_path)
    nodes = list(cfg.protocol.node_ids)
    db = cantools.database.load_file(str(DBC))
    watch = BusWatch(candump.path)
    torque_ids = {cfg.protocol.torque_base + n for n in nodes}

    def torque_of(arb: int, data: bytes) -> float | None:
        return db.decode_message(arb, data)["torque"] if arb in torque_ids else None

    # No log: one process fewer to start (the recorder), and a killed run's log is not the point.
    sim, run = start_holding_torque(hil, cfg_path, watch, torque_of, tmp_path)
    run.kill(signal.SIGKILL)
    t_kill = time.time()  # candump's timestamps are wall-clock time too
    assert run.wait() == -signal.SIGKILL

    emcy = {cfg.protocol.emcy_base + n: n for n in nodes}
    timed_out: dict[int, float] = {}
    deadline = time.monotonic() + TIMEOUT
    while len(timed_out) < len(nodes) and time.monotonic() < deadline:
        for ts, arb, data in watch.poll():
            if arb in emcy:
                sig = db.decode_message(arb, data, decode_choices=False)
                # heartbeat error, CiA 301 register: generic + communication; TIMEOUT
                assert (sig["code"], sig["error_register"], sig["state"]) == (0x8130, 0x11, 4), sig
                timed_out[emcy[arb]] = ts
        time.sleep(0.1)
    assert len(timed_out) == len(nodes), f"EMCY from {sorted(timed_out)} only\n{sim.describe()}"
    time.sleep(1.0)  # a few heartbeats in TIMEOUT
    report = stop_sim(sim)
    candump.stop()
    frames = candump.frames()

    held = []
    for n in nodes:
        torques = [f for f in frames if f.arbitration_id == cfg.protocol.torque_base + n]
        beats = [
            (f.timestamp, db.decode_message(f.arbitration_id, f.data, decode_choices=False))
            for f in frames
            if f.arbitration_id == cfg.protocol.heartbeat_base + n
        ]
        t_last = torques[-1].timestamp
        assert t_last <= t_kill + 0.05
        last = db.decode_message(torques[-1].arbitration_id, torques[-1].data)["torque"]
        print(f"\n  node {n}: last set-point before the kill {last:+.4f} N m")
        # What the drive held over the last 0.5 s: a starved guest's loop may latch a fault
        # between the rig's check and the kill and be killed in its zero-torque reaction,
        # the drives still enabled; their watchdogs are then what this test is about all
        # the same.
        window = [f for f in torques if t_kill - 0.5 < f.timestamp <= t_kill]
        held.append(max((abs(db.decode_message(f.arbitration_id, f.data)["torque"])
                         for f in window), default=0.0))  # fmt: skip
        # Enabled up to the kill, the watchdog's TIMEOUT within its timeout (plus the
        # emulated guest's scheduling slack) after the last set-point.
        assert any(s["state"] == 2 for t, s in beats if t < t_kill), beats[-5:]
        assert timed_out[n] > t_kill - 0.05
        delay = timed_out[n] - t_last
        print(f"\n  node {n}: watchdog {watchdog_s} s, TIMEOUT {delay:.3f} s after the last torque")
        assert delay <= watchdog_s + 1.0
        after = [s for t, s in beats if t > timed_out[n]]
        assert after and all((s["state"], s["fault"]) == (4, 0x8130) for s in after), after
    # The plant: the drives held real torque before the kill; now they are in TIMEOUT and
    # the arm gets zero torque (it swings under gravity alone).
    assert any(t > 0.1 for t in held), held
    assert [d["state"] for d in report["drives"]] == ["TIMEOUT", "TIMEOUT"], report
    assert [d["torque"] for d in report["drives"]] == [0.0, 0.0] and report["tau"] == [0.0, 0.0]


def test_sigkill_of_the_drives_latches_feedback_lost(hil, tmp_path, candump):
    from hil.telemetry.mcap_io import read_log

    stale_limit = 5
    cfg_path = lockstep_config(
        tmp_path / "rig.toml",
        600.0,  # ended by the fault
        run={"lockstep_rx_timeout_s": 2.0, "shutdown_timeout_s": 1.0},  # one lost cycle: 2 s
        safety={"stale_limit": stale_limit, "reaction_time_s": 0.0},
    )
    out = tmp_path / "run.mcap"
    watch = BusWatch(candump.path)
    sim, run = start_rig(hil, cfg_path, out, lockstep=True)
    watch.wait_sync(200, sim, run, timeout=3 * TIMEOUT)
    sim.kill(signal.SIGKILL)
    killed_at, t_kill = watch.last_sync, time.monotonic()
    assert sim.wait() == -signal.SIGKILL
    rc = run.wait(timeout=TIMEOUT)
    took = time.monotonic() - t_kill
    print(f"\n  drives killed after SYNC {killed_at}: hil run exit {rc} {took:.1f} s later")
    assert rc == 4, run.describe()
    m = re.search(r"^FAULT latched \(FEEDBACK_LOST\) at cycle (\d+): (.*)$", run.stdout(), re.M)
    assert m, run.describe()
    fault_cycle = int(m.group(1))
    assert f"for {stale_limit} cycles (limit {stale_limit})" in m.group(2)

    log = read_log(out)
    assert log.complete
    faults = fault_events(log)
    assert [e["code"] for e in faults] == ["fault_feedback_lost"], faults
    # Detected exactly stale_limit cycles after the last fresh position.
    timing = {t["cycle"]: t["stale"] for t in log.messages("/timing")}
    last_fresh = max(c for c, stale in timing.items() if stale == 0)
    assert fault_cycle - last_fresh == stale_limit, (fault_cycle, last_fresh)
    assert all(timing[c] == 1 for c in range(last_fresh + 1, fault_cycle))
    # On the bus: no position answered a SYNC after the last fresh cycle.
    candump.stop()
    states = [f for f in candump.frames() if f.arbitration_id in (0x181, 0x182)]
    assert max(int.from_bytes(f.data[4:6], "little") for f in states) <= last_fresh + 1
