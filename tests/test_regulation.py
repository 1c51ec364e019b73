"""The sampled-data regulation condition of ``hil check`` (:mod:`hil.regulation`).

Its figures are held to what the project's closed loop does, never to its own output:
the growth of a small error per period in the batched closed loop (an independent
discretisation: RK4 plant, the controller's own Euler steps) is the ρ the condition
computes; gains it accepts settle and gains it refuses do not, over random draws
(``bench/regulation_campaign.py``, a smaller sample here); the delay it models is the
one each drive profile's cycle has; Property 1 as stated is checked against the model.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil import batch
from hil.controllers import make_controller
from hil.errors import ConfigError, TuningError
from hil.loaders import load_experiment
from hil.model import make_model
from hil.plugins import load_simulator
from hil.regulation import Timing, printed_unit, property1_findings, spsdc_ga_form, target_rho
from hil.runconfig import load_run_config
from hil.tuning import check

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


@pytest.fixture(scope="module")
def exp():
    return load_experiment(CONFIG / "experiment_paper.toml")


def campaign_module():
    spec = importlib.util.spec_from_file_location(
        "regulation_campaign", ROOT / "bench/regulation_campaign.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["regulation_campaign"] = mod
    spec.loader.exec_module(mod)
    return mod


def growth_per_period(exp, gains, period_s, delay):
    """The batched closed loop started 1e-9 rad off its equilibrium (``θ̂`` = the plant's
    θ, ϑ = 0), run until the error has grown by about 1e5 (every saturation still in its
    linear zone): the growth per period of the error's envelope over the second half."""
    model = make_model(exp.robot)
    form = spsdc_ga_form(model, gains, period_s, exp.q_d)
    rho = target_rho(model.dynamics(), form, exp.q_d, period_s, Timing.uniform(2, delay))
    steps = int(math.log(1e5) / math.log(rho))
    ctrl = make_controller(model, gains, period_s, exp.q_d)
    plant = load_simulator().make_plant(exp.robot)
    y = model.potential(list(exp.q_d))
    phi = [s.inverse(t) + g * v for s, t, g, v in zip(ctrl.s_a, plant.theta, gains.Gamma, y)]
    arm = batch.ArmBatch.of([plant], exp.robot.torque_bounds)
    q0 = (np.asarray(exp.q_d) + np.array([1e-9, -1e-9]))[:, None]
    z = np.zeros((2, 1))
    d = batch.Draws(q0, z.copy(), z.copy(), np.array(phi)[:, None], np.zeros(1, np.int64),
                    np.zeros(1), np.array([delay == 1]))  # fmt: skip
    res = batch.closed_loop(batch.batch_controller(ctrl, 1), arm, d, steps, 1.0, record=True)
    e = np.abs(res.q[:, :, 0] - np.asarray(exp.q_d)).max(axis=1)
    w = 10  # the envelope: the largest error in each window of 10 periods
    env = np.array([e[i : i + w].max() for i in range(steps // 2, steps - w)])
    slope = np.polyfit(np.arange(len(env)), np.log(env), 1)[0]
    return rho, math.exp(slope), e.max()


@pytest.mark.parametrize(
    ("K_D", "period_s", "delay", "q_d"),
    [
        ((50.0, 1000.0), 0.0025, 0, None),  # the paper's target: the adaptation loop in it
        ((50.0, 8.0), 0.01, 1, (0.0, 0.0)),  # hanging (no gravity to hold through the delay
        ((50.0, 8.0), 0.005, 1, (0.0, 0.0)),  # line's first, empty, period)
    ],
)
def test_the_predicted_growth_per_period_is_the_closed_loop_s(exp, K_D, period_s, delay, q_d):
    gains = dataclasses.replace(exp.controllers["spsdc-ga"], K_D=K_D)
    at = exp if q_d is None else dataclasses.replace(exp, q_d=q_d)
    rho, grown, peak = growth_per_period(at, gains, period_s, delay)
    assert rho > 1.01  # an unstable equilibrium: its largest mode dominates
    assert peak < 1e-3  # every saturation in its linear zone throughout
    assert grown == pytest.approx(rho, rel=1e-2)


def test_the_paper_s_gains_pass_and_a_large_elbow_K_D_is_refused(exp, tmp_path, capsys):
    from hil.cli import main

    assert main(["check", str(CONFIG / "experiment_paper.toml")]) == 0
    out = capsys.readouterr().out
    assert "the whole loop at q_d (adaptation included): rho = 0.99" in out
    assert "joint elbow: rho = " in out and "slowest rate" in out
    ctrl = (
        (CONFIG / "spsdc_ga.toml").read_text().replace("K_D = [50.0, 8.0]", "K_D = [50.0, 1000.0]")
    )
    assert "1000.0" in ctrl
    (tmp_path / "spsdc_ga.toml").write_text(ctrl)
    exp_text = (CONFIG / "experiment_paper.toml").read_text()
    exp_text = exp_text.replace('"robot_arm2dof.toml"', f'"{CONFIG / "robot_arm2dof.toml"}"')
    exp_text = exp_text.replace(
        'controllers = { "spsdc-ga" = "spsdc_ga.toml", l00 = "l00.toml", sk97 = "sk97.toml" }',
        'controllers = { "spsdc-ga" = "spsdc_ga.toml" }',
    )
    (tmp_path / "exp.toml").write_text(exp_text)
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "check", str(tmp_path / "exp.toml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert "\n" not in line and "regulation:" in line and ">= 1" in line


def test_accepted_gains_settle_and_refused_ones_do_not_over_random_draws():
    """60 random gain sets × {2.5, 5, 10} ms × delay {0, 1}, each run 12 s (the campaign
    of the docs, smaller). Accepted: neither refused nor "too slow" (which counts with the
    refused: check says the set will not settle within a run). What check accepts without
    a warning settles; with a warning, most do (docs/regulation.md: 6.2 % of all accepted
    do not, on 200 sets; 8.0 % on this sample). The conditions alone: what a run's
    start-up checks (``hil check`` tries the move as well, below)."""
    rc = campaign_module()
    cases = rc.campaign(60, 11, [0.0025, 0.005, 0.01], [0, 1], 12.0, move=False)
    considered = [c for c in cases if c.torque_ok]
    passed = [c for c in considered if c.verdict == "accept"]
    accepted = [c for c in considered if c.verdict in ("accept", "warn")]
    settled = [c for c in considered if c.settled]
    refused = [c for c in considered if c.verdict == "refuse"]
    assert len(passed) >= 40 and len(settled) >= 40 and len(refused) >= 100
    assert sum(not c.settled for c in passed) <= 0.05 * len(passed)
    assert sum(not c.settled for c in accepted) <= 0.10 * len(accepted)
    assert sum(c.verdict in ("refuse", "slow") for c in settled) <= 0.15 * len(settled)
    assert sum(not c.settled for c in refused) >= 0.9 * len(refused)
    # the torque-bound conditions alone accept most sets that never settle
    assert sum(not c.settled for c in considered) >= 0.5 * len(considered)


def test_with_the_move_tried_accepted_gains_settle_on_an_arm_off_its_model():
    """``hil check`` of a run config tries the move on the model (hil/trial.py). On the
    model itself its verdict is the run's by construction (tests/test_move.py holds the
    move to the rig's run); the measure is an arm that is not its model: 40 sets, each
    run on the 2-DOF arm with masses, inertias and centres of mass 10 % off (viscous
    friction 20 %), what check tries still the model. docs/regulation.md, 200 sets: 7.2 %
    of the accepted do not settle (6.6 % with the conditions alone), 8.3 % of those that
    settle refused (15.9 %); on this sample 8.0 % (4 of 50) and 2.1 % (1 of 47)."""
    rc = campaign_module()
    cases = rc.campaign(40, 12, [0.0025, 0.005, 0.01], [0, 1], 12.0, move=True, perturb=0.1)
    t = rc.Tally.of(cases)
    assert t.acc_settled >= 35 and t.ref_unsettled >= 100, t
    assert t.unsettled_among_accepted <= 0.10, t
    assert t.refused_among_settled <= 0.20, t
    assert t.slow_settled + t.slow_unsettled == 0  # the move decides what was "too slow"


def test_a_loop_too_slow_to_settle_is_said_so_and_its_rate_is_the_closed_loop_s(exp):
    """A draw of the campaign whose whole loop is stable but whose slowest oscillation
    decays at 0.22 1/s (shoulder: K_D = 18, 3.4 Hz): check says it is too slow to settle,
    and the closed loop from the experiment's start still swings over the band at 12 s,
    its swing falling at the rate check computes (from 6-8 s to 10-12 s)."""
    from hil.experiment import closed_loop

    g = dataclasses.replace(
        exp.controllers["spsdc-ga"], K_P=(1153.0, 225.7), K_D=(17.97, 11.87), A=(36.42, 22.87),
        B=(7.923, 7.920), Gamma=(4.601, 0.02292), epsilon=0.5012,
    )  # fmt: skip
    rep = check(exp.robot, g, 0.0025, exp.q_d, Timing.uniform(2, 0))
    slow = [w for w in rep.warnings if w.startswith("regulation: too slow")]
    assert len(slow) == 1 and "it may not settle within a run (hil check tries the move)" in slow[0]
    from hil.regulation import SETTLE_RATE

    rate = rep.regulation.target.oscillation
    assert rate < SETTLE_RATE
    ctrl = make_controller(make_model(exp.robot), g, 0.0025, exp.q_d)
    plant = load_simulator().make_plant(exp.robot)
    tr = closed_loop(ctrl, plant, exp.q0, 4800, exp.robot.torque_bounds)
    err = np.degrees(tr.q - np.asarray(exp.q_d))
    early, late = err[2400:3200], err[4000:4800]
    pp_early, pp_late = np.ptp(early, axis=0).max(), np.ptp(late, axis=0).max()
    assert pp_late > 0.2  # not settled at 12 s
    assert math.log(pp_early / pp_late) / 4.0 == pytest.approx(rate, rel=0.15)


def test_a_limit_cycle_that_barely_grows_within_the_band_warns_and_the_run_settles(exp):
    """A draw of the campaign whose band scan has rho just above 1 within the band (growing
    slower than CYCLE_GROWTH): within the one-harmonic scan's error, so check warns
    instead of refusing, and the closed loop from the experiment's start settles."""
    g = dataclasses.replace(
        exp.controllers["spsdc-ga"], K_P=(1272.0, 286.7), K_D=(68.39, 140.7), A=(32.92, 52.22),
        B=(41.58, 17.09), Gamma=(1.592, 0.016), epsilon=1.115,
    )  # fmt: skip
    rep = check(exp.robot, g, 0.0025, exp.q_d, Timing.uniform(2, 0))
    weak = [w for w in rep.warnings if "limit cycle" in w and "it may settle or not" in w]
    assert len(weak) == 1
    final, swing = campaign_module().simulate(exp, [g], 0.0025, [0], 12.0)
    assert final.max() <= 1.0 and swing.max() <= 0.2


def test_a_urdf_arm_settles_where_its_adaptation_holds_parameters_at_a_bound():
    """The 3-DOF arm at its target: G(q_d) has 2 independent rows for 4 parameters, so
    θ̂ = θ is one equilibrium of a set. For a draw of the campaign the band scan at θ̂ = θ
    predicts a limit cycle (rho 1.012 at 0.84 deg) while θ̂ = θ grows through no
    oscillation; the run settles, ending with parameters at ±M_a and G_d θ̂ = G_d θ; check
    accepts it with a warning naming the equilibrium it judged, and the one the run ends
    at is stable in its own linearisation (part 2)."""
    from hil.experiment import closed_loop

    rc = campaign_module()
    arm = rc.load_arm("arm3dof")
    g = dataclasses.replace(
        arm.controllers["spsdc-ga"], K_P=(94.47, 235.8, 195.4), K_D=(64.44, 416.0, 11.04),
        A=(37.80, 27.88, 68.73), B=(52.26, 8.537, 46.27), Gamma=(0.4281, 3.121, 4.845, 1.622),
        epsilon=8.234,
    )  # fmt: skip
    rep = check(arm.robot, g, 0.0025, arm.q_d, Timing.uniform(3, 0))
    assert any("settles only where the adaptation holds" in w for w in rep.warnings)
    reg = rep.regulation
    model = make_model(arm.robot)
    ctrl = make_controller(model, g, 0.0025, arm.q_d)
    tr = closed_loop(ctrl, load_simulator().make_plant(arm.robot), arm.q0, 4800,
                     arm.robot.torque_bounds)  # fmt: skip
    err = np.degrees(tr.q - np.asarray(arm.q_d))
    assert np.abs(err[-1]).max() < 0.01 and np.ptp(err[-800:], axis=0).max() < 0.01
    th = tr.theta_hat[-1]
    held = tuple(j for j, (t, m) in enumerate(zip(th, g.M_a)) if abs(t) > 0.999 * m)
    Gd = np.asarray(model.regressor(list(arm.q_d)))
    assert held and np.abs(Gd @ (th - np.asarray(model.theta))).max() < 1e-3
    ends = [t for t in reg.rests if t.held == held]
    assert len(ends) == 1 and ends[0].rho < 1.0
    assert max(v for _, v in reg.decisive(reg.target)) > 1.0  # θ̂ = θ alone: refused


@pytest.mark.parametrize(
    ("name", "delay"),
    [
        ("sim_vcan.toml", (0, 0)),
        ("sim_cia402.toml", (1, 1)),
        ("sim_mit.toml", (1, 1)),
        ("sim_moteus.toml", (1, 1)),
        ("sim_robstride.toml", (1, 1)),
        ("sim_odrive.toml", (0, 0)),
        ("sim_two_buses.toml", (0, 1)),
    ],
)
def test_each_profile_declares_the_delay_its_cycle_has(name, delay):
    """The README's cycle of each protocol (and each lockstep run equals the CAN-free loop
    with exactly that delay: tests/test_mit.py, test_moteus.py, test_odrive.py, ...)."""
    t = load_run_config(CONFIG / name).loop_timing()
    assert t.actuation_delay == delay and t.measurement_age == (0, 0)


def test_a_mode_changes_the_declared_delay(tmp_path):
    text = (CONFIG / "sim_cia402.toml").read_text()
    assert 'rpdo_actuation = "next_sync"' in text
    p = tmp_path / "c.toml"
    p.write_text(text.replace('rpdo_actuation = "next_sync"', 'rpdo_actuation = "on_receipt"'))
    cfg = load_run_config(_absolute(p, CONFIG))
    assert cfg.loop_timing().actuation_delay == (0, 0)
    p.write_text(
        (CONFIG / "sim_vcan.toml")
        .read_text()
        .replace("[sim]", "[sim]\nactuation_delay_periods = 1")
    )
    assert load_run_config(_absolute(p, CONFIG)).loop_timing().actuation_delay == (1, 1)


def _absolute(p, base):
    """``p`` with the files it names (robot, controller, EDS) taken from ``base``."""
    lines = []
    for ln in p.read_text().splitlines():
        for key in ("robot", "controller", "eds"):
            if ln.startswith(f"{key} = "):
                ln = f'{key} = "{base / ln.split(chr(34))[1]}"'
        lines.append(ln)
    p.write_text("\n".join(lines) + "\n")
    return p


def test_certify_of_a_delayed_rig_cannot_leave_its_delay_out(tmp_path):
    from hil.certify import load_certify

    p = _absolute_copy(tmp_path, "sim_mit.toml", '\n[certify]\ndelay = "off"\n')
    with pytest.raises(ConfigError, match="less delay than the rig"):
        load_certify(p)
    p = _absolute_copy(tmp_path, "sim_mit.toml", "\n[certify]\nworst_cases = 0\n")
    _, spec = load_certify(p)
    assert spec.delay == "on"


def _absolute_copy(tmp_path, name, extra):
    p = tmp_path / name
    p.write_text((CONFIG / name).read_text() + extra)
    return _absolute(p, CONFIG)


def test_a_rig_with_a_delay_is_checked_with_it(tmp_path):
    """The paper's gains at 5 ms: they settle with the default protocol's drives and not
    behind MIT's one period (measured: elbow 3.9 deg peak to peak over the last 2 s)."""
    exp = load_experiment(CONFIG / "experiment_paper.toml")
    g = exp.controllers["spsdc-ga"]
    check(exp.robot, g, 0.005, exp.q_d, Timing.uniform(2, 0))
    with pytest.raises(TuningError, match="regulation"):
        check(exp.robot, g, 0.005, exp.q_d, Timing.uniform(2, 1))
    rc = campaign_module()
    final, swing = rc.simulate(exp, [g], 0.005, [0, 1], 12.0)
    assert swing[0, 0].max() <= 0.2 and final[0, 0].max() <= 1.0
    assert swing[0, 1].max() > 1.0


def test_property1_as_stated_is_checked_against_the_model(exp):
    """The paper's rounded μ_m = 0.088, μ_M = 2.533 for the model's 0.087750 and 2.53338
    (eq. 14 at q2 = 0: the extreme eigenvalues of H, computed here in closed form)."""
    p = exp.robot.plant
    a11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2) + p.I1 + p.I2
    a12, h = p.m2 * p.lc2**2 + p.I2, p.m2 * p.l1 * p.lc2
    eig = np.linalg.eigvalsh(np.array([[a11 + 2 * h, a12 + h], [a12 + h, a12]]))
    model = {"mu_m": eig[0], "mu_M": eig[1], "f_m": 0.175, "f_M": 2.288}
    refused, warned = property1_findings(exp.robot.property1, model)
    assert not refused and len(warned) == 2
    rep = check(exp.robot, exp.controllers["spsdc-ga"])
    assert sum("robot.property1.mu_" in w for w in rep.warnings) == 2
    wrong = dataclasses.replace(exp.robot.property1, mu_m=0.0885)
    with pytest.raises(ConfigError, match=r"mu_m = 0\.0885 is above"):
        check(dataclasses.replace(exp.robot, property1=wrong), exp.controllers["spsdc-ga"])
    assert printed_unit(0.088) == pytest.approx(1e-3) and printed_unit(2.5) == 0.1
