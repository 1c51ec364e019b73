"""Bad command lines as a user types them (the real ``hil`` in a subprocess): one line on
stderr naming the problem, the documented exit code, no traceback, no hang; and a signal
ends a run cleanly with exit 130."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from can_helpers import ROOT
from test_cli_run import hil, write_config

from hil.telemetry.mcap_io import read_log


def one_line(r: subprocess.CompletedProcess[str], code: int, expected: str) -> str:
    assert r.returncode == code, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], r.stderr
    return lines[0]


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """A real run's log, for the replay cases."""
    out = tmp_path_factory.mktemp("log") / "run.mcap"
    r = hil("demo", "--lockstep", "--duration", "0.5", "--out", str(out), "--no-telemetry",
            "--quiet")  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return out


CASES = {
    "demo-duration-inf": (["demo", "--duration", "inf"], "argument --duration: expected a finite"),
    "demo-duration-1e308": (["demo", "--duration", "1e308"], "argument --duration: must be in [0,"),
    "run-duration-nan": (["run", "--config", "config/demo.toml", "--duration", "nan"],
                         "argument --duration: expected a finite"),
    "paper-duration-nan": (["paper", "--duration", "nan"], "argument --duration: expected a"),
    "paper-duration-inf": (["paper", "--duration", "inf"], "argument --duration: expected a"),
    "paper-duration-zero": (["paper", "--duration", "0"], "argument --duration: must be in (0,"),
    "monitor-timeout-nan": (["monitor", "--timeout", "nan", "--once"],
                            "argument --timeout: expected a finite"),
    "monitor-timeout-zero": (["monitor", "--timeout", "0", "--once"],
                             "argument --timeout: must be in (0,"),
    "inject-negative-time": (["demo", "--inject", "node_dies=-1s"],
                             "--inject node_dies=-1s: a trigger time must be in (0,"),
    "inject-zero-time": (["demo", "--inject", "node_dies=0s"], "a trigger time must be in (0,"),
    "inject-huge-time": (["demo", "--inject", "node_dies=1e308s"], "a trigger time must be in (0,"),
    "unknown-option": (["demo", "--durration", "1"], "unrecognized arguments: --durration"),
}  # fmt: skip


@pytest.mark.parametrize(("argv", "expected"), list(CASES.values()), ids=list(CASES))
def test_a_bad_argument_is_one_line_and_exit_2(argv, expected):
    one_line(hil(*argv, timeout=30), 2, expected)


REPLAY = {
    "plot-txt": (["--plot", "{tmp}/x.txt"], "argument --plot: '{tmp}/x.txt': the format"),
    "rig-wildcard": (["--publish", "--rig", "a/b*"], "argument --rig: rig must be one Zenoh key"),
    "rig-dollar": (["--publish", "--rig", "$x"], "argument --rig: rig must be one Zenoh key"),
    "start-after-end": (["--publish", "--start", "5", "--end", "1"],
                        "--start 5 is after --end 1: nothing to publish"),
    "start-nan": (["--publish", "--start", "nan"], "argument --start: expected a finite"),
    "rate-zero": (["--publish", "--rate", "0"], "argument --rate: must be positive"),
}  # fmt: skip


@pytest.mark.parametrize(("args", "expected"), list(REPLAY.values()), ids=list(REPLAY))
def test_bad_replay_arguments_are_one_line_and_exit_2(log, tmp_path, args, expected):
    argv = [a.format(tmp=tmp_path) for a in args]
    one_line(hil("replay", str(log), *argv), 2, expected.format(tmp=tmp_path))
    assert not (tmp_path / "x.txt").exists()


