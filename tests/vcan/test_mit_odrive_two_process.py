"""The MIT-protocol and ODrive CANSimple profiles on real SocketCAN, as two processes:
``hil sim`` (the twins, firmware_sim/mit_node.py and odrive_node.py, and the arm) and
``hil run`` (the host), both drive groups on vcan0 in one loop.

Joint 1 is an ODrive axis (node 8) behind 40:1, joint 2 an AK80-9 MIT motor (id 2) direct
and mounted reversed (direction -1); one rig for both keeps the stage short. candump is
decoded with each profile's own codec (hil/protocols/odrive.py, mit.py) and the
``[transmission]`` table, and compared with the run's log.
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
    assert_ran_every_cycle,
    assert_toward_zero,
    bus_order,
    load_cfg,
    merged,
    realtime_sections,
    record_lockstep_run,
    start_holding_torque,
    stop_sims,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

BASE_CONFIG = CONFIG / "sim_two_buses.toml"
RUN_S = 1.0  # 400 cycles: the numbers, not the settling (tests/test_mit.py, test_odrive.py)
AXIS, MOTOR = 8, 2  # ODrive ids 0x100-0x11F; MIT command id 0x002, replies on 0x000
ONE_BUS = {
    "run": {"drives": [{"profile": "odrive", "joints": [1]}, {"profile": "mit", "joints": [2]}]},
    "odrive": {"node_ids": [AXIS]},
    "mit": {"node_ids": [MOTOR]},
    "transmission": {"direction": [1, -1]},
}


def rig_config(path, *layers):
    """``config/sim_two_buses.toml`` with both groups on vcan0."""
    return write_config(path, BASE_CONFIG, ("buses",), **merged(VCAN_BUS, ONE_BUS, *layers))


def _mit_codec(cfg):
    from hil.protocols.mit import MODELS, Codec

    return Codec(MODELS[cfg.mit.models[0]])


def _mit_frames(frames, cfg):
    """The host's frames to the motor (mode frames by name) and the motor's replies."""
    from hil.protocols.mit import SPECIAL

    codec = _mit_codec(cfg)
    sent, replies = [], []
    for t, arb, data in frames:
        if arb == MOTOR:
            sent.append((t, SPECIAL.get(data) or codec.decode_command(data)))
        elif arb == cfg.mit.master_id and data and data[0] == MOTOR:
            replies.append((t, codec.decode_reply(data, cfg.mit.reply_bytes)))
    return sent, replies


def _odrive_frames(frames, cmd):
    """``(t, data)`` of the axis' frames with command id ``cmd`` (data None: an RTR)."""
    from hil.protocols.odrive import frame_id

    arb = frame_id(AXIS, cmd)
    return [(t, data) for t, a, data in frames if a == arb]


@pytest.fixture(scope="module")
def polled_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("polled")
    cfg_path = rig_config(tmp / "rig.toml", LOCKSTEP, {"run": {"duration_s": RUN_S}})
    return record_lockstep_run(tmp, cfg_path, module_candump, "ODrive + MIT")


def test_two_processes_run_every_cycle_and_end_disabled(polled_run):
    steps = assert_ran_every_cycle(polled_run, RUN_S)
    odrive, mit = polled_run["sims"]
    assert [d["state"] for d in odrive["drives"] + mit["drives"]] == ["IDLE", "REST"], mit
    assert [d["torque"] for d in odrive["drives"] + mit["drives"]] == [0.0, 0.0]
    assert odrive["tau"] == mit["tau"] == [0.0]  # each group's joint of the plant
    c = odrive["counters"]
    # one per cycle and the shutdown's zero before the axis goes idle
    assert c["torques"] == steps + 1 and c["ignored_torques"] == 0 and c["bad_frames"] == 0, c
    assert c["watchdog_trips"] == 0 and c["refused_states"] == 0, c
    c = mit["counters"]
    assert c["commands"] == steps + 1 and c["ignored_commands"] == 0 and c["bad_frames"] == 0, c
    assert c["timeouts"] == 0, c
    host = summary(polled_run["run"])
    # the shutdown's zero cycle reads the last answers before its own request, and the
    # DISABLE's exchange waits for the zero cycle's: none given up, none late
    assert host["bad"] == 0 and host["stale"] == 0, host


