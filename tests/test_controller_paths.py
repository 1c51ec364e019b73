"""SP-SDc-ga's vectorized step (numpy products on the array regressor, from
``VECTOR_MIN_N`` joints on) against its plain-loop step, on random states; the paper's
2-DOF arm stays on the loops."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio", reason="robots from a URDF need pin (pip install pin)")

import hil
from hil.controllers import make_controller
from hil.controllers.spsdc_ga import VECTOR_MIN_N
from hil.loaders import load_robot
from hil.model import make_model
from hil.tune import propose

ROOT = Path(__file__).resolve().parents[1]


def _chain7(tmp: Path) -> Path:
    """bench/bench_models.py's 7-DOF chain (the bench and this test time/compare one arm)."""
    spec = importlib.util.spec_from_file_location("bench_models", ROOT / "bench/bench_models.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path: Path = mod.chain7(tmp)
    return path


def _close(a, b, what):
    """Equal to 1e-12 relative to the vector's scale (the products' sums differ in order)."""
    scale = max(1.0, *map(abs, a))
    assert np.allclose(a, b, rtol=0, atol=1e-12 * scale), (what, a, b)


@pytest.mark.parametrize("robot_file", ["arm2dof_urdf", "arm3dof", "ur5e", "chain7"])
def test_vectorized_step_equals_the_loops_on_random_states(robot_file, tmp_path):
    path = (
        _chain7(tmp_path) if robot_file == "chain7" else ROOT / f"config/robots/{robot_file}.toml"
    )
    robot = load_robot(path)
    model = make_model(robot)
    n, p = robot.n, robot.p
    rng = np.random.default_rng(n)
    q0 = [0.1 * (i + 1) for i in range(n)]
    gains = propose(robot, 0.0025, q0).gains
    loops, vec = (make_controller(model, gains, 0.0025, q0) for _ in range(2))
    loops.vectorized, vec.vectorized = False, True
    assert type(loops).__name__ == "SpsdcGa"
    # Large auxiliary states too: the saturations' tails and bounds, not only their linear parts.
    q_c0 = rng.uniform(-2, 2, n).tolist()
    phi0 = (rng.uniform(-3, 3, p) * np.array(robot.theta_max or robot.theta)).tolist()
    q_d = rng.uniform(-1, 1, n).tolist()
    for c in (loops, vec):
        c.reset(q_c0, phi0)
        c.set_target(q_d)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, n).tolist()
        _close(loops.step(q), vec.step(q), "u")
        for name in ("theta_hat", "phi_c", "q_c", "vartheta", "q_err"):
            _close(getattr(loops, name), getattr(vec, name), name)
        for name, value in loops.next_state().items():
            _close(value, vec.next_state()[name], name + " next")
    assert vec.steps == loops.steps == 50


def test_the_paper_arm_steps_on_the_plain_loops():
    cfg = hil.load(ROOT / "config/demo.toml")
    model = make_model(cfg.robot)
    ctrl = make_controller(model, cfg.gains, cfg.run.period_s, cfg.q_d)
    assert model.n < VECTOR_MIN_N and not ctrl.vectorized


def test_the_default_array_regressor_is_the_list_one():
    """A model with only ``regressor_into`` (the paper's hand-coded arm) gets the array one."""
    model = make_model(hil.load(ROOT / "config/demo.toml").robot)
    rng = np.random.default_rng(7)
    for q in rng.uniform(-math.pi, math.pi, (20, model.n)).tolist():
        G = model.regressor_array(q)
        assert G.shape == (model.n, model.p)
        assert G.tolist() == model.regressor(q)
