"""The moteus profile on real SocketCAN with CAN FD frames, as two processes: ``hil sim``
(the simulated servos and the arm) and ``hil run`` (the host), lockstep, on vcan0 with
mtu 72 (``tests/vcan/run_in_vm.sh`` sets it).

candump records the bus; the frames are decoded with the register protocol's parser
(checked against mjbots' published example in ``tests/test_moteus.py``): every cycle's
feed-forward torque on the wire, geared back to the joint, is the torque the log holds,
and the run is the CAN-free closed loop one period late. Uses ``test_two_process.py``'s
process helpers.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from rig import LOCKSTEP, fault_events, merged, record_lockstep_run, summary, write_config

pytestmark = pytest.mark.vcan

ROOT = Path(__file__).resolve().parents[2]
BASE_CONFIG = ROOT / "config" / "sim_moteus.toml"
PAPER_S = 4.0
HOST = 0


@pytest.fixture(scope="module")
def moteus_run(tmp_path_factory, module_candump):
    tmp = tmp_path_factory.mktemp("moteus")
    # vcan0 with mtu 72; the bitrates stay for the budget (a vcan ignores them)
    bus = {"interface": "socketcan", "channel": "vcan0", "fd": True}
    layers = merged(LOCKSTEP, {"run": {"duration_s": PAPER_S}}, {"bus": bus})
    cfg_path = write_config(tmp / "rig.toml", BASE_CONFIG, **layers)
    return record_lockstep_run(tmp, cfg_path, module_candump, "moteus (FD)")


def _position_torques(frames, servo: int) -> list[float]:
    """The feed-forward torque of every position-mode command from the host to ``servo``,
    in wire order."""
    from hil.protocols.moteus import command_torque

    out = []
    for f in frames:
        if f.arbitration_id & 0x7FFF == (HOST << 8 | servo):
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
        assert wire[0] == 0.0 and len(wire) == 1 + steps  # enable, then one per cycle
        joint = np.array(wire[1:]) * ratio[j] * sign[j]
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
