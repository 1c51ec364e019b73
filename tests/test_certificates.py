"""`hil check` certifies only what holds: regressor bounds, θ bounds, discrete time, Corollary 1.

Each defect of issue 13 is reproduced here: a config the old checker certified although
its claim is false, shown false by running the controller itself.
"""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from hil.bounds import regressor_sup, sampled_regressor_sup, sup_abs_sin
from hil.controllers import make_controller
from hil.errors import ConfigError, TuningError
from hil.loaders import load_robot
from hil.model import RobotModel, make_model
from hil.tuning import check

T_S = 0.0025


def G_arm(q):
    """Eq. (14), written out again."""
    return np.array([[math.sin(q[0]), math.sin(q[0] + q[1])], [0.0, math.sin(q[0] + q[1])]])


def robot_file(tmp_path, root, replace: dict[str, str]):
    text = (root / "config/robot_arm2dof.toml").read_text()
    for a, b in replace.items():
        assert a in text, a
        text = text.replace(a, b)
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.fixture
def exp(paper_experiment):
    return paper_experiment


@pytest.fixture
def spsdc(exp):
    return exp.controllers["spsdc-ga"]


# ------------------------------------------------------------------ regressor bounds


def test_regressor_bounds_a_tenth_of_the_truth_are_refused(exp, spsdc):
    """Issue 13: B_G/10 with M_D = (100, 10) was certified |u_1| <= 135.3 < T_1 = 150."""
    robot = dataclasses.replace(exp.robot, regressor_bounds=((0.1, 0.1), (0.0, 0.1)))
    gains = dataclasses.replace(spsdc, M_D=(100.0, 10.0))
    # The claim is false: one step of the controller at q = (270°, 0) with θ̂ = +M_a and
    # ϑ large gives u_1 = −30 − 100 − 50 − 3 = −183 N m (eq. 4 with sin q1 = sin(q1+q2) = −1).
    c = make_controller(make_model(exp.robot), gains, T_S, exp.q_d)
    c.reset(q_c0=[1e3, 1e3], phi_c0=[1e4, 1e4])
    u = c.step([1.5 * math.pi, 0.0])
    assert u[0] == pytest.approx(-183.0, abs=1e-6) and abs(u[0]) > 150.0
    with pytest.raises(ConfigError) as ei:
        check(robot, gains, period_s=T_S, q_d=exp.q_d)
    msg = str(ei.value)
    assert "robot.regressor_bounds[0][0] = 0.1" in msg and "sup |G_11(q)| = 1" in msg


def with_regressor_bounds(tmp_path, root, bounds: str):
    table = "[robot.property1]"
    return robot_file(tmp_path, root, {table: f"regressor_bounds = {bounds}\n\n{table}"})


def test_too_low_regressor_bounds_in_a_file_are_one_line_naming_file_and_key(tmp_path, root):
    p = with_regressor_bounds(tmp_path, root, "[[1.0, 0.5], [0.0, 1.0]]")
    with pytest.raises(ConfigError) as ei:
        load_robot(p)
    msg = str(ei.value)
    assert msg.startswith(str(p)) and "\n" not in msg
    assert "robot.regressor_bounds[0][1] = 0.5" in msg and "sup |G_12(q)| = 1" in msg


def test_negative_regressor_bounds_are_refused(tmp_path, root):
    p = with_regressor_bounds(tmp_path, root, "[[1.0, 1.0], [-0.1, 1.0]]")
    with pytest.raises(ConfigError, match=r"regressor_bounds.*>= 0.*-0.1"):
        load_robot(p)


def test_regressor_bounds_default_to_the_computed_sup(exp, spsdc):
    # The robot file states none: they are computed, and (3b)'s B^Ma_g follows from them.
    assert exp.robot.regressor_bounds is None
    grid = np.linspace(-math.pi, math.pi, 721)
    brute = np.max([np.abs(G_arm((a, b))) for a in grid for b in grid[::4]], axis=0)
    model = make_model(exp.robot)
    assert np.array(model.regressor_bounds) == pytest.approx(brute, abs=1e-4)
    rep = check(exp.robot, spsdc, period_s=T_S, q_d=exp.q_d)
    M_a = np.array(spsdc.M_a)
    assert rep.gravity_bound == pytest.approx(brute @ M_a, abs=1e-3)


