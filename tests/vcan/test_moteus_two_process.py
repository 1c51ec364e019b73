"""The moteus profile on real SocketCAN with CAN FD frames, as two processes: ``hil sim``
(the simulated servos and the arm) and ``hil run`` (the host), lockstep, on vcan0 with
mtu 72 (``tests/vcan/run_in_vm.sh`` sets it).

candump records the bus; the frames are decoded with the register protocol's parser
(checked against mjbots' published example in ``tests/test_moteus.py``): every cycle's
feed-forward torque on the wire, geared back to the joint, is the torque the log holds,
and the run is the CAN-free closed loop one period late. A SIGKILL of the loop in real
time shows each servo's own position timeout (``servo.default_timeout_s``, ``[sim]
watchdog_timeout_s``). The process helpers are ``rig.py``'s.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from rig import (
    KILLABLE,
    LOCKSTEP,
    fault_events,
    load_cfg,
    merged,
    realtime_sections,
    record_lockstep_run,
    sigkill_past_the_timeout,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BASE_CONFIG = ROOT / "config" / "sim_moteus.toml"
PAPER_S = 4.0
HOST = 0
# vcan0 with mtu 72; the bitrates stay for the budget (a vcan ignores them)
FD_BUS = {"bus": {"interface": "socketcan", "channel": "vcan0", "fd": True}}


@pytest.fixture(scope="module")
def moteus_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("moteus")
    layers = merged(LOCKSTEP, {"run": {"duration_s": PAPER_S}}, FD_BUS)
    cfg_path = write_config(tmp / "rig.toml", BASE_CONFIG, **layers)
    return record_lockstep_run(tmp, cfg_path, module_candump, "moteus (FD)")


def _to_servo(arb: int) -> int | None:
    """The servo a frame of the host's is for (either reply flag), None for other frames."""
    from hil.protocols.moteus import split_id

    src, dst, _ = split_id(arb)
    return dst if src == HOST and not arb >> 16 else None


def _position_torques(frames, servo: int) -> list[float]:
    """The feed-forward torque of every position-mode command from the host to ``servo``,
    in wire order."""
    from hil.protocols.moteus import command_torque

    out = []
    for f in frames:
        if _to_servo(f.arbitration_id) == servo:
            t = command_torque(f.data)
            if t is not None:
                out.append(t)
    return out


def test_moteus_frames_on_the_wire_are_fd_and_their_torques_are_the_logs(moteus_run):
    from hil.telemetry.mcap_io import to_trajectory

    cfg, frames = moteus_run["cfg"], moteus_run["frames"]
    steps = round(PAPER_S / cfg.run.period_s)
    commands = [f for f in frames if f.arbitration_id >> 8 == 0x80]
    replies = [f for f in frames if f.arbitration_id in (0x100, 0x200)]
    assert commands and replies
    # query 6 bytes (a CAN FD length as it is), stop + query 9 (to 12), command + query 28
    # (to 32), padded with NOP
    bad = [f for f in commands if not (f.is_fd and f.is_extended_id and len(f.data) in (6, 12, 32))]
    assert not bad, bad[:3]
    bad = [f for f in replies if not (f.is_fd and not f.is_extended_id and len(f.data) == 24)]
    assert not bad, bad[:3]
    bad = [f for f in commands + replies if not f.fd_flags & 0x1]  # CANFD_BRS
    assert not bad, bad[:3]
    tr = to_trajectory(moteus_run["log"])
    ratio, sign = cfg.transmission.ratio, cfg.transmission.direction
    for j, servo in enumerate(cfg.moteus.node_ids):
        wire = _position_torques(frames, servo)
        # enable, one per cycle, the shutdown's zero before the stop
        assert wire[0] == 0.0 and wire[-1] == 0.0 and len(wire) == 1 + steps + 1
        joint = np.array(wire[1:-1]) * ratio[j] * sign[j]
        # float32 toward zero at the servo: at most one float32 step below the log's value
        tol = np.abs(np.spacing(np.float32(tr.tau[:, j] / ratio[j]))) * ratio[j]
        assert np.all(np.abs(joint - tr.tau[:, j]) <= tol)
        assert np.all(np.abs(joint) <= np.abs(tr.tau[:, j]) * (1 + 1e-12))  # never more


