"""`hil demo`, `hil run`, `hil sim` as a user runs them: results and one-line errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from can_helpers import ROOT


def hil(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def write_config(tmp_path: Path, replace: dict[str, str], base: str = "demo.toml") -> Path:
    text = (ROOT / "config" / base).read_text()
    for a, b in replace.items():
        assert a in text, a
        text = text.replace(a, b)
    text = text.replace(
        '"robot_arm2dof.toml"', f'"{(ROOT / "config/robot_arm2dof.toml").as_posix()}"'
    )
    text = text.replace('"spsdc_ga.toml"', f'"{(ROOT / "config/spsdc_ga.toml").as_posix()}"')
    text = text.replace('"cia402_drive.eds"', f'"{(ROOT / "config/cia402_drive.eds").as_posix()}"')
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_demo_lockstep_records_a_log(tmp_path):
    out = tmp_path / "run.mcap"
    r = hil("demo", "--lockstep", "--duration", "2", "--out", str(out), "--no-telemetry")
    assert r.returncode == 0, r.stderr
    assert "cycles 800" in r.stdout and "missed deadlines 0" in r.stdout
    assert out.exists() and out.read_bytes()[:5] == b"\x89MCAP"


def test_demo_real_time_runs_and_reports(tmp_path):
    """Timing is not judged here (shared 2-core machine): on a starved machine the designed
    outcome is a latched timing fault (feedback loss, or the drive's own watchdog) and exit
    code 4, never a crash."""
    r = hil("demo", "--duration", "1.5", "--no-log", "--no-telemetry", timeout=60)
    assert "Traceback" not in r.stderr
    assert "cycles" in r.stdout and "missed deadlines" in r.stdout
    if r.returncode != 0:
        assert r.returncode == 4, r.stdout + r.stderr
        assert "FEEDBACK_LOST" in r.stdout or "DRIVE_TIMEOUT" in r.stdout, r.stdout


@pytest.mark.parametrize(
    ("replace", "expected", "code"),
    [
        (
            {'interface = "virtual"': 'interface = "nosuchbus"'},
            "unknown CAN interface 'nosuchbus'",
            3,
        ),
        (
            {"tau_max = [150.0, 15.0]": "tau_max = [151.0, 15.0]"},
            "safety.tau_max[0] = 151 N m exceeds the actuator bound T = 150 N m",
            2,
        ),
        (
            {"stale_limit = 5": "stale_limit = 5\nstale_lmit = 2"},
            "safety: unknown key 'stale_lmit'",
            2,
        ),
        ({"period_s = 0.0025": 'period_s = "fast"'}, "run.period_s: expected a number", 2),
        ({"[run]": "[run\n"}, "malformed TOML", 2),
        ({'dir = "logs"': 'dir = "/proc/nope"'}, "log", 6),
    ],
    ids=["interface", "tau_max", "unknown-key", "wrong-type", "malformed", "log-dir"],
)
def test_bad_input_is_one_line_and_nothing_starts(tmp_path, replace, expected, code):
    cfg = write_config(tmp_path, replace)
    r = hil("run", "--config", str(cfg), "--duration", "1", "--no-telemetry")
    assert r.returncode == code, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert expected in lines[0]
    assert "loop started" not in r.stdout


def test_socketcan_without_kernel_support_is_one_line():
    r = hil("sim", "--config", str(ROOT / "config/sim_vcan.toml"))
    if r.returncode == 0:
        pytest.skip("this machine has SocketCAN")  # pragma: no cover
    assert r.returncode == 3
    assert len(r.stderr.strip().splitlines()) == 1 and "vcan0" in r.stderr


def test_gains_breaking_5_are_refused_before_the_bus_opens(tmp_path):
    ctrl = tmp_path / "bad_gains.toml"
    ctrl.write_text(
        (ROOT / "config/spsdc_ga.toml")
        .read_text()
        .replace("M_D = [50.0, 6.0]", "M_D = [50.0, 12.0]")
    )
    cfg = write_config(tmp_path, {'interface = "virtual"': 'interface = "nosuchbus"'})
    cfg.write_text(
        cfg.read_text().replace(
            f'"{(ROOT / "config/spsdc_ga.toml").as_posix()}"', f'"{ctrl.as_posix()}"'
        )
    )
    r = hil("run", "--config", str(cfg), "--no-log", "--no-telemetry")
    assert r.returncode == 2
    assert "(5)" in r.stderr and "joint 2" in r.stderr and "CAN" not in r.stderr
