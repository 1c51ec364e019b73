"""``hil tune``: the proposed gains pass the certificate ``hil check`` runs, and settle."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="the shipped n-DOF robots need pin (pip install pin)")

from hil.cli import main
from hil.controllers import make_controller
from hil.experiment import closed_loop
from hil.loaders import load_controller
from hil.model import make_model
from hil.plugins import load_simulator
from hil.runconfig import load_run_config
from hil.trajectory import settle_time

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.mark.parametrize("rig", ["arm2dof_urdf", "arm3dof", "ur5e"])
def test_tuned_gains_pass_hil_check_and_settle(tmp_path, capsys, rig):
    out = tmp_path / "tuned.toml"
    assert main(["tune", str(CONFIG / f"{rig}.toml"), "--out", str(out)]) == 0
    text = out.read_text()
    for key in ("K_P", "K_D", "A", "B", "Gamma", "M_P", "M_D", "M_a", "epsilon"):
        assert re.search(rf"^{key} = .*  # \S", text, re.M), key  # each gain says why
    run = (CONFIG / f"{rig}.toml").read_text().replace(f'"{rig}_spsdc_ga.toml"', f'"{out}"')
    run = run.replace('robot = "robots/', f'robot = "{CONFIG}/robots/')
    (tmp_path / "rig.toml").write_text(run)
    capsys.readouterr()
    assert main(["check", str(tmp_path / "rig.toml")]) == 0
    assert "(3b), (5) hold: |u| < T always" in capsys.readouterr().out

    cfg = load_run_config(tmp_path / "rig.toml")
    ctrl = make_controller(make_model(cfg.robot), load_controller(out), 0.0025, cfg.q_d)
    plant = load_simulator().make_plant(cfg.robot)
    traj = closed_loop(ctrl, plant, cfg.q0, 2400, cfg.robot.torque_bounds)  # 6 s
    st = settle_time(traj.t, traj.q_err, math.radians(1.0))
    assert st is not None and st < 6.0
    assert (np.abs(traj.u) < np.array(cfg.robot.torque_bounds)).all()  # never saturated
    assert (np.abs(traj.theta_hat) <= np.array(load_controller(out).M_a)).all()


def test_strict_tuning_satisfies_8(tmp_path, capsys):
    out = tmp_path / "strict.toml"
    assert main(["tune", str(CONFIG / "arm3dof.toml"), "--strict", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "warning: (8)" not in printed and "(8): 0.9 eps_M" in out.read_text()


def _tuned_rig(tmp_path, name, argv=()):
    """``hil tune`` of a shipped run config (its robot, period, target, drive profiles),
    written beside a copy of the config that uses it."""
    out = tmp_path / "tuned.toml"
    code = main(["tune", str(CONFIG / name), "--out", str(out), *argv])
    text = (CONFIG / name).read_text()
    for key in ("robot", "controller"):
        ref = next(ln for ln in text.splitlines() if ln.startswith(f"{key} = "))
        path = out if key == "controller" else CONFIG / ref.split('"')[1]
        text = text.replace(ref, f'{key} = "{path}"')
    (tmp_path / "rig.toml").write_text(text)
    return code, out, tmp_path / "rig.toml"


def test_tuned_for_a_delayed_rig_the_first_lockstep_run_through_can_settles(tmp_path, capsys):
    """The paper's arm on MIT motors (one period of delay, the profile's): the proposal
    passes hil check at that delay, and its first lockstep run through the CAN stack (the
    MIT twin) settles within 1 deg in 10 s with no fault and under the speed limit."""
    from can_helpers import run_recorded

    code, out, rig = _tuned_rig(tmp_path, "sim_mit.toml")
    assert code == 0, capsys.readouterr().err
    assert "actuation delay 1" in out.read_text()  # the comments say what bounded it
    capsys.readouterr()
    assert main(["check", str(rig)]) == 0
    assert "actuation delay 1" in capsys.readouterr().out
    cfg = load_run_config(rig).with_overrides(run={"lockstep": True})
    rep, rec = run_recorded(cfg)
    assert not rep.faulted, rep.stats.fault
    err = np.degrees(rec["q"] - np.asarray(cfg.q_d))
    assert np.abs(err[-1]).max() < 1.0
    tail = err[-round(2.0 / cfg.run.period_s) :]
    assert (tail.max(axis=0) - tail.min(axis=0)).max() < 0.2


def _slow_rig(tmp_path, name, period_s, delay):
    """A shipped run config at ``period_s`` with ``delay`` periods of actuation delay
    (``sim.actuation_delay_periods``, which the default protocol's timing declares), its
    controller the file hil tune writes beside it."""
    out = tmp_path / "tuned.toml"
    text = (CONFIG / name).read_text()
    ref = next(ln for ln in text.splitlines() if ln.startswith("robot = "))
    text = text.replace(ref, f'robot = "{CONFIG / ref.split(chr(34))[1]}"')
    ref = next(ln for ln in text.splitlines() if ln.startswith("controller = "))
    text = text.replace(ref, f'controller = "{out}"')
    text = re.sub(r"^period_s = .*$", f"period_s = {period_s}", text, count=1, flags=re.M)
    text = text.replace("[sim]\n", f"[sim]\nactuation_delay_periods = {delay}\n", 1)
    (tmp_path / "rig.toml").write_text(text)
    return out, tmp_path / "rig.toml"


def _checked_and_settles_first_run(rig, period_s, capsys):
    """hil check passes the tuned rig behind its period of delay, and its first lockstep
    run through the CAN stack settles within 1 deg in 10 s (at most 0.2 deg peak to peak
    over the last 2 s), no fault, every measured step under the speed limit, |tau| below T."""
    from can_helpers import run_recorded

    capsys.readouterr()
    assert main(["check", str(rig)]) == 0
    assert "actuation delay 1" in capsys.readouterr().out
    cfg = load_run_config(rig).with_overrides(run={"lockstep": True, "duration_s": 10.0})
    rep, rec = run_recorded(cfg)
    assert not rep.faulted, rep.stats.fault
    err = np.degrees(rec["q"] - np.asarray(cfg.q_d))
    assert np.abs(err[-1]).max() < 1.0
    tail = err[-round(2.0 / period_s) :]
    assert (tail.max(axis=0) - tail.min(axis=0)).max() < 0.2
    speed = np.degrees(np.abs(np.diff(rec["q"], axis=0))).max() / period_s
    assert speed < cfg.safety.max_speed_deg_s
    assert (np.abs(rec["tau"]) < np.array(cfg.robot.torque_bounds)).all()


@pytest.mark.parametrize(
    "name, period_s, raised",
    [
        # the elbow's estimate, wound up by the transient, held at its bound: M_a raised
        ("demo.toml", 0.01, (1.0, 2.0)),
        # the centred links' estimates (bounded by 0) held at their floor: Gamma scaled
        ("arm3dof.toml", 0.005, (1.0, 1.0, 1.0, 1.0)),
    ],
)
def test_tuned_where_an_estimate_winds_up_to_its_bound_the_lockstep_run_settles(
    tmp_path, capsys, name, period_s, raised
):
    """Rigs behind a period of delay where, with Gamma = 1, the transient's saturated
    error winds phi_c up so far that a small parameter's estimate is held at its bound M_a
    and unwinds for tens of seconds (hil tune refused both before): the proposal passes hil
    check, and its first lockstep run through the CAN stack settles within 1 deg in 10 s,
    no fault, every measured step under the speed limit, |tau| below T."""

    import hil.tune as tune

    out, rig = _slow_rig(tmp_path, name, period_s, 1)
    assert main(["tune", str(rig), "--out", str(out)]) == 0, capsys.readouterr().err
    gains, text = load_controller(out), out.read_text()
    assert "Gamma = [" in text and "# M_aj / max M_a" in text
    assert gains.Gamma == pytest.approx([m / max(gains.M_a) for m in gains.M_a], rel=1e-5)
    robot = load_run_config(rig).robot
    floor = tune.M_A_FLOOR * max(robot.theta_bound)
    M_a = [max(tune.M_A_FACTOR * b, floor) * r for b, r in zip(robot.theta_bound, raised)]
    assert gains.M_a == pytest.approx(M_a, rel=1e-5)  # written to 6 digits
    assert ("2x that for theta_2" in text) == (raised[-1] == 2.0)
    _checked_and_settles_first_run(rig, period_s, capsys)


@pytest.mark.slow
def test_the_ur5e_at_10_ms_behind_a_period_tuned_settles_first_time(tmp_path, capsys):
    """The UR5e at 10 ms with a period of actuation delay (hil tune refused it before:
    its wrists' filter corner T_s A capped at 0.25 x Euler's edge held their K_P to 43, 12.5
    and 6.6 N m/rad, and the estimates the shoulder's tipping winds up to their bounds moved
    them over 1 deg; up to half the edge, 42, 50, 30): the proposal, from tune's second
    stage with M_a 1.25 x the theta bound, passes hil check at that
    delay, and its first lockstep run through the CAN stack settles within 1 deg in 10 s,
    no fault, every measured step under the speed limit, |tau| below T."""

    import hil.tune as tune

    out, rig = _slow_rig(tmp_path, "ur5e.toml", 0.01, 1)
    assert main(["tune", str(rig), "--out", str(out)]) == 0, capsys.readouterr().err
    gains, text = load_controller(out), out.read_text()
    robot = load_run_config(rig).robot
    floor = tune.M_A_FLOOR * max(robot.theta_bound)
    assert gains.M_a == pytest.approx([max(1.25 * b, floor) for b in robot.theta_bound], rel=1e-5)
    # the wrists' corners beyond the first stage's 0.25 x Euler's edge 2, within half of it
    assert max(0.01 * a for a in gains.A[3:]) > 0.25 * 2.0
    assert max(0.01 * a for a in gains.A) <= 0.5 * 2.0 + 1e-9
    assert "actuation delay 1" in text and "no candidate settled with those" in text
    _checked_and_settles_first_run(rig, 0.01, capsys)


def test_tune_says_which_limit_stops_it(monkeypatch):
    """Where no candidate settles and the best ends with an estimate held at its bound,
    tune tries Gamma scaled to M_a, then that parameter's M_a raised, then all of it again
    with the filter's corner up to half Euler's edge and M_a 1.25 x the theta bound, then
    refuses in one line naming what held (each trial here: the elbow's estimate held, 1.3
    deg off)."""
    import hil.tune as tune
    from hil.loaders import load_robot
    from hil.regulation import Timing

    seen = []

    def held(target, gains):
        seen.append((gains.Gamma, gains.M_a))
        return tune.Trial(False, 1.3, 0.0, (100.0, 100.0), held=(1,))

    monkeypatch.setattr(tune, "simulate", held)
    robot = load_robot(CONFIG / "robot_arm2dof.toml")
    rig = tune.RigRun((0.0, 0.0), 1000.0)
    with pytest.raises(tune.NotSettling) as exc:
        tune.propose(robot, 0.0025, (0.785, 0.785), timing=Timing.uniform(2, 1, 0), rig=rig)
    msg = str(exc.value)
    assert "\n" not in msg and "theta_hat_2 held at the bound M_a" in msg
    assert "nor with Gamma_j = M_aj / max M_a, nor with M_a of theta_2 raised 2x" in msg
    stage = "nor with the filter's corner up to 0.5 x Euler's edge and M_a = 1.25 x the theta"
    assert stage in msg  # the second stage, tried and named
    M_a = tune.adaptive_bound(robot, make_model(robot))
    gammas = {g for g, _ in seen}
    assert (1.0, 1.0) in gammas and (1.0, M_a[1] / M_a[0]) in gammas
    raised = (M_a[0], 2 * M_a[1])
    assert (1.0, raised[1] / raised[0]) in gammas and raised in {m for _, m in seen}
    floor = 0.02 * max(robot.theta_bound)
    slow = [max(1.25 * b, floor) for b in robot.theta_bound]
    assert any(m == pytest.approx(slow, rel=1e-12) for _, m in seen)


def _joint_decays(h, f, k_p, k_d, a, b, period_s, delay, seconds=20.0):
    """An independent run of one joint loop, linear: ``h q̈ + f q̇ = u`` integrated in 50
    steps a period (semi-implicit Euler), the controller as it runs (explicit Euler
    filter), its torque ``delay`` periods late; from a 1e-3 rad error. Whether the error's
    envelope shrinks (the last second's peak below a tenth of the first's)."""
    q, dq, qc, sub = 1e-3, 0.0, 0.0, 50
    queue = [0.0] * delay
    peaks = []
    steps = round(seconds / period_s)
    for _ in range(steps):
        vt = qc + b * q
        u = -k_p * q - k_d * vt
        qc -= period_s * a * vt
        queue.append(u)
        act = queue.pop(0)
        for _ in range(sub):
            dq += (act - f * dq) / h * (period_s / sub)
            q += dq * (period_s / sub)
        peaks.append(abs(q))
    n1 = round(1.0 / period_s)
    return max(peaks[-n1:]) < 0.1 * max(peaks[:n1])


@pytest.mark.parametrize("period_s, delay, omega", [(0.0025, 1, 10), (0.01, 0, 10), (0.01, 1, 5)])
def test_a_joint_loop_keeps_its_gain_margin_over_its_inertia_range(period_s, delay, omega):
    """What ``joint_design`` promises, run independently of :mod:`hil.regulation`: at both
    ends of the inertia range, the loop with its gains × and ÷ the margin still decays."""
    from hil.regulation import Timing
    from hil.tune import GAIN_MARGIN, joint_design

    lo, hi, f = 0.02, 0.1, 0.05
    d = joint_design(omega, (lo, hi), f, period_s, Timing.uniform(1, delay, 0))
    assert d is not None
    for h in (lo, hi):
        for s in (GAIN_MARGIN * 0.98, 1.0, 1.0 / (GAIN_MARGIN * 0.98)):
            assert _joint_decays(h, f, d.K_P * s, d.K_D * s, d.A, d.A / 4, period_s, delay)
    # the margin is not vacuous: far enough beyond it, the lightest end is unstable
    assert not _joint_decays(lo, f, d.K_P * 6, d.K_D * 6, d.A, d.A / 4, period_s, delay)


def test_tune_reads_the_rig_timing_before_its_controller_file_exists(tmp_path, capsys):
    """A run config whose controller file is what tune writes: its drive profile's timing
    is read from the whole config (the default protocol on receipt: no delay), not assumed."""
    code, out, _ = _tuned_rig(tmp_path, "demo.toml", ["--period", "0.005"])
    assert code == 0, capsys.readouterr().err
    assert "actuation delay 0" in out.read_text() and "torque on receipt" in out.read_text()
    # the file's header names the command that wrote it and the rig it was tuned for
    lines = out.read_text().splitlines()
    header = " ".join(ln[2:] for ln in lines[: lines.index("[controller]")])
    assert all(ln.startswith("# ") for ln in lines[: lines.index("[controller]")])
    command = f"hil tune {(CONFIG / 'demo.toml').as_posix()} --period 0.005"
    assert f"proposed by `{command}` for T_s = 5 ms, actuation delay 0" in header


def test_a_light_arm_on_mit_motors_tuned_checked_certified_settles_first_time(tmp_path, capsys):
    """A 2-joint URDF arm of a few hundredths of the paper's inertia on two AK80-9 (MIT, a
    period of delay, 1000 deg/s allowed): hil tune's proposal passes hil check, hil
    certify's verdict on the rig (its [certify] starts, the MIT wire's steps, the delay)
    is PASS, and its first lockstep run through the MIT twin settles within 1 deg in 10 s,
    no fault, every measured step under the speed limit."""
    from can_helpers import run_recorded

    code, _, rig = _tuned_rig(tmp_path, "sim_mit_light.toml")
    assert code == 0, capsys.readouterr().err
    assert main(["check", str(rig)]) == 0
    assert "actuation delay 1" in capsys.readouterr().out
    cert = tmp_path / "cert"
    code = main(["certify", str(rig), "--runs", "6", "--workers", "0", "--out", str(cert)])
    printed = capsys.readouterr().out
    assert code == 0 and "verdict: PASS" in printed, printed[-600:]
    cfg = load_run_config(rig).with_overrides(run={"lockstep": True})
    rep, rec = run_recorded(cfg)
    assert not rep.faulted, rep.stats.fault
    err = np.degrees(rec["q"] - np.asarray(cfg.q_d))
    assert np.abs(err[-1]).max() < 1.0
    speed = np.degrees(np.abs(np.diff(rec["q"], axis=0))).max() / cfg.run.period_s
    assert speed < cfg.safety.max_speed_deg_s