@pytest.mark.parametrize(
    "ranges_deg",
    [((-30.0, 30.0), (0.0, 45.0)), ((100.0, 170.0), (-20.0, 5.0)), ((-200.0, -95.0), (10.0, 80.0))],
)
def test_analytic_sup_over_joint_ranges_against_a_brute_force_grid(exp, ranges_deg):
    robot = dataclasses.replace(exp.robot, joint_ranges_deg=ranges_deg)
    sup = regressor_sup(make_model(robot))
    assert sup.exact
    (a1, b1), (a2, b2) = (np.radians(r) for r in ranges_deg)
    g1, g2 = np.linspace(a1, b1, 801), np.linspace(a2, b2, 201)
    brute = np.max([np.abs(G_arm((x, y))) for x in g1 for y in g2], axis=0)
    assert np.array(sup.values) == pytest.approx(brute, abs=2e-5)
    assert np.all(np.array(sup.values) >= brute - 1e-12)
    for i in range(2):
        for j in range(2):
            q = sup.argmax[i][j]
            assert abs(G_arm(q)[i, j]) == pytest.approx(sup.values[i][j], abs=1e-12)


def test_sup_abs_sin_edges():
    assert sup_abs_sin(0.0, 0.1)[0] == pytest.approx(math.sin(0.1))
    assert sup_abs_sin(-0.1, 0.05)[0] == pytest.approx(math.sin(0.1))
    assert sup_abs_sin(1.0, 2.0) == (1.0, pytest.approx(math.pi / 2))
    assert sup_abs_sin(-7.0, -4.0)[0] == 1.0


class Arm3(RobotModel):
    """A made-up 3-joint regressor (no analytic sup): the generic routine must find its sups."""

    n = 3
    p = 2

    def __init__(self, ranges):
        self.joint_ranges = ranges

    def regressor_into(self, q, out):
        out[0][0] = math.sin(q[0]) * math.cos(q[1] - 0.3)
        out[0][1] = math.sin(q[0] + q[1] + q[2]) ** 3
        out[1][0] = 0.0
        out[1][1] = math.cos(q[1]) * math.sin(2 * q[2])
        out[2][0] = 0.2 * math.cos(q[0] - q[2])
        out[2][1] = math.sin(q[1] + q[2]) * math.sin(q[0])

    def potential_into(self, q, out):  # pragma: no cover - not needed for bounds
        raise NotImplementedError


@pytest.mark.parametrize(
    "ranges",
    [
        ((-math.pi, math.pi),) * 3,
        ((0.1, 0.9), (-0.4, 0.2), (1.0, 1.3)),
        ((-2.0, -1.0), (0.0, 2.5), (-0.5, 0.5)),
    ],
)
def test_sampled_sup_finds_the_maximum_and_adds_its_stated_margin(ranges):
    model = Arm3(ranges)
    sup = sampled_regressor_sup(model, ranges)
    assert not sup.exact
    axes = [np.linspace(lo, hi, 61) for lo, hi in ranges]
    Q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    out = [[0.0, 0.0] for _ in range(3)]
    brute = np.zeros((3, 2))
    for q in Q:
        model.regressor_into(q, out)
        brute = np.maximum(brute, np.abs(out))
    found = np.array(sup.values)
    # local maximisation reaches at least what a 61³ grid sees, and never claims more than
    # it evaluated (each value is attained at its argmax, inside the ranges)
    assert np.all(found >= brute - 1e-9)
    for i in range(3):
        for j in range(2):
            q = sup.argmax[i][j]
            assert all(lo - 1e-12 <= v <= hi + 1e-12 for v, (lo, hi) in zip(q, ranges))
            model.regressor_into(q, out)
            assert abs(out[i][j]) == pytest.approx(found[i, j], abs=1e-12)
    assert np.array(sup.bounds()) == pytest.approx(found * (1 + sup.margin))
    assert sup.margin > 0


