"""Bad input from people, for every ``hil`` command: one line, non-zero, no traceback, no frame.

What tests/test_cli_run.py (``hil run`` with a handful of bad configs), tests/test_config.py
(fuzzing the robot, controller and experiment files) and tests/test_wire.py (fuzzing the
frame decoder) already cover is not repeated; this adds wrong units, missing permissions
(also for root: the child runs without CAP_DAC_OVERRIDE), the same bad config given to
every command that reads one while a tap listens on its bus, and fuzzing of run configs.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest
from can_helpers import ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.cli import main
from hil.config import tomllib
from hil.errors import ConfigError
from hil.runconfig import load_run_config

_CH = itertools.count()


def write_config(
    tmp_path: Path, replace: dict[str, str], name: str = "rig.toml"
) -> tuple[Path, str]:
    """demo.toml with ``replace`` applied, on a channel of its own; (path, channel)."""
    channel = f"bad-input-{os.getpid()}-{next(_CH)}"
    text = (ROOT / "config/demo.toml").read_text()
    for a, b in {'channel = "hil-demo"': f'channel = "{channel}"', **replace}.items():
        assert a in text, a
        text = text.replace(a, b, 1)
    for ref in ("robot_arm2dof.toml", "spsdc_ga.toml"):
        text = text.replace(f'"{ref}"', json.dumps((ROOT / "config" / ref).as_posix()))
    p = tmp_path / name
    p.write_text(text)
    return p, channel


@contextlib.contextmanager
def taps(channel: str):
    """Listen on the channel with both interfaces a run may use; yields the frames seen."""
    buses = [can.Bus(interface=i, channel=channel) for i in ("virtual", "hil_inproc")]
    frames: list[can.Message] = []
    try:
        yield frames
    finally:
        for b in buses:
            while (m := b.recv(timeout=0.02)) is not None:
                frames.append(m)
            b.shutdown()


def one_line_error(capsys, code: int, expected_code: int, expected: str) -> str:
    cap = capsys.readouterr()
    assert code == expected_code, cap.out + cap.err
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert "Traceback" not in cap.err and expected in lines[0], lines[0]
    assert "loop started" not in cap.out
    return lines[0]


SOFT_LIMITS = "soft_limits_deg = [[-170.0, 170.0], [-160.0, 160.0]]"
WRONG_UNITS = {
    "negative-period": ({"period_s = 0.0025": "period_s = -0.0025"}, "period_s must be in"),
    "period-in-ms": ({"period_s = 0.0025": "period_s = 2.5"}, "period_s must be in"),
    "negative-speed": (
        {"max_speed_deg_s = 1000.0": "max_speed_deg_s = -1000.0"},
        "max_speed_deg_s must be positive",
    ),
    "negative-reaction": (
        {"reaction_time_s = 0.1": "reaction_time_s = -0.1"},
        "reaction_time_s must be in [0, 10] s",
    ),
    "endless-reaction": (  # the drives would stay enabled, uncontrolled, for ever
        {"reaction_time_s = 0.1": "reaction_time_s = 1e300"},
        "reaction_time_s must be in [0, 10] s",
    ),
    "negative-damping": (  # "braking" that pushes the arm on
        {
            'fault_reaction = "zero"': 'fault_reaction = "damping"\ndamping = [-1.0, 1.0]\n'
            "damping_torque_max = [10.0, 1.0]"
        },
        "safety.damping must be >= 0",
    ),
    "counts-beyond-int32": (  # the position field would wrap: once enabled, then stale
        {"counts_per_rev = 1048576": "counts_per_rev = 99999999999999999999999"},
        "protocol.counts_per_rev = 99999999999999999999999: joint 1 at its soft limit -170 deg",
    ),
    "one-count-beyond-the-jump-limit": (  # 90 deg a count, 2.5 deg a cycle: settled, latched
        {"counts_per_rev = 1048576": "counts_per_rev = 4"},
        "protocol.counts_per_rev = 4: one count is 90 deg of joint 1, not under the jump limit "
        "of 2.5 deg a cycle",
    ),
    "soft-limits-in-rad": (
        {SOFT_LIMITS: "soft_limits_deg = [[-2.9, 2.9], [-2.8, 2.8]]"},
        "run.q_d_deg[0] = 45 deg is outside the soft limits",
    ),
    "negative-tau-max": ({"tau_max = [150.0, 15.0]": "tau_max = [-150.0, 15.0]"}, "tau_max"),
    "fault-rate-in-percent": ({"[sim]": "[faults]\ndrop_rate = 5.0\n\n[sim]"}, "drop_rate"),
    "string-for-number": ({"period_s = 0.0025": 'period_s = "2.5 ms"'}, "expected a number"),
    "command-id-on-canopen-nmt": (
        {"node_ids = [1, 2]": "node_ids = [1, 2]\ncommand_id = 0x000"},
        "protocol: command_id 0x000 puts DRIVE_COMMAND on 0x000, which is CANopen NMT",
    ),
}
COMMANDS = {
    "demo": ["--no-log", "--no-telemetry"],
    "run": ["--no-log", "--no-telemetry"],
    "sim": [],
    "reset": [],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize(("replace", "expected"), list(WRONG_UNITS.values()), ids=list(WRONG_UNITS))
def test_every_command_refuses_wrong_units_in_one_line_and_sends_nothing(
    tmp_path, capsys, command, replace, expected
):
    cfg, channel = write_config(tmp_path, replace)
    with taps(channel) as frames:
        code = main([command, "--config", str(cfg), *COMMANDS[command]])
    line = one_line_error(capsys, code, 2, expected)
    assert str(cfg) in line
    assert frames == []


@pytest.mark.parametrize("command", ["demo", "run"])
@pytest.mark.parametrize("duration", ["-1", "-0.5"])
def test_negative_duration_is_refused(tmp_path, capsys, command, duration):
    cfg, channel = write_config(tmp_path, {})
    with taps(channel) as frames:
        code = main([command, "--config", str(cfg), "--duration", duration, "--no-log"])
    one_line_error(capsys, code, 2, "argument --duration: must be in [0, ")
    assert frames == []


def test_fault_injection_is_refused_against_drives(tmp_path, capsys):
    """A config with [faults] must never inject into a real rig by way of ``hil run``."""
    cfg, channel = write_config(tmp_path, {"[sim]": "[faults]\nnode_dies_at_cycle = 10\n\n[sim]"})
    with taps(channel) as frames:
        code = main(["run", "--config", str(cfg), "--no-log", "--no-telemetry"])
    one_line_error(capsys, code, 2, "fault injection is for the simulated rig only")
    assert frames == []


@pytest.mark.parametrize(
    ("replace", "expected"),
    [
        ({}, None),
        ({"[sim]": "[realtime]\npriority = 120\n\n[sim]"}, "realtime.priority"),
        ({"[sim]": "[realtime]\ncpu_dma_latency_us = -1\n\n[sim]"}, "cpu_dma_latency_us"),
        ({"stale_limit = 5": "stale_limit = 0"}, "safety.stale_limit"),
    ],
)
def test_check_validates_a_run_config_whole(tmp_path, capsys, replace, expected):
    cfg, _ = write_config(tmp_path, replace)
    code = main(["check", str(cfg)])
    if expected is None:
        assert code == 0
        assert capsys.readouterr().out.strip().endswith(f"{cfg}: ok")
    else:
        one_line_error(capsys, code, 2, expected)


BAD_TOML = "[run\nrobot = 1\n"
OTHER_COMMANDS = {
    "check": (["check", "{bad}"], 2, "malformed TOML"),
    "paper": (["paper", "--config", "{bad}", "--out", "{tmp}/paper"], 2, "malformed TOML"),
    "bench": (["bench", "--config", "{bad}", "--duration", "0.1", "--no-cyclictest"], 2,
              "malformed TOML"),
    "replay": (["replay", "{bad}"], 6, "not an MCAP file"),
    "replay-missing": (["replay", "{tmp}/none.mcap"], 6, "no such log file"),
    "monitor": (["monitor", "--connect", "localhost", "--once"], 2, "is not an endpoint"),
    "monitor-rig": (["monitor", "--rig", "a/b", "--once"], 2, "one Zenoh key segment"),
    "demo-inject": (["demo", "--inject", "drop_rate=150%", "--no-log"], 2, "drop_rate"),
    "paper-duration": (["paper", "--duration", "-1", "--out", "{tmp}/p"], 2, "--duration"),
    "demo-out-folder": (["demo", "--out", "{tmp}", "--lockstep"], 2, "ending in .mcap"),
    "check-robot-for-a-run": (["check", "demo.toml", "--robot", "spsdc_ga.toml"], 2,
                              "--robot goes with a controller file"),
    "check-controller-for-a-controller": (["check", "spsdc_ga.toml", "--controller", "sk97.toml"],
                                          2, "--controller goes with a robot file"),
    "demo-out-not-mcap": (["demo", "--out", "{tmp}/run.txt", "--lockstep"], 2, "ending in .mcap"),
}  # fmt: skip
BENCH_UNITS = {
    "bench-negative-duration": ["bench", "--duration", "-1", "--no-cyclictest"],
    "bench-zero-rate": ["bench", "--rate", "0", "--duration", "0.1", "--no-cyclictest"],
    "bench-nan-host-s": ["bench", "--host-s", "nan", "--duration", "0.1", "--no-cyclictest"],
}


@pytest.mark.parametrize(("argv", "code", "expected"), list(OTHER_COMMANDS.values()),
                         ids=list(OTHER_COMMANDS))  # fmt: skip
def test_every_other_command_refuses_bad_input_in_one_line(tmp_path, capsys, argv, code, expected):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_TOML)
    args = [a.format(bad=bad, tmp=tmp_path) for a in argv]
    one_line_error(capsys, main(args), code, expected)


@pytest.mark.parametrize("argv", list(BENCH_UNITS.values()), ids=list(BENCH_UNITS))
def test_bench_refuses_wrong_units_in_one_line(capsys, argv, monkeypatch):
    monkeypatch.chdir(ROOT)
    one_line_error(capsys, main(argv), 2, "must be")


# ---------------------------------------------------------------------- permissions


def _without_dac_override() -> None:
    """In the child: drop CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH (root then obeys modes)."""
    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (1, 2):  # linux/capability.h
        if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
            os._exit(97)


def hil_unprivileged(*args: str) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        preexec_fn=_without_dac_override if os.geteuid() == 0 else None,
    )
    if r.returncode == 97:
        pytest.skip("cannot drop CAP_DAC_OVERRIDE here (no CAP_SETPCAP): root reads anything")
    return r


@pytest.fixture
def locked(tmp_path):
    """Undo the chmods so pytest can clean up."""
    paths: list[Path] = []
    yield paths
    for p in paths:
        with contextlib.suppress(OSError):
            p.chmod(0o755)


@pytest.mark.parametrize("what", ["config", "robot", "log-dir"])
def test_missing_permission_is_one_line(tmp_path, locked, what):
    replace: dict[str, str] = {}
    if what == "robot":
        robot = tmp_path / "robot.toml"
        robot.write_text((ROOT / "config/robot_arm2dof.toml").read_text())
        robot.chmod(0)
        locked.append(robot)
        replace['"robot_arm2dof.toml"'] = json.dumps(robot.as_posix())
    if what == "log-dir":
        logs = tmp_path / "logs"
        logs.mkdir()
        logs.chmod(0o555)
        locked.append(logs)
        replace['dir = "logs"'] = f"dir = {json.dumps(logs.as_posix())}"
    cfg, _ = write_config(tmp_path, replace)
    if what == "config":
        cfg.chmod(0)
        locked.append(cfg)
    r = hil_unprivileged("demo", "--config", str(cfg), "--lockstep", "--duration", "0.2",
                         "--no-telemetry")  # fmt: skip
    expected, code = {
        "config": (f"{cfg}: permission denied reading the config file", 2),
        "robot": ("robot.toml: permission denied reading the config file", 2),
        "log-dir": ("cannot create the log file: Permission denied", 6),
    }[what]
    assert r.returncode == code, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], r.stderr
    assert "Traceback" not in r.stderr and "loop started" not in r.stdout


# ---------------------------------------------------------------------- fuzzing


def _toml(data: dict[str, dict[str, Any]]) -> str:
    def val(v: Any) -> str:
        if isinstance(v, float) and not math.isfinite(v):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return json.dumps(v)

    out = []
    for table, body in data.items():
        out.append(f"[{table}]")
        out += [f"{k} = {val(v)}" for k, v in body.items()]
    return "\n".join(out) + "\n"


_BASE = tomllib.loads((ROOT / "config/demo.toml").read_text())
_KEYS = {t: sorted(v) for t, v in _BASE.items() if isinstance(v, dict)}
_KEYS["faults"] = ["drop_rate", "drop_at_cycle", "drop_count", "side", "frames", "delay_s",
                   "babble_at_cycle", "node_dies_at_cycle", "poison"]  # fmt: skip
scalar = st.one_of(
    st.floats(allow_nan=True), st.integers(-(1 << 40), 1 << 40), st.booleans(),
    st.text(max_size=8), st.just("state"), st.just("host"),
)  # fmt: skip
value = st.one_of(scalar, st.lists(scalar, max_size=3), st.lists(st.lists(scalar, max_size=3),
                  max_size=3))  # fmt: skip


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(table=st.sampled_from(sorted(_KEYS)), data=st.data())
def test_run_config_fuzz_raises_only_one_line_config_errors(tmp_path, table, data):
    keys = st.sampled_from([*_KEYS[table], "bogus_key"])
    changes = data.draw(st.dictionaries(keys, value, min_size=1, max_size=3))
    doc = json.loads(json.dumps(_BASE))  # a deep copy
    doc.setdefault(table, {}).update(changes)
    doc["run"]["robot"] = (ROOT / "config/robot_arm2dof.toml").as_posix()
    doc["run"]["controller"] = (ROOT / "config/spsdc_ga.toml").as_posix()
    p = tmp_path / "fuzz.toml"
    p.write_text(_toml(doc))
    try:
        load_run_config(p)
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(p) in str(exc)