def test_moteus_two_processes_reproduce_the_delayed_closed_loop(moteus_run):
    from hil.controllers import make_controller
    from hil.experiment import closed_loop
    from hil.model import make_model
    from hil.plugins import load_simulator
    from hil.protocols.moteus import f32_toward_zero
    from hil.telemetry.mcap_io import to_trajectory
    from hil.trajectory import summarize

    cfg, log, run = moteus_run["cfg"], moteus_run["log"], moteus_run["run"]
    steps = round(PAPER_S / cfg.run.period_s)
    assert f"cycles {steps} " in run.stdout()
    assert "stale cycles 0" in run.stdout()
    assert log.complete and not fault_events(log)
    ratio, sign = cfg.transmission.ratio, cfg.transmission.direction
    F, turn = np.float32, 2 * math.pi
    pj, tj = itertools.cycle(range(2)), itertools.cycle(range(2))

    def pos(q: float) -> float:
        j = next(pj)
        return float(F(sign[j] * q * ratio[j] / turn)) * turn * sign[j] / ratio[j]

    def torque(u: float) -> float:
        j = next(tj)
        return sign[j] * f32_toward_zero(sign[j] * u / ratio[j]) * ratio[j]

    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    ref = closed_loop(
        ctrl, load_simulator().make_plant(cfg.robot), [math.radians(v) for v in cfg.sim.q0_deg],
        steps, cfg.robot.torque_bounds, position_quantizer=pos, torque_quantizer=torque,
        actuation_delay=1,
    )  # fmt: skip
    tr = to_trajectory(log)
    assert np.max(np.abs(tr.q - ref.q)) < 1e-9
    assert np.max(np.abs(tr.u - ref.u)) < 1e-6
    s = summarize(tr)
    assert s["settle_time_s"] is not None and 0.5 <= s["settle_time_s"] <= 2.0, s
    sim = moteus_run["sim"]
    assert [d["state"] for d in sim["drives"]] == ["STOPPED"] * 2, sim
    assert sim["tau"] == [0.0, 0.0]
    assert sim["counters"]["malformed"] == 0 and sim["counters"]["write_errors"] == 0
    assert summary(run)["foreign"] == 0 and summary(run)["bad"] == 0


def test_sigkill_of_the_loop_times_the_servos_out(hil, tmp_path, candump):
    """moteus' position timeout: a servo in position mode (10) that gets no command within
    ``servo.default_timeout_s`` enters mode 11, and with ``servo.timeout_mode = 0`` applies
    no torque; it reports nothing by itself (a reply only to a frame asking for one). The
    bus shows position commands, torque held, up to the kill and no frame from the host
    after it; hil sim's report each servo in mode 11, torque off."""
    from hil.protocols.moteus import REPLY_REQUESTED, Mode, command_torque, decode_reply

    cfg_path = write_config(
        tmp_path / "rig.toml", BASE_CONFIG,
        **merged(realtime_sections(BASE_CONFIG), KILLABLE, FD_BUS),
    )  # fmt: skip
    cfg = load_cfg(cfg_path)
    servos = cfg.moteus.node_ids
    gear = {n: r * d for n, r, d in zip(servos, cfg.transmission.ratio, cfg.transmission.direction)}

    def torque_of(arb: int, data: bytes) -> float | None:  # joint torque
        servo = _to_servo(arb)
        t = command_torque(data) if servo in gear else None
        return None if t is None else t * gear[servo]

    t_kill, (report,), frames = sigkill_past_the_timeout(
        hil, cfg_path, candump, torque_of, tmp_path
    )
    for servo in servos:
        sent = [(t, arb, d) for t, arb, d in frames if _to_servo(arb) == servo]
        replies = [decode_reply(d) for _, arb, d in frames if arb == servo << 8 | HOST]
        assert sent and sent[-1][0] <= t_kill + 0.05, servo  # nothing drove it after the kill
        last = command_torque(sent[-1][2])
        assert last is not None, servo  # a position command last, no stop: a real kill
        # it answers, never speaks first (a loaded guest's sim may answer after the kill)
        assert len(replies) <= sum(1 for _, arb, _ in sent if arb & REPLY_REQUESTED), servo
        # in position mode, holding torque, until the kill
        assert replies[-1].mode == Mode.POSITION and abs(replies[-1].torque) > 0.01, replies[-1]
        print(f"\n  servo {servo}: last command {last:+.3f} N m, "
              f"{t_kill - sent[-1][0]:.3f} s before the kill")  # fmt: skip
    assert report["counters"]["timeouts"] == 2, report
    timed_out = [(Mode.TIMEOUT.name, 0.0)] * 2  # mode 11, servo.timeout_mode 0: no torque
    assert [(d["state"], d["torque"]) for d in report["drives"]] == timed_out, report
    assert report["tau"] == [0.0, 0.0]
