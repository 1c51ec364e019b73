"""The whole CAN stack in lockstep: loop, default protocol, simulated drives, plant."""

from __future__ import annotations

import math

import numpy as np
import pytest
from can_helpers import DROPPY, ROOT, WireTap, demo_config, reset_at, run_recorded

from hil.controllers import make_controller
from hil.experiment import closed_loop, quantizer
from hil.loaders import load_experiment
from hil.model import make_model
from hil.plugins import load_simulator
from hil.rig import run
from hil.safety import FaultReason


def reference(cfg, encoder_counts=None, torque_lsb=None):
    """The CAN-free closed loop of the foundation on the same robot and gains."""
    model = make_model(cfg.robot)
    ctrl = make_controller(model, cfg.gains, cfg.run.period_s, cfg.q_d)
    plant = load_simulator().make_plant(cfg.robot)
    steps = round(cfg.run.duration_s / cfg.run.period_s)
    return closed_loop(
        ctrl,
        plant,
        [math.radians(v) for v in cfg.sim.q0_deg],
        steps,
        cfg.robot.torque_bounds,
        position_quantizer=quantizer(2 * math.pi / encoder_counts) if encoder_counts else None,
        torque_quantizer=quantizer(torque_lsb, toward_zero=True) if torque_lsb else None,
    )


def test_lockstep_reproduces_the_closed_loop_exactly():
    cfg = demo_config(run={"duration_s": 3.0})
    rep, rec = run_recorded(cfg)
    assert rep.stats.cycles == 1200 and rep.stats.missed == 0 and rep.stats.stale_cycles == 0
    ref = reference(cfg, cfg.protocol.counts_per_rev, cfg.protocol.torque_lsb)
    assert rec["cycle"] == pytest.approx(np.arange(1200))
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-12
    assert np.max(np.abs(rec["u"] - ref.u)) < 1e-9
    assert np.max(np.abs(rec["theta_hat"] - ref.theta_hat)) < 1e-12
    assert np.max(np.abs(rec["phi_c"] - ref.phi_c)) < 1e-12


def test_inline_lockstep_equals_threads_on_the_python_can_virtual_bus():
    """The inline shortcut changes nothing: same frames through python-can's own virtual bus."""
    _, inline = run_recorded(demo_config(run={"duration_s": 1.0}))
    _, threaded = run_recorded(demo_config(run={"duration_s": 1.0, "inline_sim": False}))
    for key in ("q", "u", "tau", "theta_hat", "phi_c", "q_c", "cycle"):
        assert np.array_equal(inline[key], threaded[key]), key


def test_lockstep_with_plant_encoder_quantization_stays_close(capsys):
    cfg = demo_config(run={"duration_s": 3.0})
    robot = cfg.robot
    import dataclasses

    robot = dataclasses.replace(
        robot, plant=dataclasses.replace(robot.plant, encoder_counts_per_rev=1 << 16)
    )
    cfg = dataclasses.replace(cfg, robot=robot)
    _, rec = run_recorded(cfg)
    exact = reference(cfg.with_overrides())  # pure floats, no quantization anywhere
    exact = reference(
        dataclasses.replace(
            cfg,
            robot=dataclasses.replace(
                robot, plant=dataclasses.replace(robot.plant, encoder_counts_per_rev=0)
            ),
        )
    )
    dq = np.degrees(np.max(np.abs(rec["q"] - exact.q)))
    du = np.max(np.abs(rec["u"] - exact.u), axis=0)
    with capsys.disabled():
        print(f"\n  2^16-count encoder vs exact floats: max |dq| {dq:.4f} deg, max |du| {du} N m")
    # One count is 360/65536 = 0.0055 deg; the loop amplifies it through K_P, not beyond.
    assert dq < 0.5
    assert np.degrees(np.abs(rec["q"][-1] - rec["q_d"][-1])).max() < 0.5


def test_the_wire_never_carries_more_than_tau_max():
    cfg = demo_config(safety={"tau_max": (40.0, 5.0)}, run={"duration_s": 1.0})
    tap = WireTap(cfg)
    try:
        rep, rec = run_recorded(cfg)
    finally:
        tap.close()
    assert rep.stats.clamp_events > 0  # the paper's gains ask for 80 N m at the start
    sent = tap.torques()
    assert len(sent) == 2 * (rep.stats.cycles + 1)  # and the shutdown's zero set-points
    assert [tau for _, _, tau in sent[-2:]] == [0.0, 0.0]
    by_node = {1: 40.0, 2: 5.0}
    assert all(abs(tau) <= by_node[node] + 1e-12 for node, _, tau in sent)
    assert np.all(np.abs(rec["tau"]) <= np.array([40.0, 5.0]) + 1e-12)
    assert np.any(rec["clamped"][:, 0] == 1.0)


def test_stale_feedback_latches_a_fault_and_zeroes_torque():
    cfg = demo_config(run={"duration_s": 1.0, **DROPPY}, safety={"stale_limit": 3})

    def hook(node):
        node.state_hook = lambda cycle, joint, counts: (
            None if cycle >= 100 and joint == 1 else counts
        )

    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.FEEDBACK_LOST
    assert s.fault_cycle == 102  # cycles 100, 101, 102 stale: the third trips it
    assert "joint 2" in s.fault
    after = rec["cycle"] >= 102
    assert np.all(rec["tau"][after] == 0.0)


