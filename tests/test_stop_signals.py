"""Every command stops promptly on SIGINT, SIGTERM and SIGHUP, with its summary, also when
a second signal comes while it stops: exit code, summary, no traceback, no leaked shared
memory. Each command runs as a user runs it, a process of its own; a signal is sent once a
line of its output shows it is where the signal is meant to land, never after a sleep.
The deadlines only bound a hang (a shared 2-core machine)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import pytest
from can_helpers import ROOT

HANG_S = 120.0


@dataclass
class Command:
    """A running ``hil`` command: its output lines as they come, and waits on them."""

    proc: subprocess.Popen[str]
    out: list[str] = field(default_factory=list)
    err: list[str] = field(default_factory=list)
    changed: threading.Condition = field(default_factory=threading.Condition)

    def read(self, stream: object, sink: list[str]) -> None:
        for line in stream:  # type: ignore[attr-defined]
            with self.changed:
                sink.append(line)
                self.changed.notify_all()
        with self.changed:
            sink.append("")  # the end
            self.changed.notify_all()

    def wait_line(self, pattern: str, timeout: float = HANG_S) -> None:
        """Until a line of stdout or stderr matches ``pattern`` (fails at its end or timeout)."""
        rx = re.compile(pattern)

        def seen() -> bool:
            return any(rx.search(x) for x in self.out + self.err) or (
                "" in self.out and "" in self.err
            )

        with self.changed:
            assert self.changed.wait_for(seen, timeout), f"no {pattern!r}: {self.text()}"
        assert any(rx.search(x) for x in self.out + self.err), f"no {pattern!r}: {self.text()}"

    def signal(self, sig: signal.Signals) -> None:
        os.kill(self.proc.pid, sig)

    def finish(self) -> int:
        rc = self.proc.wait(HANG_S)
        with self.changed:
            self.changed.wait_for(lambda: "" in self.out and "" in self.err, HANG_S)
        return rc

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    def text(self) -> str:
        return f"stdout:\n{self.stdout}\nstderr:\n{self.stderr}"


@contextmanager
def hil(*args: str) -> Iterator[Command]:
    """``python -m hil.cli ARGS`` in a session of its own, killed if a test leaves it running."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        start_new_session=True,
    )  # fmt: skip
    cmd = Command(proc)
    threads = [
        threading.Thread(target=cmd.read, args=(proc.stdout, cmd.out), daemon=True),
        threading.Thread(target=cmd.read, args=(proc.stderr, cmd.err), daemon=True),
    ]
    for t in threads:
        t.start()
    try:
        yield cmd
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def clean(cmd: Command) -> None:
    """No traceback, no leaked shared memory (the resource tracker's warning)."""
    assert "Traceback" not in cmd.stderr, cmd.text()
    assert "leaked shared_memory" not in cmd.stderr, cmd.text()


SIGNALS = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP]


@pytest.mark.parametrize("sig", SIGNALS, ids=[s.name for s in SIGNALS])
def test_demo_with_telemetry_keeps_its_summary_through_a_second_signal(tmp_path, sig):
    """The second signal comes as the summary is being written (once it cut that short, or
    made the exiting interpreter die of it, exit -2): it is let be."""
    out = tmp_path / "run.mcap"
    with hil("demo", "--duration", "0", "--out", str(out)) as cmd:
        cmd.wait_line(r"^t=")
        cmd.signal(sig)
        cmd.wait_line(rf"^interrupted by {sig.name} after \d+ cycles")
        cmd.signal(signal.SIGINT)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    assert re.search(r"^log .*run\.mcap$", cmd.stdout, re.M), cmd.text()
    assert cmd.stderr.strip().splitlines()[-1] == f"hil demo: interrupted ({sig.name})"


@pytest.mark.parametrize("sig", SIGNALS, ids=[s.name for s in SIGNALS])
def test_run_stopped_during_start_up_says_so_in_its_summary(sig):
    """No drives answer: the signal lands while ``hil run`` waits for their heartbeats."""
    with hil("run", "--config", "demo.toml", "--no-telemetry", "--no-log") as cmd:
        cmd.wait_line(r"^warning: ")  # printed once the buses are open, before start-up
        cmd.signal(sig)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    assert f"interrupted by {sig.name} during start-up, before the first cycle" in cmd.stdout
    assert cmd.stderr.strip().splitlines()[-1] == f"hil run: interrupted ({sig.name})"


