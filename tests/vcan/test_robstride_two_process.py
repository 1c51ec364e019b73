"""The Robstride profile on real SocketCAN, as two processes: ``hil sim`` (the twin,
firmware_sim/robstride_node.py, and the arm) and ``hil run`` (the host) on vcan0, 29-bit
ids.

candump is decoded with the private protocol's codec (hil/protocols/robstride.py, checked
against the vendor's formulas in tests/test_robstride.py) and the ``[transmission]`` table
(joint 2 mounted reversed), and compared with the run's log; a SIGKILL of the loop in real
time shows each motor's own CAN timeout (``[sim] watchdog_timeout_s``).
"""

from __future__ import annotations

import pytest
from rig import (
    CONFIG,
    KILLABLE,
    LOCKSTEP,
    VCAN_BUS,
    assert_ran_every_cycle,
    assert_toward_zero,
    bus_order,
    load_cfg,
    merged,
    realtime_sections,
    record_lockstep_run,
    sigkill_past_the_timeout,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

BASE_CONFIG = CONFIG / "sim_robstride.toml"
RUN_S = 1.0  # 400 cycles: the numbers, not the settling (tests/test_robstride.py)
REVERSED = {"transmission": {"direction": [1, -1]}}


def rig_config(path, *layers):
    return write_config(path, BASE_CONFIG, **merged(VCAN_BUS, REVERSED, *layers))


def _codecs(cfg):
    from hil.protocols.robstride import MODELS, Codec

    return {n: Codec(MODELS[m]) for n, m in zip(cfg.robstride.node_ids, cfg.robstride.models)}


def _by_motor(frames, cfg):
    """Per motor: the host's frames to it (stop/enable by name, commands decoded) and its
    feedback frames decoded, ``(t, value)`` in send order."""
    from hil.protocols.robstride import CONTROL, ENABLE, FEEDBACK, STOP, split_id

    codecs = _codecs(cfg)
    names = {STOP: "stop", ENABLE: "enable"}
    sent: dict[int, list] = {n: [] for n in codecs}
    feedback: dict[int, list] = {n: [] for n in codecs}
    for t, arb, data in frames:
        kind, area2, target = split_id(arb)
        motor = area2 & 0xFF
        if target in codecs:
            c = codecs[target].decode_command(arb, data) if kind == CONTROL else names[kind]
            sent[target].append((t, c))
        elif target == cfg.robstride.host_id and kind == FEEDBACK and motor in codecs:
            feedback[motor].append((t, codecs[motor].decode_feedback(arb, data)))
    return sent, feedback


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("robstride")
    cfg_path = rig_config(tmp / "rig.toml", LOCKSTEP, {"run": {"duration_s": RUN_S}})
    return record_lockstep_run(tmp, cfg_path, module_candump, "Robstride")


def test_two_processes_run_every_cycle_and_end_in_reset_mode(lockstep_run):
    steps = assert_ran_every_cycle(lockstep_run, RUN_S)
    sim = lockstep_run["sim"]
    assert [(d["state"], d["torque"]) for d in sim["drives"]] == [("RESET", 0.0)] * 2, sim
    assert sim["tau"] == [0.0, 0.0]
    c = sim["counters"]
    assert c["commands"] == 2 * (steps + 1) and c["ignored_commands"] == 0, c  # + the zeros
    assert c["bad_frames"] == 0 and c["foreign_frames"] == 0 and c["timeouts"] == 0, c
    host = summary(lockstep_run["run"])
    # the shutdown's zero cycle reads the last answers before its own commands go out,
    # and the DISABLE's exchange waits for theirs: none given up, none late
    assert host["bad"] == 0 and host["stale"] == 0 and host["foreign"] == 0, host


def test_candump_decoded_by_the_codec_is_what_the_log_says(lockstep_run):
    """Per motor: stop, enable, one operation-control frame per cycle, stop; each answered
    by one feedback frame. Command k carries cycle k's torque at the motor (kp = kd = 0),
    toward zero by less than a 16-bit code; the feedback to it is the position of cycle
    k + 1 (to enable: of cycle 0) and the torque the command set."""
    cfg, log = lockstep_run["cfg"], lockstep_run["log"]
    frames, moved = bus_order(lockstep_run["frames"])
    steps = round(RUN_S / cfg.run.period_s)
    logged_q = [m["q"] for m in log.messages("/joint_state")]
    logged_tau = [m["tau"] for m in log.messages("/control")]
    assert len(logged_q) == len(logged_tau) == steps
    ratio, direction = cfg.transmission.ratio, cfg.transmission.direction
    sent, feedback = _by_motor(frames, cfg)
    for j, (motor, codec) in enumerate(_codecs(cfg).items()):
        kinds = [c if isinstance(c, str) else "cmd" for _, c in sent[motor]]
        assert kinds == ["stop", "enable"] + ["cmd"] * (steps + 1) + ["stop"], (motor, kinds[:4])
        # the shutdown's zero before the stop: the code nearest 0 (the field has no zero)
        assert abs(sent[motor][-2][1].t) <= codec.torque_floor + 1e-12
        assert len(feedback[motor]) == len(sent[motor])  # every frame answered, none twice
        step = 2 * codec.model.t_max / 65535  # one 16-bit torque code
        floor = codec.torque_floor
        cmds = [c for _, c in sent[motor][2:-2]]
        for k, c in enumerate(cmds):
            assert c.kp == 0.0 and c.kd == 0.0, (motor, k, c)
            want = direction[j] * logged_tau[k][j] / ratio[j]
            assert_toward_zero(c.t, want, step, floor, (motor, k))
        assert any(abs(c.t) > 1.0 for c in cmds), motor  # real torques, not zeros
        replies = [f for _, f in feedback[motor]]
        measured = replies[1 : steps + 1]
        assert all(abs(f.p) < codec.model.p_max for f in measured)  # no wrap in this run
        joint = [direction[j] * f.p / ratio[j] for f in measured]
        assert max(abs(a - q[j]) for a, q in zip(joint, logged_q)) < 1e-12, motor
        # the motor applies what the wire said (the feedback's torque field: 16 bits)
        applied = [f.t for f in replies[2 : steps + 2]]
        assert max(abs(a - c.t) for a, c in zip(applied, cmds)) <= step, motor
    print(f"\n  candump: {len(frames)} frames, {moved} out of send order in the log")


def test_sigkill_of_the_loop_times_the_motors_out(hil, tmp_path, candump):
    """The motors' CAN timeout drops them to reset mode, torque off, and reports nothing
    (a motor answers, never speaks first): the bus shows torque up to the kill and silence
    after it, hil sim's report each motor timed out."""
    from hil.protocols.robstride import CONTROL, split_id

    cfg_path = rig_config(tmp_path / "rig.toml", realtime_sections(BASE_CONFIG), KILLABLE)
    cfg = load_cfg(cfg_path)
    codecs = _codecs(cfg)
    ratio = dict(zip(codecs, cfg.transmission.ratio))

    def torque_of(arb: int, data: bytes) -> float | None:  # joint torque
        kind, _, motor = split_id(arb)
        if kind == CONTROL and motor in codecs:
            return codecs[motor].decode_command(arb, data).t * ratio[motor]
        return None

    t_kill, (report,), frames = sigkill_past_the_timeout(
        hil, cfg_path, candump, torque_of, tmp_path
    )
    sent, feedback = _by_motor(frames, cfg)
    for motor in codecs:
        cmds = [(t, c) for t, c in sent[motor] if not isinstance(c, str)]
        assert cmds and cmds[-1][0] <= t_kill + 0.05, motor  # nothing drove it after the kill
        assert not isinstance(sent[motor][-1][1], str)  # no stop frame: a real kill
        assert len(feedback[motor]) <= len(sent[motor])  # it answers, never speaks first
        assert abs(feedback[motor][-1][1].t) > 0.01, motor  # it held torque before the kill
        print(f"\n  motor {motor}: last command {cmds[-1][1].t:+.3f} N m, "
              f"{t_kill - cmds[-1][0]:.3f} s before the kill")  # fmt: skip
    assert report["counters"]["timeouts"] == 2, report
    assert [(d["state"], d["torque"]) for d in report["drives"]] == [("TIMED_OUT", 0.0)] * 2
    assert report["tau"] == [0.0, 0.0]