def test_a_plot_with_a_known_extension_is_written(log, tmp_path):
    r = hil("replay", str(log), "--plot", str(tmp_path / "run.svg"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "run.svg").read_text().lstrip().startswith("<?xml")


@pytest.mark.parametrize("kind", ["arrays", "inline-tables"])
def test_toml_nested_3000_deep_is_one_line(tmp_path, kind):
    deep = tmp_path / "deep.toml"
    if kind == "arrays":
        deep.write_text("a = " + "[" * 3000 + "]" * 3000 + "\n")
    else:
        deep.write_text("[run]\nx = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n")
    for argv in (["check", str(deep)], ["demo", "--config", str(deep)]):
        one_line(hil(*argv), 2, f"{deep}: malformed TOML: arrays or tables nested too deep")


def test_a_duration_beyond_a_year_in_the_config_is_refused(tmp_path):
    cfg = write_config(tmp_path, {"duration_s = 10.0": "duration_s = 1e308"})
    one_line(hil("demo", "--config", str(cfg), "--no-log"), 2, "run: duration_s must be in [0,")


def test_reset_against_absent_drives_names_them(tmp_path):
    cfg = write_config(
        tmp_path,
        {
            'channel = "hil-demo"': 'channel = "nobody-here"',
            "[run]": "[run]\nstartup_timeout_s = 0.3",
        },
    )
    line = one_line(hil("reset", "--config", str(cfg)), 5, "no heartbeat within 0.3 s from")
    assert "joint 1 (node 1), joint 2 (node 2)" in line
    assert "did not clear their faults" not in line


# ---------------------------------------------------------------------- signals


def _start_demo(out: Path) -> tuple[subprocess.Popen[str], list[str], threading.Event]:
    """``hil demo`` in real time until stopped, in a process group of its own (with its
    telemetry process); its stdout lines collected by a thread, and an event set at its
    first status line (the loop is running)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "demo", "--duration", "0", "--out", str(out),
         "--no-telemetry"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip
    lines: list[str] = []
    running = threading.Event()

    def read() -> None:
        assert p.stdout is not None
        for line in p.stdout:
            lines.append(line)
            if line.startswith("t="):
                running.set()

    threading.Thread(target=read, daemon=True).start()
    return p, lines, running


@pytest.mark.parametrize(
    "sig,group",
    [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGTERM, True),
     (signal.SIGHUP, True)],
    ids=["SIGINT", "SIGTERM", "SIGTERM-group", "SIGHUP-group"],
)  # fmt: skip
def test_a_signal_ends_a_run_cleanly_with_exit_130(tmp_path, sig, group):
    """The run shuts down as designed (zero torque, drives disabled, log finalized) and says
    it was interrupted. To the whole process group (a service manager's stop, a terminal's
    hang-up) the telemetry process gets it too: it once finalized the file at once, its
    last cycles and the stop event left out of a log that looked complete. A shared 2-core
    machine may latch a timing fault first (exit 4, see test_cli_run.py): then the run is
    tried again, twice at most."""
    for attempt in range(3):
        out = tmp_path / f"run{attempt}.mcap"
        p, lines, running = _start_demo(out)
        try:
            assert running.wait(60), "".join(lines) + (p.stderr.read() if p.stderr else "")
            time.sleep(0.5)
            if group:
                os.killpg(p.pid, sig)
            else:
                p.send_signal(sig)
            rc = p.wait(60)
        finally:
            if p.poll() is None:
                p.kill()
        stdout, stderr = "".join(lines), p.stderr.read() if p.stderr else ""
        if rc == 4 and re.search(r"FAULT latched \((FEEDBACK_LOST|DRIVE_TIMEOUT)", stdout):
            continue
        break
    assert rc == 130, stdout + stderr
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines() == [f"hil demo: interrupted ({sig.name})"], stderr
    m = re.search(rf"^interrupted by {sig.name} after (\d+) cycles: torque zeroed, drives "
                  "disabled, log closed$", stdout, re.M)  # fmt: skip
    assert m, stdout
    cycles = int(m.group(1))
    assert re.search(rf"^cycles {cycles} ", stdout, re.M), stdout
    rec = read_log(out)
    assert rec.complete  # footer written: the recorder was stopped, not killed
    dropped = re.search(r"^dropped records (\d+)$", stdout, re.M)
    rows = rec.messages("/joint_state")
    assert len(rows) == cycles - (int(dropped.group(1)) if dropped else 0)
    stop = [e for e in rec.messages("/events") if e["code"] == "stop"]
    assert stop and stop[-1]["text"] == f"stopped after {cycles} cycles; drives disabled"


def test_a_closed_standard_output_stops_a_run_as_ctrl_c_does(tmp_path):
    """``hil demo | head``: the status line's write fails; the run stops cleanly (the log
    finalized with its stop event) and says so in one line, exit 141, no traceback."""
    out = tmp_path / "run.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "demo", "--duration", "0", "--out", str(out),
         "--no-telemetry"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    try:
        assert p.stdout is not None and p.stderr is not None
        while not p.stdout.readline().startswith("t="):  # the loop is running
            assert p.poll() is None, p.stderr.read()
        p.stdout.close()  # as `head` does when it has its lines
        rc = p.wait(60)
    finally:
        if p.poll() is None:
            p.kill()
    stderr = p.stderr.read()
    assert rc == 141, stderr
    assert stderr.strip().splitlines()[-1] == "hil demo: standard output closed; stopped", stderr
    assert "Traceback" not in stderr
    rec = read_log(out)
    assert rec.complete
    stop = [e for e in rec.messages("/events") if e["code"] == "stop"]
    assert stop and stop[-1]["text"].endswith("cycles; drives disabled")