def test_stated_joint_ranges_tighten_the_certificate(exp, spsdc):
    ranges = ((-30.0, 30.0), (-30.0, 30.0))
    robot = dataclasses.replace(exp.robot, joint_ranges_deg=ranges)
    rep = check(robot, spsdc, period_s=T_S, q_d=(0.2, 0.1))
    # sup|sin q1| = 1/2 and sup|sin(q1+q2)| = sin 60°
    s = math.sin(math.radians(60.0))
    assert rep.gravity_bound == pytest.approx((0.5 * 50 + s * 3, s * 3))


# ------------------------------------------------------------------ θ bound of (3a)


def test_a_robot_without_a_known_bound_of_theta_is_refused(tmp_path, root):
    p = robot_file(tmp_path, root, {"theta_uncertainty = 0.2": ""})
    with pytest.raises(ConfigError, match=r"theta_max.*theta_uncertainty"):
        load_robot(p)


def test_3a_is_checked_against_the_stated_bound_not_the_true_theta(tmp_path, root, exp, spsdc):
    # θ1 = 38.465 < M_a1 = 50, but ±40 % allows |θ1| up to 53.85: (3a) is not guaranteed.
    robot = load_robot(
        robot_file(tmp_path, root, {"theta_uncertainty = 0.2": "theta_uncertainty = 0.4"})
    )
    assert robot.theta_bound == pytest.approx((38.465 * 1.4, 1.825 * 1.4))
    with pytest.raises(TuningError, match=r"\(3a\).*may reach 53\.85 .*>= M_a1 = 50"):
        check(robot, spsdc, period_s=T_S, q_d=exp.q_d)
    robot = dataclasses.replace(robot, theta_uncertainty=None, theta_max=(49.0, 2.9))
    assert check(robot, spsdc, period_s=T_S, q_d=exp.q_d).theta_bound == (49.0, 2.9)


def test_theta_max_below_the_nominal_theta_is_refused(tmp_path, root):
    p = robot_file(tmp_path, root, {"theta_uncertainty = 0.2": "theta_max = [30.0, 3.0]"})
    with pytest.raises(ConfigError, match=r"theta_max\[0\] = 30 is below \|theta\[0\]\| = 38.465"):
        load_robot(p)


# ------------------------------------------------------------------ discrete time


def test_a_filter_gain_beyond_eulers_edge_is_refused(exp, spsdc):
    """Issue 13: A = (1000, 1000) at 2.5 ms was accepted with only the ε warning."""
    bad = dataclasses.replace(spsdc, A=(1000.0, 1000.0))
    with pytest.raises(TuningError) as ei:
        check(exp.robot, bad, period_s=T_S, q_d=exp.q_d)
    msg = str(ei.value)
    assert "joint 1" in msg and "T_s A_1 sigma'_D1 = 2.5 >= 2" in msg and "800" in msg


def euler_check(robot, gains, period_s, q_d):
    """The controller's own conditions alone (torque bound, Euler edges), without the
    sampled-data regulation condition that :func:`hil.tuning.check` adds: near the Euler
    edge that one refuses these gains (the loop through the arm does not settle there)."""
    from hil.plugins import controllers

    return controllers.get(gains.kind).check(robot, gains, period_s, q_d)


def test_a_filter_gain_near_the_edge_warns(exp, spsdc):
    near = dataclasses.replace(spsdc, A=(700.0, 60.0))
    rep = euler_check(exp.robot, near, T_S, exp.q_d)
    assert any("q_c filter" in w and "joint 1" in w and "1.75" in w for w in rep.warnings)
    with pytest.raises(TuningError, match="regulation"):
        check(exp.robot, near, period_s=T_S, q_d=exp.q_d)
    rep = check(exp.robot, spsdc, period_s=T_S, q_d=exp.q_d)
    assert not any("q_c filter" in w for w in rep.warnings)


