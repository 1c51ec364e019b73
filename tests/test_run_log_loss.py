"""Records the loop hands to the recorder: none lost in lockstep, every loss told in real time."""

from __future__ import annotations

import argparse
import multiprocessing
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from can_helpers import demo_config

from hil.errors import LogError
from hil.record import RecordLayout, RecordRing
from hil.rig import run, summary_lines
from hil.telemetry.mcap_io import read_log

TOPICS = ("/joint_state", "/control", "/estimator", "/timing")


def _logged(tmp_path: Path, **overrides: dict[str, Any]) -> Any:
    out = tmp_path / "run.mcap"
    log = {"enabled": True, "path": str(out), **overrides.pop("log", {})}
    return demo_config(log=log, **overrides), out


def test_lockstep_waits_for_the_recorder_and_logs_every_cycle(tmp_path: Path) -> None:
    """A 32-row ring overruns within milliseconds of lockstep; not one row may be missing."""
    cfg, out = _logged(tmp_path, run={"duration_s": 3.0}, log={"ring_rows": 32})
    report = run(cfg, with_sim=True, quiet=True)
    cycles = round(3.0 / cfg.run.period_s)
    assert report.stats.cycles == cycles
    assert report.telemetry["dropped"] == 0
    log = read_log(out)
    for topic in TOPICS:
        assert [m["cycle"] for m in log.messages(topic)] == list(range(cycles)), topic
    assert all(m["dropped_records"] == 0 for m in log.messages("/timing"))


def test_realtime_drops_are_counted_and_in_the_exit_summary(tmp_path: Path) -> None:
    """Real time never waits: a stopped recorder behind a 64-row ring loses rows, and says so."""
    cfg, out = _logged(
        tmp_path,
        run={"lockstep": False, "duration_s": 1.5},
        log={"ring_rows": 64},
        faults={"telemetry_stall_at_cycle": 100, "telemetry_stall_s": 0.5},
    )
    report = run(cfg, with_sim=True, quiet=True)
    logged = len(read_log(out).messages("/timing"))
    dropped = report.telemetry["dropped"]
    # 0.5 s at 400 Hz is 200 rows against a 64-row ring.
    assert dropped > 0 and logged + dropped == report.stats.cycles
    assert f"dropped records {dropped} (log has gaps)" in summary_lines(cfg, report)


def _kill_recorder_at(cycle: int, killed: dict[str, float]) -> Any:
    """An ``on_loop`` hook: SIGKILL to the telemetry process as ``cycle`` (or, when a
    loaded machine made a real-time loop skip that slot, the first one after) begins (its
    loop time in ``killed["t"]``)."""

    def on_loop(loop: Any) -> None:
        begin = loop.io.begin_cycle

        def hooked(k: int) -> None:
            if k >= cycle and not killed:
                (child,) = [
                    p for p in multiprocessing.active_children() if p.name == "hil-telemetry"
                ]
                assert child.pid is not None
                os.kill(child.pid, signal.SIGKILL)
                killed["t"] = loop.stats.t
            begin(k)

        loop.io.begin_cycle = hooked

    return on_loop


def test_lockstep_run_ends_with_a_log_error_when_the_recorder_dies(tmp_path: Path) -> None:
    cfg, out = _logged(tmp_path, run={"duration_s": 30.0}, log={"ring_rows": 32})
    killed: dict[str, float] = {}
    t0 = time.monotonic()
    with pytest.raises(LogError) as exc:
        run(cfg, with_sim=True, quiet=True, on_loop=_kill_recorder_at(400, killed))
    assert killed and time.monotonic() - t0 < cfg.log.lockstep_wait_s
    assert "telemetry process exited" in str(exc.value) and "\n" not in str(exc.value)
    # what the recorder flushed before it was killed reads back, and nothing after the kill
    assert len(read_log(out).messages("/timing")) <= 400


def test_realtime_run_says_at_once_that_the_recorder_died_and_ends_in_a_log_error(
    tmp_path: Path,
) -> None:
    """Real time does not stop the arm for its log, but the operator is told on the next
    status line and every one after, and the run does not end as if the log were whole
    (it once went on silently to exit 0, half its cycles missing from the log)."""
    import io

    from hil.cli import _finish

    cfg, _ = _logged(tmp_path, run={"lockstep": False, "duration_s": 1.5,
                                    "status_period_s": 0.05})  # fmt: skip
    killed: dict[str, float] = {}
    text = io.StringIO()
    report = run(cfg, with_sim=True, out=text, on_loop=_kill_recorder_at(200, killed))
    assert killed and report.stats.t > 1.45 and not report.faulted  # it ran on to the end
    lines = text.getvalue().splitlines()
    died = [i for i, line in enumerate(lines) if "ERROR   recorder_died" in line]
    assert died, lines
    after = [line for line in lines[died[0] + 1 :] if line.startswith("t=")]
    assert after and all("TELEMETRY DOWN: the telemetry process exited" in x for x in after)
    with pytest.raises(LogError, match=r"the log is incomplete: the telemetry process did not"):
        _finish(argparse.Namespace(command="demo"), cfg, report)


# ------------------------------------------------------------------ the ring itself
def _full_ring(capacity: int = 16) -> RecordRing:
    ring = RecordRing(RecordLayout(2, 2), capacity)
    for _ in range(capacity):
        assert ring.claim() >= 0
        ring.publish()
    return ring


def test_claim_wait_returns_the_row_the_reader_frees() -> None:
    ring = _full_ring()
    ring.reader_alive = lambda: True
    try:
        t = threading.Timer(0.1, lambda: list(ring.drain(limit=1)))
        t.start()
        base = ring.claim_wait(5.0)
        t.join()
        # the 17th row goes where the first was: slot 0
        assert base == 0 and ring.dropped == 0
    finally:
        ring.close()


def test_claim_wait_gives_up_on_a_stopped_reader() -> None:
    ring = _full_ring()
    ring.reader_alive = lambda: True
    try:
        t0 = time.monotonic()
        with pytest.raises(LogError, match=r"freed no record row for 0\.2 s"):
            ring.claim_wait(0.2)
        assert time.monotonic() - t0 >= 0.2
    finally:
        ring.close()


def test_claim_wait_without_a_reader_drops_and_counts() -> None:
    ring = _full_ring()
    try:
        assert ring.claim_wait(5.0) == -1 and ring.dropped == 1
    finally:
        ring.close()
