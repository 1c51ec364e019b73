"""``hil check`` tries the rig's move (:mod:`hil.trial`), and what it says is what the run does.

The regulation conditions judge the loop linearised at its target; they cannot see the
move there (the saturated transient, the adaptation's wind-up, the speed and reach on the
way). ``hil check`` of a run config runs the move on the nominal model at the rig's
period and delay and prints when it settles, how fast and how far it goes; a move that
does not settle within the run, or would trip ``[safety]``, is refused. Each promise is
held to the rig: the run through the CAN stack (``hil demo --lockstep``: the loop, the
drive profile, the simulated drives and arm) settles when the move says, and latches
exactly where check refuses: a speed limit or a soft limit just below what the move
reaches trips the run, one just above it does not.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"

#: The paper's move on the default protocol (demo.toml), computed independently of check:
#: the batched closed loop of hil/batch.py (tested equal to the scalar loop) gives the
#: same peak speed and reach, which is what the limits below bracket.
MOVE_RE = re.compile(r"move \(simulated.*\): settles within 1 deg at ([0-9.]+) s")
RUN_RE = re.compile(r"settled within 1 deg of q_d on every joint at t = ([0-9.]+) s")


def hil(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=300,
        cwd=ROOT,
    )  # fmt: skip


def config(tmp_path: Path, base: str, replace: dict[str, str]) -> Path:
    """``config/<base>``, its files referenced by absolute path, with ``replace`` applied."""
    text = (CONFIG / base).read_text()
    for a, b in replace.items():
        assert a in text, a
        text = text.replace(a, b, 1)
    for key in ("robot", "controller"):
        text = re.sub(
            rf'^{key} = "([^"]+)"',
            lambda m, k=key: f"{k} = {json.dumps((CONFIG / m.group(1)).as_posix())}",
            text,
            flags=re.M,
        )
    p = tmp_path / base
    p.write_text(text)
    return p


def paper_move() -> tuple[float, float]:
    """The demo's move in the batched closed loop: joint 2's peak speed (deg/s, a period's
    step over the period) and highest position (deg)."""
    import numpy as np

    from hil import batch
    from hil.controllers import make_controller
    from hil.model import make_model
    from hil.plugins import load_simulator
    from hil.runconfig import load_run_config

    cfg = load_run_config(CONFIG / "demo.toml")
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    arm = batch.ArmBatch.of([load_simulator().make_plant(cfg.robot)], cfg.robot.torque_bounds)
    z = np.zeros((2, 1))
    d = batch.Draws(np.asarray(cfg.q0)[:, None], z.copy(), z.copy(), np.zeros((2, 1)),
                    np.zeros(1, np.int64), np.zeros(1), np.array([False]))  # fmt: skip
    steps = round(3.0 / cfg.run.period_s)
    res = batch.closed_loop(batch.batch_controller(ctrl, 1), arm, d, steps, 1.0, record=True)
    q2 = np.degrees(res.q[:, 1, 0])
    return float(np.abs(np.diff(q2)).max() / cfg.run.period_s), float(q2.max())


@pytest.fixture(scope="module")
def move() -> tuple[float, float]:
    return paper_move()


@pytest.mark.parametrize(
    "base", ["demo.toml", "sim_mit.toml", "arm2dof_urdf.toml"], ids=["hil", "mit", "urdf"]
)
def test_the_run_settles_when_checks_move_says(base):
    """Default protocol, MIT's one period late, a URDF arm: check's settle time is the
    run's, to a few periods (the wire's encoder and torque steps)."""
    r = hil("check", str(CONFIG / base))
    assert r.returncode == 0, r.stdout + r.stderr
    (promised,) = MOVE_RE.findall(r.stdout)
    run = hil("demo", "--config", str(CONFIG / base), "--lockstep", "--no-telemetry", "--no-log")
    assert run.returncode == 0, run.stdout + run.stderr
    (settled,) = RUN_RE.findall(run.stdout)
    assert abs(float(promised) - float(settled)) <= 0.02, (promised, settled)


def check_then_run(cfg, refused: bool, trip: str, names: str) -> None:
    """``hil check`` of ``cfg`` and a 2 s lockstep run of it: refused, in one line naming
    ``names`` and the fault ``trip``, which the run then latches; or passed, and the run
    does not latch it."""
    r = hil("check", str(cfg))
    run = hil("demo", "--config", str(cfg), "--lockstep", "--no-telemetry", "--no-log",
              "--duration", "2")  # fmt: skip
    if refused:
        assert r.returncode != 0 and "Traceback" not in r.stderr, r.stdout + r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert names in line and trip in line, line
        assert trip in run.stdout, run.stdout  # the rig trips where check said
    else:
        assert r.returncode == 0, r.stdout + r.stderr
        assert run.returncode == 0 and trip not in run.stdout, run.stdout


@pytest.mark.parametrize(("factor", "refused"), [(0.95, True), (1.05, False)])
def test_a_speed_limit_below_the_moves_peak_is_refused_and_the_run_latches(
    tmp_path, move, factor, refused
):
    peak = move[0]
    limit = f"{factor * peak:.1f}"
    cfg = config(tmp_path, "demo.toml", {"max_speed_deg_s = 1000.0": f"max_speed_deg_s = {limit}"})
    check_then_run(cfg, refused, "POSITION_JUMP", f"safety.max_speed_deg_s = {float(limit):g}")


@pytest.mark.parametrize(("margin", "refused"), [(-0.5, True), (0.5, False)])
def test_a_soft_limit_inside_the_moves_reach_is_refused_and_the_run_latches(
    tmp_path, move, margin, refused
):
    hi = f"{move[1] + margin:.2f}"
    soft = "soft_limits_deg = [[-170.0, 170.0], [-160.0, 160.0]]"
    cfg = config(
        tmp_path, "demo.toml", {soft: f"soft_limits_deg = [[-170.0, 170.0], [-160.0, {hi}]]"}
    )
    check_then_run(cfg, refused, "SOFT_LIMIT", "joint 2 reaches")


def test_a_run_too_short_to_settle_is_refused_and_the_run_does_not_settle(tmp_path):
    cfg = config(tmp_path, "demo.toml", {"duration_s = 10.0": "duration_s = 1.0"})
    r = hil("check", str(cfg))
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stdout + r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "does not settle within 1 deg in the run's 1 s" in line, line
    run = hil("demo", "--config", str(cfg), "--lockstep", "--no-telemetry", "--no-log")
    assert "settled within 1 deg of q_d on every joint: never" in run.stdout, run.stdout


def test_the_move_runs_under_the_hosts_torque_clamp(tmp_path):
    """safety.tau_max below T: the host cuts u there, and so does the move (the commissioning
    advice of config/real_can0.toml, (60, 8) N m): slower on the way (joint 2's peak 320
    deg/s for 366), and the run settles when the clamped move says."""
    cfg = config(tmp_path, "demo.toml", {"tau_max = [150.0, 15.0]": "tau_max = [60.0, 8.0]"})
    r = hil("check", str(cfg))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "the host clamp may cut u" in r.stdout  # the certificate's premise is gone, said
    (promised,) = MOVE_RE.findall(r.stdout)
    run = hil("demo", "--config", str(cfg), "--lockstep", "--no-telemetry", "--no-log")
    (settled,) = RUN_RE.findall(run.stdout)
    assert abs(float(promised) - float(settled)) <= 0.02, (promised, settled)
    free = hil("check", str(CONFIG / "demo.toml")).stdout
    peak = [float(v) for v in re.findall(r"move .* peak speed ([0-9.]+) deg/s", r.stdout + free)]
    assert peak[0] < 0.95 * peak[1], peak


def test_an_experiments_comparison_controllers_are_reported_not_refused():
    """The paper's experiment compares SP-SDc-ga with SK97 and L00, which do not settle
    within 0.2 deg in its 10 s (the paper's own figures show them slower): check warns,
    it is not a rig."""
    r = hil("check", str(CONFIG / "experiment_paper.toml"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(MOVE_RE.findall(r.stdout)) == 1  # SP-SDc-ga's
    assert r.stdout.count("the move at T_s = 2.5 ms") == 2
    assert r.stdout.count("the simulated arm does not settle within 1 deg") == 2
