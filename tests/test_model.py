"""The arm model against the paper's Property 1–3 and the laws of mechanics."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from firmware_sim.plant import Arm2DofPlant
from hil.model import make_model

GRID = np.linspace(-math.pi, math.pi, 13)


@pytest.fixture
def robot(paper_experiment):
    return paper_experiment.robot


@pytest.fixture
def plant(robot):
    return Arm2DofPlant(robot.plant, robot.torque_bounds)


def test_inertia_symmetric_positive_definite_within_paper_bounds(plant, robot):
    p1 = robot.property1
    for q1, q2 in itertools.product(GRID, GRID):
        H = np.array(plant.inertia((q1, q2)))
        assert H[0, 1] == H[1, 0]
        eig = np.linalg.eigvalsh(H)
        # Property 1a: mu_m I <= H(q) <= mu_M I (paper's numbers, 3 digits)
        assert eig.min() >= p1.mu_m * 0.995
        assert eig.max() <= p1.mu_M * 1.0005


def test_theta_from_the_masses_matches_eq_14(plant, robot):
    p = robot.plant
    theta = ((p.m1 * p.lc1 + p.m2 * p.l1) * p.g, p.m2 * p.lc2 * p.g)
    assert theta == pytest.approx(robot.theta, abs=3e-3)  # eq. 14 gives 3 decimals
    assert plant.theta == pytest.approx(theta)


def test_regressor_times_theta_is_the_dynamics_gravity(plant, robot):
    model = make_model(robot)
    for q in itertools.product(GRID, GRID):
        assert model.gravity(q, plant.theta) == pytest.approx(plant.gravity(q), abs=1e-12)
        # Property 2 with the paper's B_g = (40.29, 1.825)
        assert abs(plant.gravity(q)[0]) <= 40.29 * 1.001
        assert abs(plant.gravity(q)[1]) <= 1.825 * 1.002  # the paper rounds to 4 digits


def test_potential_regressor_integrates_the_gravity_regressor(robot):
    """Property 3: Gᵀ(q) = ∂ϒᵀ/∂q and ϒ(q*) = 0."""
    model = make_model(robot)
    assert model.potential(model.q_star) == pytest.approx([0.0, 0.0], abs=1e-15)
    h = 1e-6
    for q in itertools.product(GRID[::3], GRID[::3]):
        G = np.array(model.regressor(q))
        for i in range(2):
            dq = np.zeros(2)
            dq[i] = h
            dY = (np.array(model.potential(q + dq)) - np.array(model.potential(q - dq))) / (2 * h)
            assert dY == pytest.approx(G[i], abs=1e-8)


def test_coriolis_bound_property_1b(plant, robot):
    """‖C(q, q̇)‖ <= k_c ‖q̇‖ with the paper's k_c = 0.1455."""
    h0 = plant.h0
    rng = np.random.default_rng(1)
    for _ in range(200):
        q2 = rng.uniform(-math.pi, math.pi)
        v = rng.normal(size=2)
        h = -h0 * math.sin(q2)
        C = np.array([[h * v[1], h * (v[0] + v[1])], [-h * v[0], 0.0]])
        assert np.linalg.norm(C, 2) <= robot.property1.k_c * np.linalg.norm(v) * (1 + 1e-3)


def test_energy_conserved_without_friction_or_torque(robot):
    params = dataclasses.replace(robot.plant, viscous=(0.0, 0.0), substeps=8)
    plant = Arm2DofPlant(params, robot.torque_bounds)
    plant.reset((1.0, -0.5), (0.5, 2.0))
    e0 = plant.energy()
    for _ in range(4000):  # 10 s at 2.5 ms
        plant.advance(0.0025)
    assert plant.energy() == pytest.approx(e0, rel=1e-6)


def test_viscous_friction_only_dissipates(robot):
    plant = Arm2DofPlant(robot.plant, robot.torque_bounds)
    plant.reset((1.0, -0.5), (0.5, 2.0))
    e = plant.energy()
    for _ in range(400):
        plant.advance(0.0025)
        assert plant.energy() <= e + 1e-9
        e = plant.energy()


def test_hanging_at_rest_stays_at_rest(plant):
    plant.reset((0.0, 0.0))
    for _ in range(1000):
        plant.advance(0.0025)
    assert plant.q == [0.0, 0.0]
    assert plant.dq == [0.0, 0.0]


def test_static_equilibrium_with_gravity_torque(plant):
    q = (0.7, -0.3)
    plant.reset(q)
    plant.apply(plant.gravity(q))
    for _ in range(400):
        plant.advance(0.0025)
    assert plant.q == pytest.approx(q, abs=1e-9)


def test_actuator_bound_eq_2(plant):
    plant.apply([1000.0, -20.0])
    assert plant.tau == [150.0, -15.0]
    plant.apply([-3.0, 14.9])
    assert plant.tau == [-3.0, 14.9]


def test_encoder_quantization(robot):
    params = dataclasses.replace(robot.plant, encoder_counts_per_rev=1000)
    plant = Arm2DofPlant(params, robot.torque_bounds)
    plant.reset((0.0031, -0.0094))
    step = 2 * math.pi / 1000
    assert plant.positions() == pytest.approx([0.0, -1 * step])


def test_real_time_spans_integrate_like_whole_periods(robot):
    # A real-time node integrates the spans between frames (SYNC, then each torque a few
    # tens of µs later) with at most period/substeps per RK4 step, as
    # BusNode.integrate_to does. With torque held, splitting a period must not change the
    # trajectory beyond RK4's own error: compare against 8 fine steps per period. (One step
    # per period, twice the allowed size, already misses these bounds: 9e-10 rad, 3e-9 rad/s.)
    from firmware_sim.bus_node import BusNode

    period = 0.0025
    fine = Arm2DofPlant(dataclasses.replace(robot.plant, substeps=8), robot.torque_bounds)
    split = Arm2DofPlant(robot.plant, robot.torque_bounds)
    for p in (fine, split):
        p.reset((1.0, -0.5), (0.5, 2.0))
        p.apply([20.0, -3.0])

    class Node:  # only the time base integrate_to reads
        plant = split
        period_s = period

    t = 0.0
    for _ in range(400):  # 1 s
        fine.advance(period)
        for span in (4e-5, 1.3e-5, period - 5.3e-5):
            t += span
            BusNode.integrate_to(Node, t)  # type: ignore[arg-type]
    assert split.time == pytest.approx(1.0, abs=1e-9)
    assert split.q == pytest.approx(fine.q, abs=3e-10)
    assert split.dq == pytest.approx(fine.dq, abs=1e-9)
