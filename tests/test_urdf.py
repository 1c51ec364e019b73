"""Robots from a URDF (hil/urdf.py): the gravity regressor and its potential against
Pinocchio and against the paper's hand-coded arm, Property 1 against its definition."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="robots from a URDF need pin (pip install pin)")

from firmware_sim.plant import Arm2DofPlant  # noqa: E402
from hil.loaders import load_robot  # noqa: E402
from hil.model import make_model  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "config"
ROBOTS = sorted((CONFIG / "robots").glob("*.toml"))


@pytest.fixture(scope="module", params=ROBOTS, ids=lambda p: p.stem)
def arm(request):
    robot = load_robot(request.param)
    return robot, make_model(robot)


def _random_q(model, rng, k=20):
    lo = np.array([r[0] for r in model.joint_ranges])
    hi = np.array([r[1] for r in model.joint_ranges])
    return rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi), (k, model.n))


def test_regressor_times_theta_is_pinocchios_gravity(arm):
    robot, model = arm
    pmodel = pin.buildModelFromUrdf(robot.params.urdf)  # independent of the reduction
    data = pmodel.createData()
    for q in _random_q(model, np.random.default_rng(1)):
        g = pin.computeGeneralizedGravity(pmodel, data, q)
        assert np.allclose(model.gravity(q, robot.theta), g, rtol=1e-9, atol=1e-9)


def test_gradient_of_the_potential_is_the_gravity(arm):
    robot, model = arm
    theta = np.array(robot.theta)
    assert np.allclose(model.potential(model.q_star), 0.0, atol=1e-12)  # ϒ(q*) = 0
    h = 1e-6
    for q in _random_q(model, np.random.default_rng(2), 8):
        grad = []
        for i in range(model.n):
            dq = np.zeros(model.n)
            dq[i] = h
            up = np.dot(model.potential(q + dq), theta)
            dn = np.dot(model.potential(q - dq), theta)
            grad.append((up - dn) / (2 * h))
        assert np.allclose(grad, model.gravity(q, robot.theta), rtol=1e-6, atol=1e-6)


def test_paper_arm_urdf_matches_the_hand_coded_arm():
    robot = load_robot(CONFIG / "robots" / "arm2dof_urdf.toml")
    model = make_model(robot)
    plant = Arm2DofPlant(load_robot(CONFIG / "robot_arm2dof.toml").plant, (150.0, 15.0))
    for q in _random_q(model, np.random.default_rng(3)):
        assert np.allclose(model.gravity(q, robot.theta), plant.gravity(q), rtol=1e-12)
    assert robot.torque_bounds == (150.0, 15.0)  # the URDF's effort limits


def test_property1_bounds_hold_on_the_paper_arm():
    """The computed μ_m, μ_M, k_c bracket the paper's (section 5) within the stated margin."""
    p1 = load_robot(CONFIG / "robots" / "arm2dof_urdf.toml").property1
    assert p1.mu_m <= 0.088 and p1.mu_m >= 0.088 * 0.94
    assert p1.mu_M >= 2.533 and p1.mu_M <= 2.533 * 1.06
    # k_c: C of Reyes & Kelly, |C(q, v)| <= k_c |v|, max over q of sqrt(sum_k |C_k|^2)
    m2, l1, lc2 = 3.880, 0.45, 0.048
    assert p1.k_c >= m2 * l1 * lc2 * math.sqrt(2) * 0.99
    assert (p1.f_m, p1.f_M) == (0.175, 2.288)


def test_property1_inertia_and_coriolis_bounds_hold_at_random_states(arm):
    robot, model = arm
    chain = model.chain
    p1 = robot.property1
    rng = np.random.default_rng(4)
    for q in _random_q(model, rng, 30):
        ev = np.linalg.eigvalsh(chain.inertia(q))
        assert p1.mu_m <= ev[0] and ev[-1] <= p1.mu_M
        v = rng.normal(size=model.n)
        C = pin.computeCoriolisMatrix(chain.model, chain.data, q, v)
        assert np.linalg.norm(C @ v) <= p1.k_c * np.linalg.norm(v) ** 2


def test_per_link_uncertainty_bounds_theta_of_every_perturbed_arm():
    """Links' masses ±10 %, centres of mass ±1 cm (config/robots/ur5e.toml): for random arms
    inside that box, Pinocchio's gravity of the perturbed arm is G(q) θ' with |θ'| within
    the computed theta_max (θ' fitted from the perturbed gravity, not from the reduction)."""
    robot = load_robot(CONFIG / "robots" / "ur5e.toml")
    model = make_model(robot)
    assert robot.params.mass_uncertainty == 0.1 and robot.params.com_uncertainty_m == 0.01
    bound = np.array(robot.theta_max)
    rng = np.random.default_rng(5)
    qs = _random_q(model, rng, 60)
    G = np.vstack([model.regressor(q) for q in qs])
    for _ in range(10):
        pm = pin.buildModelFromUrdf(robot.params.urdf)
        for k in range(1, pm.njoints):
            inertia = pm.inertias[k]
            m = inertia.mass * rng.uniform(0.9, 1.1)
            c = inertia.lever + rng.uniform(-0.01, 0.01, 3)
            pm.inertias[k] = pin.Inertia(m, c, inertia.inertia)
        data = pm.createData()
        g = np.concatenate([pin.computeGeneralizedGravity(pm, data, q) for q in qs])
        theta = np.linalg.lstsq(G, g, rcond=None)[0]
        assert np.allclose(G @ theta, g, atol=1e-8)  # the same base parameters explain it
        assert (np.abs(theta) <= bound * (1 + 1e-9) + 1e-9).all()