def test_candump_decoded_by_each_profiles_codec_is_what_the_log_says(polled_run):
    """ODrive: Set_Input_Torque k carries cycle k's torque at the motor, the estimate that
    answers cycle k's RTR (start-up's for cycle 0) its position in turns. MIT: command k
    carries cycle k's torque (kp = kd = 0); the reply to it is the position of cycle k + 1,
    the reply to enter-motor-mode that of cycle 0."""
    from hil.protocols.odrive import Cmd, decode_estimates, decode_torque

    cfg, log = polled_run["cfg"], polled_run["log"]
    frames, moved = bus_order(polled_run["frames"])
    steps = round(RUN_S / cfg.run.period_s)
    logged_q = [m["q"] for m in log.messages("/joint_state")]
    logged_tau = [m["tau"] for m in log.messages("/control")]
    assert len(logged_q) == len(logged_tau) == steps
    ratio, direction = cfg.transmission.ratio, cfg.transmission.direction

    # ODrive, joint 1: τ_motor = d · τ_joint / ratio as float32, within half a float32 unit
    # of it (a double one ulp off the host's can round to the float32 beside it: 2^-23).
    wire = [decode_torque(d) for _, d in _odrive_frames(frames, Cmd.SET_INPUT_TORQUE)]
    want = [direction[0] * tau[0] / ratio[0] for tau in logged_tau]
    assert len(wire) == steps + 1 and wire[-1] == 0.0  # the shutdown's zero, last
    assert all(abs(w - x) <= 2**-23 * abs(x) for w, x in zip(wire, want))
    assert any(abs(w) > 0.5 for w in wire)  # real torques, not zeros
    estimates = _odrive_frames(frames, Cmd.GET_ENCODER_ESTIMATES)
    rtrs = [t for t, d in estimates if d is None]
    turns = [decode_estimates(d)[0] for _, d in estimates if d is not None]
    # one RTR per cycle and the shutdown's zero cycle's, each answered
    assert len(rtrs) == len(turns) == steps + 1
    joint = [direction[0] * p * 2 * math.pi / ratio[0] for p in turns]
    assert max(abs(a - q[0]) for a, q in zip(joint, logged_q)) < 1e-12

    # MIT, joint 2.
    sent, replies = _mit_frames(frames, cfg)
    kinds = [c if isinstance(c, str) else "cmd" for _, c in sent]
    assert kinds == ["exit", "enter"] + ["cmd"] * (steps + 1) + ["exit"]
    assert len(replies) == len(sent)  # every frame answered, none twice
    codec = _mit_codec(cfg)
    # the shutdown's zero before exit: the field's code nearest 0 (it has no zero code)
    assert abs(sent[-2][1].t_ff) <= codec.torque_floor + 1e-12
    step = 2 * codec.model.t_max / 4095  # one 12-bit torque code
    floor = codec.torque_floor  # the smallest |torque| a code carries
    for k, (_, c) in enumerate(sent[2:-2]):
        assert c.kp == 0.0 and c.kd == 0.0, (k, c)
        assert_toward_zero(c.t_ff, direction[1] * logged_tau[k][1] / ratio[1], step, floor, k)
    assert any(abs(c.t_ff) > 1.0 for _, c in sent[2:-1])
    measured = [r.p for _, r in replies[1 : steps + 1]]
    assert all(abs(p) < codec.model.p_max for p in measured)  # no wrap in this run
    joint = [direction[1] * p / ratio[1] for p in measured]
    assert max(abs(a - q[1]) for a, q in zip(joint, logged_q)) < 1e-12
    print(f"\n  candump: {len(frames)} frames, {moved} out of send order in the log")