@pytest.mark.parametrize(
    ("ts_a", "converges"), [(1.9, True), (1.2, True), (2.1, False), (2.5, False)]
)
def test_the_filter_edge_is_where_the_controllers_own_filter_stops_converging(
    exp, spsdc, ts_a, converges
):
    """With q frozen, ϑ_{k+1} = ϑ_k − T_s (A/K_D) σ_D(K_D ϑ_k): the controller's own step."""
    A = ts_a / T_S
    gains = dataclasses.replace(spsdc, A=(A, A))
    if converges:
        euler_check(exp.robot, gains, T_S, exp.q_d)
    else:
        with pytest.raises(TuningError):
            euler_check(exp.robot, gains, T_S, exp.q_d)
    c = make_controller(make_model(exp.robot), gains, T_S, exp.q_d)
    q = [exp.q_d[0] + 0.01, exp.q_d[1] - 0.02]
    c.reset(q_c0=[0.3, -0.4])
    for _ in range(400):
        c.step(q)
    v = np.abs(c.vartheta)
    assert (v.max() < 1e-9) if converges else (v.min() > 1e-3)


def _equilibrium(q_d, phi, B_G_theta, gains, model):
    """The arm at rest for a given φ_c (time-scale separation): u(q) = g(q) with ϑ = 0.

    By hand from eq. (4), (7b), (15): −sat(K_P q̄) + G(q)(θ̂(φ, q) − θ) = 0, Newton in q.
    """
    K_P, M_P, G_m = np.array(gains.K_P), np.array(gains.M_P), np.array(gains.Gamma)
    M_a, L = np.array(gains.M_a), gains.L_a_fraction * np.array(gains.M_a)
    qs = np.array(model.q_star)

    def lintanh(x):
        t = M_a - L
        return np.where(np.abs(x) <= L, x, np.sign(x) * (L + t * np.tanh((np.abs(x) - L) / t)))

    def F(q):
        ups = np.array([math.cos(qs[0]) - math.cos(q[0]), math.cos(qs.sum()) - math.cos(q.sum())])
        th = lintanh(phi - G_m * ups)
        return -np.clip(K_P * (q - q_d), -M_P, M_P) + G_arm(q) @ (th - B_G_theta)

    q = np.array(q_d, dtype=float)
    for _ in range(30):
        J = np.column_stack([(F(q + h) - F(q - h)) / 2e-7 for h in np.eye(2) * 1e-7])
        q = q - np.linalg.solve(J, F(q))
    return q


@pytest.mark.parametrize(("ts_lambda", "diverges"), [(2.2, True), (1.8, False)])
def test_the_adaptation_edge_matches_the_quasi_static_loop_of_the_real_controller(
    exp, spsdc, ts_lambda, diverges
):
    """The adaptation loop's derivation (hil/discrete.py), checked on its own assumptions.

    With the arm at rest for the current θ̂, φ_c is iterated by the controller's own step;
    the deviation from the equilibrium φ* grows by |1 − T_s λ_max| per sample when the
    check's T_s λ_max exceeds 2, and dies out below.
    """
    from hil.discrete import adaptation_rate

    model = make_model(exp.robot)
    lam1 = adaptation_rate(model, spsdc, exp.q_d)
    gains = dataclasses.replace(spsdc, epsilon=spsdc.epsilon * ts_lambda / (T_S * lam1))
    assert T_S * adaptation_rate(model, gains, exp.q_d) == pytest.approx(ts_lambda)
    theta = np.array(exp.robot.theta)
    q_d = np.array(exp.q_d)
    ups_d = np.array(model.potential(q_d))
    phi_star = theta + np.array(gains.Gamma) * ups_d  # θ̂ = θ inside σ_a's linear zone
    c = make_controller(model, gains, T_S, exp.q_d)
    phi = phi_star + np.array([1e-5, -0.5e-5])  # small: the derivation is a linearisation
    dev = [np.linalg.norm(phi - phi_star)]
    for _ in range(40):
        q = _equilibrium(q_d, phi, theta, gains, model)
        # ϑ = 0: the filter at rest
        c.reset(q_c0=list(-np.array(gains.B) * (q - q_d)), phi_c0=list(phi))
        c.step(list(q))
        phi = np.array(c.next_state()["phi_c"])
        dev.append(np.linalg.norm(phi - phi_star))
    if diverges:  # the fast mode dominates: φ̃ grows by T_s λ_max − 1 per sample
        assert dev[-1] > 100 * dev[0]
        assert dev[-1] / dev[-2] == pytest.approx(ts_lambda - 1.0, rel=1e-3)
    else:
        assert dev[-1] < 1e-2 * dev[0]