def test_sim_finishes_its_final_report_through_a_second_signal():
    with hil("sim", "--config", "demo.toml") as cmd:
        cmd.wait_line(r"^hil sim: 2 ")
        cmd.signal(signal.SIGTERM)
        cmd.wait_line(r"^hil sim: stopped")
        cmd.signal(signal.SIGINT)
        rc = cmd.finish()
    assert rc == 0, cmd.text()
    clean(cmd)
    assert cmd.stdout.count("hil sim: final {") == 1 and cmd.stderr == "", cmd.text()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_bench_stops_inside_a_stack_run(sig):
    """Once the stack's run took the signal and the bench went on measuring (SIGTERM was
    ignored for a minute); now the bench ends with it, saying where."""
    with hil("bench", "--duration", "4", "--rounds", "1", "--no-host", "--no-cyclictest") as cmd:
        cmd.wait_line(r"^hil bench: round 1 of 1: the full stack")
        cmd.signal(sig)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    assert cmd.stderr.strip().splitlines()[-2:] == [
        f"hil bench: stopped by {sig.name} in round 1 of 1: no figures",
        f"hil bench: interrupted ({sig.name})",
    ], cmd.text()


def test_certify_stops_after_the_runs_done(tmp_path):
    with hil("certify", "config/certify_paper.toml", "--runs", "400", "--chunk", "4",
             "--workers", "0", "--duration", "2", "--out", str(tmp_path)) as cmd:  # fmt: skip
        cmd.wait_line(r"^certify spsdc-ga: \d+/400 runs")
        cmd.signal(signal.SIGTERM)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    assert re.search(
        r"^certify spsdc-ga: stopped by SIGTERM after \d+ of 400 runs: no verdict, no report",
        cmd.stderr,
        re.M,
    ), cmd.text()
    assert not (tmp_path / "report.json").exists()


def test_replay_stops_publishing_naming_the_signal(tmp_path):
    from tests.test_can_capture import demo_config, run_demo

    log = tmp_path / "run.mcap"
    assert run_demo(demo_config(tmp_path, "off"), log, "--duration", "1").returncode == 0
    with hil("replay", str(log), "--publish", "--rate", "0.01",
             "--listen", "tcp/127.0.0.1:7463") as cmd:  # fmt: skip
        cmd.wait_line(r"^publishing \d+ messages on hil/")  # it takes 100 s at this rate
        cmd.signal(signal.SIGHUP)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    last = cmd.stderr.strip().splitlines()[-1]
    m = re.fullmatch(r"hil replay: interrupted \(SIGHUP: published (\d+) of (\d+) messages\)", last)
    assert m is not None, cmd.text()
    assert int(m.group(1)) < int(m.group(2))  # stopped while it went on, and said how far


def test_replay_onto_a_bus_stops_saying_how_many_frames_went_out(tmp_path):
    from tests.test_can_capture import demo_config, run_demo

    log = tmp_path / "run.mcap"
    # in real time: the frames' times are the wall clock's, so playing them takes 4 s
    done = run_demo(demo_config(tmp_path, "on"), log, "--duration", "4", lockstep=False)
    assert done.returncode == 0, done.stderr
    with hil("replay", str(log), "--to-bus", "stop-signals-replay",
             "--interface", "virtual") as cmd:  # fmt: skip
        cmd.wait_line(r"^sending \d+ CAN frames to virtual stop-signals-replay")
        cmd.signal(signal.SIGINT)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    last = cmd.stderr.strip().splitlines()[-1]
    m = re.fullmatch(
        r"hil replay: interrupted \(SIGINT: sent (\d+) of (\d+) CAN frames to virtual "
        r"stop-signals-replay\)",
        last,
    )
    assert m is not None, cmd.text()
    assert int(m.group(1)) < int(m.group(2))  # it played in the log's time: 4 s of frames


def test_an_interrupted_command_exits_with_130_not_the_signal(tmp_path):
    """A burst of Ctrl-C: the first stops the run, none of the rest kills the process."""
    out = tmp_path / "run.mcap"
    with hil("demo", "--duration", "0", "--out", str(out), "--no-telemetry") as cmd:
        cmd.wait_line(r"^t=")
        for _ in range(20):
            cmd.signal(signal.SIGINT)
        rc = cmd.finish()
    assert rc == 130, cmd.text()
    clean(cmd)
    assert re.search(r"^interrupted by SIGINT after \d+ cycles", cmd.stdout, re.M), cmd.text()


def test_the_program_leaves_signals_ignored_only_when_it_is_the_program(tmp_path):
    """In-process callers (tests, scripts) keep their own handlers after ``main``."""
    from hil.cli import main

    before = signal.getsignal(signal.SIGINT)
    assert main(["dbc", "--out", str(tmp_path / "x.dbc")]) == 0
    assert signal.getsignal(signal.SIGINT) is before
