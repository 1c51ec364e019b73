"""The MIT-protocol profile on real SocketCAN, as two processes: ``hil sim`` (the simulated
motors, firmware_sim/mit_node.py, and the arm) and ``hil run`` (the host) on vcan0.

candump is decoded with the profile's own codec (hil/protocols/mit.py) and the
``[transmission]`` table of the config: joint 1 behind 8:1, joint 2 direct.
"""

from __future__ import annotations

import signal
import time

import pytest
from rig import (
    CONFIG,
    KILL_WATCHDOG_S,
    KILLABLE,
    LOCKSTEP,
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

BASE_CONFIG = CONFIG / "sim_mit.toml"
RUN_S = 1.0  # 400 cycles: the numbers, not the settling (tests/test_mit.py has that)


def _codecs(cfg):
    from hil.protocols.mit import MODELS, Codec

    return {n: Codec(MODELS[m]) for n, m in zip(cfg.mit.node_ids, cfg.mit.models)}


def _split(frames, cfg):
    """Per motor: the host's commands (mode frames by name) and the motor's replies, each in
    the order its one sender sent them."""
    from hil.protocols.mit import SPECIAL

    nodes = list(cfg.mit.node_ids)
    sent: dict[int, list] = {n: [] for n in nodes}
    replies: dict[int, list] = {n: [] for n in nodes}
    codecs = _codecs(cfg)
    for t, arb, data in frames:
        if arb in sent:
            sent[arb].append((t, SPECIAL.get(data) or codecs[arb].decode_command(data)))
        elif arb == cfg.mit.master_id and data and data[0] in replies:
            replies[data[0]].append((t, codecs[data[0]].decode_reply(data, cfg.mit.reply_bytes)))
    return sent, replies


@pytest.fixture(scope="module")
def mit_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("mit")
    sections = merged(LOCKSTEP, VCAN_BUS, {"run": {"duration_s": RUN_S}})
    cfg_path = write_config(tmp / "rig.toml", BASE_CONFIG, **sections)
    return record_lockstep_run(tmp, cfg_path, module_candump, "MIT")


def test_mit_two_processes_run_every_cycle_and_end_in_rest_mode(mit_run):
    cfg, log, run, sim = mit_run["cfg"], mit_run["log"], mit_run["run"], mit_run["sim"]
    steps = round(RUN_S / cfg.run.period_s)
    assert f"cycles {steps} " in run.stdout()
    assert "missed deadlines 0 (0 late wake-ups, 0 overruns), stale cycles 0" in run.stdout()
    assert log.complete and not fault_events(log)
    assert [d["state"] for d in sim["drives"]] == ["REST"] * 2, sim
    assert [d["torque"] for d in sim["drives"]] == [0.0, 0.0] and sim["tau"] == [0.0, 0.0]
    c = sim["counters"]
    assert c["commands"] == 2 * steps and c["ignored_commands"] == 0 and c["bad_frames"] == 0
    assert c["timeouts"] == 0, c
    host = summary(run)
    assert host["foreign"] == 0 and host["bad"] == 0 and host["stale"] == 0, host


def test_candump_decoded_by_the_mit_codec_is_what_the_log_says(mit_run):
    """Command k carries cycle k's torque at the motor (kp = kd = 0); the reply to it is the
    position of cycle k + 1, the reply to enter-motor-mode that of cycle 0."""
    cfg, log = mit_run["cfg"], mit_run["log"]
    frames, moved = bus_order(mit_run["frames"])
    steps = round(RUN_S / cfg.run.period_s)
    sent, replies = _split(frames, cfg)
    logged_q = [m["q"] for m in log.messages("/joint_state")]
    logged_tau = [m["tau"] for m in log.messages("/control")]
    assert len(logged_q) == len(logged_tau) == steps
    codecs = _codecs(cfg)
    ratio, direction = cfg.transmission.ratio, cfg.transmission.direction
    for j, node in enumerate(cfg.mit.node_ids):
        kinds = [c if isinstance(c, str) else "cmd" for _, c in sent[node]]
        assert kinds == ["exit", "enter"] + ["cmd"] * steps + ["exit"], node
        assert len(replies[node]) == len(sent[node])  # every frame answered, none twice
        model = codecs[node].model
        step = 2 * model.t_max / 4095  # one 12-bit torque code
        floor = codecs[node].torque_floor  # the smallest |torque| a code carries
        for k, (_, c) in enumerate(sent[node][2:-1]):
            assert c.kp == 0.0 and c.kd == 0.0, (node, k, c)
            want = direction[j] * logged_tau[k][j] / ratio[j]  # τ_motor = d · τ_joint / ratio
            # toward zero, never beyond what the loop asked (where a code allows it)
            assert abs(c.t_ff) <= max(abs(want), floor) + 1e-9, (node, k, c.t_ff, want)
            assert abs(want) - abs(c.t_ff) < step, (node, k, c.t_ff, want)
            assert c.t_ff * want >= 0 or abs(want) < floor, (node, k, c.t_ff, want)
        assert any(abs(c.t_ff) > 1.0 for _, c in sent[node][2:-1])  # real torques, not zeros
        # Positions: the reply to enter motor mode, then to commands 0 .. steps - 2.
        measured = [r.p for _, r in replies[node][1 : steps + 1]]
        assert all(abs(p) < model.p_max for p in measured)  # no wrap in this run
        joint = [direction[j] * p / ratio[j] for p in measured]
        assert max(abs(a - q[j]) for a, q in zip(joint, logged_q)) < 1e-12, node
    print(f"\n  candump: {len(frames)} frames, {moved} out of send order in the log")


def test_sigkill_of_the_loop_times_the_motors_out(hil, tmp_path, candump):
    """The firmware's CAN timeout zeroes the torque of a motor no frame reaches; the protocol
    reports nothing (no frame is the motor's own), so the bus shows the commands with torque
    up to the kill and silence after it, and hil sim's report the motors' state."""
    from hil.protocols.mit import SPECIAL

    sections = merged(realtime_sections(BASE_CONFIG), VCAN_BUS, KILLABLE)
    cfg_path = write_config(tmp_path / "rig.toml", BASE_CONFIG, **sections)
    cfg = load_cfg(cfg_path)
    codecs = _codecs(cfg)
    ratio = dict(zip(cfg.mit.node_ids, cfg.transmission.ratio))

    def torque_of(arb: int, data: bytes) -> float | None:
        if arb not in codecs or data in SPECIAL:
            return None
        return codecs[arb].decode_command(data).t_ff * ratio[arb]  # |joint torque|

    sim, run = start_holding_torque(hil, cfg_path, BusWatch(candump.path), torque_of, tmp_path)
    run.kill(signal.SIGKILL)
    t_kill = time.time()  # candump's timestamps are wall-clock time too
    assert run.wait() == -signal.SIGKILL
    time.sleep(KILL_WATCHDOG_S + 1.0)  # the CAN timeout, and the guest's scheduling slack
    report = stop_sim(sim)
    candump.stop()
    frames, _ = bus_order(candump.frames())
    sent, replies = _split(frames, cfg)
    for node in cfg.mit.node_ids:
        cmds = [(t, c) for t, c in sent[node] if not isinstance(c, str)]
        assert cmds and cmds[-1][0] <= t_kill + 0.05, node  # nothing drove it after the kill
        print(f"\n  motor {node}: last command {cmds[-1][1].t_ff:+.3f} N m, "
              f"{t_kill - cmds[-1][0]:.3f} s before the kill")  # fmt: skip
        assert all(t <= t_kill + 0.05 for t, _ in replies[node])  # answers only
        assert not isinstance(sent[node][-1][1], str)  # no exit motor mode: a real kill
    # The motors held torque before the kill (the replies' measured torque), and each
    # timed out once since: motor mode kept, no torque (the arm swings under gravity alone).
    assert any(abs(r.t) > 0.1 for n in replies for _, r in replies[n][-4:]), replies
    assert report["counters"]["timeouts"] == 2, report
    assert [d["state"] for d in report["drives"]] == ["TIMED_OUT"] * 2, report
    assert [d["torque"] for d in report["drives"]] == [0.0, 0.0] and report["tau"] == [0.0, 0.0]
