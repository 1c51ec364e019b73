"""The batched loop (hil.batch) equals the scalar closed loop, sample for sample.

Each sample of one batch has its own arm, friction (off, sliding, or a static level high
enough to hold a joint at rest), start state, encoder and torque quantization, delay,
jitter and missed samples; the reference is hil.experiment.closed_loop on the scalar
controller and plant for the same draw. A batch that ignored a sample's friction, mixed
up samples, mis-timed a jitter split or ran a missed sample's controller would differ by
far more than 1e-9.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hil import batch
from hil.controllers import make_controller
from hil.experiment import closed_loop, quantizer
from hil.model import make_model
from hil.plugins import load_simulator

B = 6
STEPS = 300  # 0.75 s


@pytest.fixture(scope="module")
def draws(paper_experiment):
    exp = paper_experiment
    rng = np.random.default_rng(17)
    base = exp.robot.plant
    robots = []
    for b in range(B):
        plant = dataclasses.replace(
            base,
            m1=base.m1 * rng.uniform(0.9, 1.1),
            lc2=base.lc2 * rng.uniform(0.9, 1.1),
            coulomb_enabled=b in (1, 2, 4, 5),
            # sample 2: joint 1 held at rest by a static level above T_1, joint 2 free
            static_friction=(200.0, 2.5) if b == 2 else (9.0, 2.5),
        )
        robots.append(dataclasses.replace(exp.robot, plant=plant))
    at_rest = np.arange(B) == 2
    d = batch.Draws(
        q0=np.where(at_rest, 0.0, rng.uniform(-2.0, 2.0, (2, B))),
        dq0=np.where(at_rest, 0.0, rng.uniform(-1.0, 1.0, (2, B))),
        q_c0=rng.uniform(-1.0, 1.0, (2, B)),
        phi_c0=rng.uniform(-5.0, 5.0, (2, B)),
        encoder_counts=np.array([0, 4096, 1 << 20, 0, 2048, 1 << 16]),
        torque_lsb=np.array([0.0, 1e-4, 1e-3, 0.0, 0.01, 1e-4]),
        delay=np.array([False, True, False, True, True, False]),
        jitter=rng.uniform(0.0, 0.001, (STEPS, B)) * (np.arange(B) >= 3),
        missed=(rng.random((STEPS, B)) < 0.05) & (np.arange(B) >= 4),
    )
    return exp, robots, d


def scalar(exp, robot, gains, d, b):
    model = make_model(exp.robot)
    ctrl = make_controller(model, gains, exp.period_s, exp.q_d)
    ctrl.reset(d.q_c0[:, b], d.phi_c0[:, b])
    counts, lsb = int(d.encoder_counts[b]), float(d.torque_lsb[b])
    return closed_loop(
        ctrl,
        load_simulator().make_plant(robot),
        d.q0[:, b],
        STEPS,
        exp.robot.torque_bounds,
        position_quantizer=quantizer(2 * math.pi / counts) if counts else None,
        torque_quantizer=quantizer(lsb, toward_zero=True) if lsb else None,
        dq0=d.dq0[:, b],
        actuation_delay=int(d.delay[b]),
        jitter=list(d.jitter[:, b]),
        missed=list(d.missed[:, b]),
    )


@pytest.mark.parametrize("name", ["spsdc-ga", "l00", "sk97"])
def test_every_sample_equals_the_scalar_closed_loop(draws, name):
    exp, robots, d = draws
    gains = exp.controllers[name]
    model = make_model(exp.robot)
    sim = load_simulator()
    arm = batch.ArmBatch.of([sim.make_plant(r) for r in robots], exp.robot.torque_bounds)
    bc = batch.batch_controller(make_controller(model, gains, exp.period_s, exp.q_d), B)
    res = batch.closed_loop(bc, arm, d, STEPS, math.radians(1.0), record=True)
    for b in range(B):
        ref = scalar(exp, robots[b], gains, d, b)
        assert np.max(np.abs(res.q[:, :, b] - ref.q)) < 1e-9, b
        assert np.max(np.abs(res.u[:, :, b] - ref.u)) < 1e-9, b
        assert np.max(np.abs(res.tau[:, :, b] - ref.tau)) < 1e-9, b
        margin = np.min(np.asarray(exp.robot.torque_bounds) - np.abs(ref.u), axis=0)
        assert res.min_margin[:, b] == pytest.approx(margin, abs=1e-9)
    # the cases are really exercised: a joint held by stiction, a delay, held samples
    assert np.all(res.q[:, 0, 2] == 0.0) and np.ptp(res.q[:, 1, 2]) > 0.1
    assert np.all(res.tau[0, :, 1] == 0.0) and np.any(res.u[0, :, 1] != 0.0)
    held = d.missed[1:, 4]
    assert np.all(res.u[1:, :, 4][held] == res.u[:-1, :, 4][held])


def test_jitter_and_missed_samples_change_the_run(draws):
    """The timing faults are not no-ops: without them sample 5 follows another path."""
    exp, robots, d = draws
    gains = exp.controllers["spsdc-ga"]
    with_faults = scalar(exp, robots[5], gains, d, 5)
    clean = dataclasses.replace(d, jitter=np.zeros_like(d.jitter), missed=np.zeros_like(d.missed))
    without = scalar(exp, robots[5], gains, clean, 5)
    assert np.max(np.abs(with_faults.u - without.u)) > 1e-3


@pytest.mark.parametrize("name", ["spsdc-ga", "l00", "sk97"])
def test_the_compiled_loop_equals_the_numpy_one(draws, name):
    """hil.batch_numba (the optional compiled engine): the same figures per sample."""
    pytest.importorskip("numba")
    from hil import batch_numba

    exp, robots, d = draws
    model = make_model(exp.robot)
    arm = batch.ArmBatch.of(
        [load_simulator().make_plant(r) for r in robots], exp.robot.torque_bounds
    )
    gains = exp.controllers[name]

    def fresh():
        return batch.batch_controller(make_controller(model, gains, exp.period_s, exp.q_d), B)

    tail = STEPS // 3
    ref = batch.closed_loop(fresh(), arm, d, STEPS, math.radians(1.0), tail=tail)
    got = batch_numba.closed_loop(fresh(), arm, d, STEPS, math.radians(1.0), tail=tail)
    assert np.max(np.abs(got.min_margin - ref.min_margin)) < 1e-9
    assert np.max(np.abs(got.final_error - ref.final_error)) < 1e-9
    assert np.array_equal(got.last_outside, ref.last_outside)
    # and the motion hil certify judges (limit cycles, the rig's safety), as numpy's
    assert got.motion is not None and ref.motion is not None
    for key in ("peak_speed", "q_lo", "q_hi", "u_peak", "tail_swing"):
        assert np.max(np.abs(getattr(got.motion, key) - getattr(ref.motion, key))) < 1e-9, key
    assert np.array_equal(got.motion.tail_reversals, ref.motion.tail_reversals)


def test_each_sample_s_own_gains_equal_the_scalar_loop_with_them(draws):
    """SP-SDc-ga with one gain set per sample (a campaign over gains,
    bench/regulation_campaign.py), saturations of both kinds: each sample equals the
    scalar loop of its own gains; and the online motion figures equal the recorded run's."""
    exp, robots, d = draws
    base = exp.controllers["spsdc-ga"]
    rng = np.random.default_rng(3)
    sets = [
        dataclasses.replace(
            base,
            K_P=tuple(k * rng.uniform(0.5, 2) for k in base.K_P),
            K_D=tuple(k * rng.uniform(0.5, 5) for k in base.K_D),
            M_D=tuple(m * rng.uniform(0.5, 1) for m in base.M_D),
            epsilon=float(rng.uniform(0.5, 5)),
            sat_P="tanh" if b % 2 else "sat",
        )
        for b in range(B)
    ]
    model = make_model(exp.robot)
    cs = [make_controller(model, g, exp.period_s, exp.q_d) for g in sets]
    sats = {type(c.s_P[0]).__name__ for c in cs}
    arm = batch.ArmBatch.of(
        [load_simulator().make_plant(r) for r in robots], exp.robot.torque_bounds
    )
    with pytest.raises(ValueError, match="one kind"):
        batch.BatchSpsdcGa(cs[0], B, cs)  # sat_P differs between samples
    same = [dataclasses.replace(g, sat_P="sat") for g in sets]
    cs = [make_controller(model, g, exp.period_s, exp.q_d) for g in same]
    bc = batch.BatchSpsdcGa(cs[0], B, cs)
    res = batch.closed_loop(bc, arm, d, STEPS, math.radians(1.0), record=True, tail=100)
    for b in range(B):
        ref = scalar(exp, robots[b], same[b], d, b)
        assert np.max(np.abs(res.q[:, :, b] - ref.q)) < 1e-9, b
        assert np.max(np.abs(res.u[:, :, b] - ref.u)) < 1e-9, b
    assert len(sats) == 2 and len({g.K_P for g in same}) == B
    ref = batch.Motion.of(res.q, res.u, exp.period_s, 100)
    for f in ("peak_speed", "q_lo", "q_hi", "u_peak", "tail_swing", "tail_reversals"):
        assert np.allclose(getattr(res.motion, f), getattr(ref, f), rtol=0, atol=1e-12), f