def test_the_any_target_adaptation_bound_bounds_every_target(exp, spsdc):
    from hil.discrete import adaptation_rate

    model = make_model(exp.robot)
    bound = adaptation_rate(model, spsdc, None)
    rng = np.random.default_rng(7)
    rates = [adaptation_rate(model, spsdc, rng.uniform(-math.pi, math.pi, 2)) for _ in range(300)]
    assert max(rates) <= bound
    assert max(rates) > 0.5 * bound  # and it is not vacuous


def test_an_adaptation_gain_beyond_the_edge_is_refused(exp, spsdc):
    from hil.discrete import adaptation_rate

    lam = adaptation_rate(make_model(exp.robot), spsdc, exp.q_d)
    bad = dataclasses.replace(spsdc, epsilon=spsdc.epsilon * 2.05 / (T_S * lam))
    with pytest.raises(TuningError, match=r"adaptation.*T_s lambda_max = 2\.05 >= 2"):
        check(exp.robot, bad, period_s=T_S, q_d=exp.q_d)


# ------------------------------------------------------------------ Corollary 1


@pytest.mark.parametrize(
    ("q_d_deg", "singular"),
    [((45.0, 45.0), False), ((0.0, 90.0), True), ((30.0, 150.0), True), ((180.0, 20.0), True),
     ((30.0, -10.0), False)],
)  # fmt: skip
def test_corollary_1_warns_where_footnote_9_says(exp, spsdc, q_d_deg, singular):
    # Footnote 9: G(q_d)ᵀG(q_d) is nonsingular iff q_d1 ≠ mπ and q_d1 + q_d2 ≠ mπ.
    q_d = tuple(math.radians(v) for v in q_d_deg)
    rep = check(exp.robot, spsdc, period_s=T_S, q_d=q_d)
    warned = any("Corollary 1" in w for w in rep.warnings)
    assert warned == singular


def test_at_a_singular_q_d_the_estimate_does_not_converge_but_the_position_does(exp):
    from hil.experiment import run_experiment

    q_d = (0.0, math.pi / 2)  # G(q_d) = [[0, 1], [0, 1]]: θ1 is not identifiable there
    rep = check(exp.robot, exp.controllers["spsdc-ga"], period_s=T_S, q_d=q_d)
    assert any("Corollary 1" in w for w in rep.warnings)
    tr = run_experiment(dataclasses.replace(exp, q_d=q_d), "spsdc-ga", duration_s=20.0)
    assert np.abs(np.degrees(tr.q_err[-1])).max() < 0.05
    assert abs(tr.theta_hat[-1][0] - exp.robot.theta[0]) > 10.0


# ------------------------------------------------------------------ what `hil check` prints


def test_hil_check_prints_the_certificate(root, exp, spsdc):
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "check", str(root / "config/experiment_paper.toml")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout
    # Per joint: B^Ma_g (Σ_j sup|G_ij| M_aj), the guaranteed bound, T_i, the margin.
    B = np.array([[1.0, 1.0], [0.0, 1.0]]) @ np.array(spsdc.M_a)
    bound = np.array(spsdc.M_P) + np.array(spsdc.M_D) + B
    T = np.array(exp.robot.torque_bounds)
    for i, name in enumerate(exp.robot.joints):
        row = next(line for line in out.splitlines() if f"joint {i + 1} ({name})" in line)
        nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", row.split(":", 1)[1])[:4]]
        assert nums == pytest.approx([B[i], bound[i], T[i], T[i] - bound[i]], abs=0.01)
        assert f"T_s A_{i + 1} sigma'_D{i + 1} = {T_S * spsdc.A[i]:.3g}" in out
    assert "adaptation loop" in out and "T_s lambda_max" in out
    assert "eps_M = 3.29e-05" in out
    assert "cond(G(q_d)^T G(q_d)) = 10.4" in out
    assert not any(w.strip().startswith("warning: Corollary 1") for w in out.splitlines())