def test_encoder_jump_latches_a_fault():
    cfg = demo_config(run={"duration_s": 1.0})

    def hook(node):
        jump = cfg.protocol.counts_per_rev // 8  # 45 degrees in one sample
        node.state_hook = lambda cycle, joint, counts: counts + jump if cycle >= 200 else counts

    rep, _rec = run_recorded(cfg, sim_hook=hook)
    assert rep.stats.fault_reason is FaultReason.POSITION_JUMP
    assert rep.stats.fault_cycle == 200


def test_soft_limit_latches_a_fault():
    # q_d = 45 deg with a 30 deg soft limit on joint 1 is refused at load; a limit the
    # overshoot crosses is not: joint 2 overshoots ~5 deg past 45.
    cfg = demo_config(
        safety={"soft_limits_deg": ((-170.0, 170.0), (-160.0, 46.0))}, run={"duration_s": 2.0}
    )
    rep, _ = run_recorded(cfg)
    assert rep.stats.fault_reason is FaultReason.SOFT_LIMIT
    assert "joint 2" in rep.stats.fault


@pytest.mark.parametrize(
    ("in_place", "reason"),
    [(True, FaultReason.CONTROLLER_STATE), (False, FaultReason.NON_FINITE)],
    ids=["controller-state-check", "clamp-check"],
)
def test_non_finite_controller_output_trips_and_sends_zero(in_place, reason):
    """The controller's own state check, and behind it the clamp's, each catch a NaN."""
    cfg = demo_config(run={"duration_s": 0.5})
    tap = WireTap(cfg)

    def poison(loop):
        step = loop.controller.step

        def bad(q):
            u = step(q)
            if loop.controller.steps > 50:
                if not in_place:
                    u = list(u)  # a result the controller's state check does not see
                u[0] = float("nan")
            return u

        loop.controller.step = bad

    try:
        rep, rec = run_recorded(cfg, on_loop=poison)
    finally:
        tap.close()
    assert rep.stats.fault_reason is reason
    assert rep.stats.fault_cycle == 50
    assert all(math.isfinite(t) for _, _, t in tap.torques())
    assert np.all(rec["tau"][rec["cycle"] >= rep.stats.fault_cycle] == 0.0)


def test_fault_stays_latched_until_an_explicit_reset():
    cfg = demo_config(
        run={"duration_s": 2.0, "exit_on_fault": False, **DROPPY}, safety={"stale_limit": 3}
    )

    def hook(node):
        node.state_hook = lambda c, j, counts: None if 100 <= c < 110 else counts

    rep, rec = run_recorded(cfg, sim_hook=hook, on_loop=lambda loop: reset_at(loop, 400))
    at = 401
    st = rec["state"]
    cyc = rec["cycle"]
    # Latched from the third stale cycle until the reset, even though feedback came back.
    faulted = (cyc >= 102) & (cyc < at)
    assert np.all(st[faulted] == 2)  # LoopState.FAULT
    assert np.all(rec["tau"][faulted] == 0.0)
    assert st[-1] == 1  # RUNNING again after the reset
    assert np.any(rec["tau"][cyc > at + 5] != 0.0)
    assert not rep.stats.fault


def test_experiment_configs_agree_with_the_demo():
    """The demo rig runs the paper's experiment: same gains, robot, target and period."""
    exp = load_experiment(ROOT / "config/experiment_paper.toml")
    cfg = demo_config()
    assert cfg.gains == exp.controllers["spsdc-ga"]
    assert cfg.robot == exp.robot
    assert cfg.q_d == pytest.approx(exp.q_d)
    assert cfg.run.period_s == exp.period_s


def test_enable_is_refused_outside_the_soft_limits():
    from hil.errors import StartupError

    cfg = demo_config(sim={"q0_deg": (-175.0, 0.0)})
    tap = WireTap(cfg)
    try:
        with pytest.raises(StartupError, match=r"joint 1 is at -175.00 deg, outside"):
            run(cfg, with_sim=True, quiet=True, record=False)
    finally:
        tap.close()
    assert tap.torques() == []
    assert not any(m.arbitration_id == 0x011 and m.data[0] == 1 for m in tap.frames)  # no ENABLE


def test_dry_run_sends_no_torque_and_never_enables():
    cfg = demo_config(run={"duration_s": 0.5, "dry_run": True})
    tap = WireTap(cfg)
    try:
        rep, rec = run_recorded(cfg)
    finally:
        tap.close()
    assert rep.stats.cycles == 200
    assert tap.torques() == []
    assert not any(m.arbitration_id == 0x011 and m.data[0] == 1 for m in tap.frames)
    assert np.all(rec["tau"] == 0.0)
    assert np.abs(rec["u"]).max() > 1.0  # u is computed and logged all the same
    assert np.all(rec["state"] == 4)  # LoopState.DRY_RUN