def test_sigkill_of_the_loop_times_out_the_axis_and_the_motor(hil, tmp_path, candump):
    """ODrive: the axis watchdog, fed by Set_Input_Torque, reports WATCHDOG_TIMER_EXPIRED
    and IDLE in its heartbeat. MIT: the firmware's CAN timeout zeroes the torque and reports
    nothing (no frame is the motor's own): the bus shows torque up to the kill and silence
    after it, hil sim's report the motor's state."""
    from hil.protocols.mit import SPECIAL
    from hil.protocols.odrive import (
        WATCHDOG_TIMER_EXPIRED,
        AxisState,
        Cmd,
        decode_heartbeat,
        decode_torque,
        frame_id,
    )

    cfg_path = rig_config(tmp_path / "rig.toml", realtime_sections(BASE_CONFIG), KILLABLE)
    cfg = load_cfg(cfg_path)
    codec = _mit_codec(cfg)
    torque_id, beat_id = frame_id(AXIS, Cmd.SET_INPUT_TORQUE), frame_id(AXIS, Cmd.HEARTBEAT)

    def torque_of(arb: int, data: bytes) -> float | None:  # |joint torque|
        if arb == torque_id:
            return decode_torque(data) * cfg.transmission.ratio[0]
        if arb == MOTOR and data not in SPECIAL:
            return codec.decode_command(data).t_ff
        return None

    watch = BusWatch(candump.path)
    sim, run = start_holding_torque(hil, cfg_path, watch, torque_of, tmp_path)
    run.kill(signal.SIGKILL)
    t_kill = time.time()  # candump's timestamps are wall-clock time too
    assert run.wait() == -signal.SIGKILL
    tripped = None
    deadline = time.monotonic() + TIMEOUT
    while tripped is None and time.monotonic() < deadline:
        for ts, arb, data in watch.poll():
            if arb == beat_id and decode_heartbeat(data).error & WATCHDOG_TIMER_EXPIRED:
                tripped = ts
                break
        time.sleep(0.1)
    assert tripped is not None, "no WATCHDOG_TIMER_EXPIRED heartbeat"
    time.sleep(0.5)  # a few heartbeats in IDLE; the MIT timeout (as long) is over too
    odrive, mit = stop_sims(sim)
    candump.stop()
    frames, _ = bus_order(candump.frames())

    torques = _odrive_frames(frames, Cmd.SET_INPUT_TORQUE)
    t_last = torques[-1][0]
    assert t_last <= t_kill + 0.05  # nothing fed the watchdog after the kill
    beats = [(t, decode_heartbeat(d)) for t, d in _odrive_frames(frames, Cmd.HEARTBEAT)]
    assert any(h.state == AxisState.CLOSED_LOOP_CONTROL for t, h in beats if t < t_kill)
    delay = tripped - t_last
    print(f"\n  axis {AXIS}: last torque {decode_torque(torques[-1][1]):+.3f} N m; watchdog "
          f"{KILL_WATCHDOG_S} s, WATCHDOG_TIMER_EXPIRED {delay:.3f} s after it")  # fmt: skip
    # expired after the timeout, reported within a heartbeat period plus the guest's slack
    assert KILL_WATCHDOG_S - 0.05 <= delay <= KILL_WATCHDOG_S + 1.0
    after = [h for t, h in beats if t >= tripped]
    assert after and all(h.state == AxisState.IDLE and h.error for h in after), after
    assert odrive["counters"]["watchdog_trips"] == 1, odrive

    sent, replies = _mit_frames(frames, cfg)
    cmds = [(t, c) for t, c in sent if not isinstance(c, str)]
    assert cmds and cmds[-1][0] <= t_kill + 0.05  # nothing drove it after the kill
    assert not isinstance(sent[-1][1], str)  # no exit motor mode: a real kill
    # It answers, never speaks first: at most one reply per frame (a loaded guest's sim may
    # answer the last command after the kill).
    assert len(replies) <= len(sent)
    print(f"\n  motor {MOTOR}: last command {cmds[-1][1].t_ff:+.3f} N m, "
          f"{t_kill - cmds[-1][0]:.3f} s before the kill")  # fmt: skip
    assert mit["counters"]["timeouts"] == 1, mit
    # Both held torque before the kill; now the axis is IDLE, the motor timed out (motor
    # mode kept), and the arm gets no torque (it swings under gravity alone).
    assert abs(decode_torque(torques[-1][1])) > 0.01 and abs(replies[-1][1].t) > 0.01
    assert [d["state"] for d in odrive["drives"] + mit["drives"]] == ["IDLE", "TIMED_OUT"]
    assert [d["torque"] for d in odrive["drives"] + mit["drives"]] == [0.0, 0.0]
    assert odrive["tau"] == mit["tau"] == [0.0]
