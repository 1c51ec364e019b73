"""TelemetryProcess end to end: a real spawned consumer, MCAP file and Zenoh on loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from tel_helpers import LAYOUT, RIG, endpoint, feed, free_port, run_meta, synthetic

from hil.errors import ConfigError, LogError
from hil.telemetry.config import LogConfig, TelemetryConfig
from hil.telemetry.mcap_io import LogData, read_log, recover
from hil.telemetry.messages import ROW_TOPICS
from hil.telemetry.process import TelemetryProcess

HERE = Path(__file__).resolve().parent
ATTACHMENTS = {"robot_arm2dof.toml": b"[robot]\nmodel = 'arm2dof'\n", "spsdc_ga.toml": b"[c]\n"}


def _process(tmp_path: Path, tel: TelemetryConfig, flush_period_s: float = 0.5) -> TelemetryProcess:
    log_cfg = LogConfig(path=str(tmp_path / "run.mcap"), flush_period_s=flush_period_s)
    return TelemetryProcess(LAYOUT, log_cfg, tel, run_meta(), dict(ATTACHMENTS))


def _wait(cond: Callable[[], bool], timeout: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def _cycles(log: LogData, topic: str) -> list[int]:
    return [m["cycle"] for m in log.messages(topic)]


@pytest.mark.zenoh
def test_every_cycle_recorded_and_published_to_a_separate_subscriber(tmp_path: Path) -> None:
    port = free_port()
    tel = TelemetryConfig(rig=RIG, listen=(endpoint(port),), decimation=2)
    tp = _process(tmp_path, tel)
    assert tp.start() == []
    tp.event(0.0, "info", "START", "hello")
    probe = subprocess.Popen(
        [sys.executable, str(HERE / "tel_probe.py"), endpoint(port), RIG],
        stdout=subprocess.PIPE,
        text=True,
    )
    k = 0
    while probe.poll() is None and k < 20000:  # keep the loop going while the probe listens
        feed(tp.ring, (synthetic(k + i) for i in range(20)))
        k += 20
        time.sleep(0.01)
    out, _ = probe.communicate(timeout=60)
    tp.event(k * 0.0025, "fault", "E_TEST", "synthetic fault")
    stats = tp.stop()

    assert stats["complete"] and stats["dropped"] == 0 and stats["rows"] == k
    assert stats["messages"] == {**dict.fromkeys(ROW_TOPICS, k), "/events": 2}
    assert stats["published"] == 4 * ((k + 1) // 2) + 2  # decimation thins the rows only
    probed = json.loads(out)
    assert len(probed["state"]) >= 20 and probed["estimator"] >= 20
    first = probed["state"][0]
    assert set(first) == {"t", "cycle", "q", "q_d", "q_err"} and first["cycle"] % 2 == 0
    status = probed["status"]
    assert status["state"] == "RUNNING" and status["log_path"] == str(tmp_path / "run.mcap")
    assert status["counters"]["cycles"] > 0 and status["timing"]["lateness_us"]["max"] >= 10

    log = read_log(tmp_path / "run.mcap")
    assert log.complete
    for topic in ROW_TOPICS:
        assert _cycles(log, topic) == list(range(k)), topic
    est = log.messages("/estimator")
    for kk in (0, 1, k // 2, k - 1):
        want = synthetic(kk)
        off_th, off_phi = LAYOUT.offsets["theta_hat"][0], LAYOUT.offsets["phi_c"][0]
        assert est[kk]["theta_hat"] == want[off_th : off_th + 2]
        assert est[kk]["phi_c"] == want[off_phi : off_phi + 2]
    assert [e["code"] for e in log.messages("/events")] == ["START", "E_TEST"]
    run = log.metadata["run"]
    assert run["controller"] == "spsdc-ga" and run["rig"] == RIG and run["rate_hz"] == "400"
    assert {"version", "host", "start_time", "period_s"} <= set(run)
    assert json.loads(log.metadata["config"]["resolved"]) == run_meta()["config"]
    assert {a.name: a.data for a in log.attachments} == ATTACHMENTS
    assert {a.media_type for a in log.attachments} == {"application/toml"}


@pytest.mark.zenoh
def test_status_lists_faults_and_monitor_once_shows_them(tmp_path: Path) -> None:
    from io import StringIO

    from hil.telemetry.monitor import run_monitor

    port = free_port()
    tp = _process(tmp_path, TelemetryConfig(rig=RIG, listen=(endpoint(port),)))
    tp.start()
    tp.event(0.1, "fault", "E_LIMIT", "joint 2 beyond its limit")
    done = threading.Event()

    def loop() -> None:
        k = 0
        while not done.is_set():
            feed(tp.ring, [synthetic(k)])
            k += 1
            time.sleep(0.002)

    th = threading.Thread(target=loop)
    th.start()
    try:
        # The event reaches the recorder's status some ticks after it was sent: a status
        # published before then lists none (a race that once failed this test), so the
        # monitor looks again until one lists it, or the deadline.
        end = time.monotonic() + 30.0
        while True:
            out = StringIO()
            assert run_monitor(RIG, endpoint(port), once=True, timeout=20, out=out) == 0
            text = out.getvalue()
            if "faults: 1" in text or time.monotonic() > end:
                break
    finally:
        done.set()
        th.join()
    tp.stop()
    assert "state RUNNING" in text and "theta_hat" in text
    assert "faults: 1" in text and "E_LIMIT" in text
    assert "\x1b[" not in text  # no ANSI in a snapshot


@pytest.mark.zenoh
def test_status_carries_the_frame_counters_the_loop_pushed(tmp_path: Path) -> None:
    """``hil/<rig>/status`` answers the joint I/O's counters as the loop's status tick
    last pushed them (``io``), in a query from another Zenoh session."""
    from fault_cases import StatusProbe

    port = free_port()
    probe = StatusProbe(port)  # listens; the recorder connects to it
    tp = _process(tmp_path, TelemetryConfig(rig=RIG, listen=(), connect=(endpoint(port),)))
    try:
        tp.start()
        pushed = {"rx_frames": 1200, "stale_frames": 2, "late_replies": 1}
        tp.io_counters(pushed)
        status = None
        end = time.monotonic() + 20  # bounds a hang only
        while time.monotonic() < end and not (status and status.get("io")):
            status = probe.query(RIG)
        assert status is not None and status["io"] == pushed, status
    finally:
        tp.stop()
        probe.close()


@pytest.mark.zenoh
def test_monitor_says_so_when_nothing_arrives() -> None:
    from hil.errors import HilError
    from hil.telemetry.monitor import run_monitor

    with pytest.raises(HilError, match="no telemetry on hil/nobody/") as exc:
        run_monitor("nobody", endpoint(free_port()), once=True, timeout=0.5)
    assert "\n" not in str(exc.value)


@pytest.mark.zenoh
def test_endpoint_taken_warns_and_still_records(tmp_path: Path) -> None:
    port = free_port()
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", port))
        squatter.listen()
        tp = _process(tmp_path, TelemetryConfig(rig=RIG, listen=(endpoint(port),)))
        warnings = tp.start()
        feed(tp.ring, (synthetic(k) for k in range(300)))
        stats = tp.stop()
    assert len(warnings) == 1 and endpoint(port) in warnings[0]
    assert "without Zenoh" in warnings[0] and "\n" not in warnings[0]
    assert ".rs:" not in warnings[0]  # no Rust source locations
    assert stats["rows"] == 300 and stats["published"] == 0
    assert _cycles(read_log(tmp_path / "run.mcap"), "/timing") == list(range(300))


def test_unwritable_log_dir_is_one_line_and_starts_nothing(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    log_cfg = LogConfig(dir=str(blocker / "logs"))
    tp = TelemetryProcess(LAYOUT, log_cfg, TelemetryConfig(enabled=False), run_meta(), {})
    with pytest.raises(LogError) as exc:
        tp.start()
    msg = str(exc.value)
    assert "\n" not in msg and "cannot create the log file" in msg and str(blocker) in msg
    assert tp.pid is None and not tp.alive()


def test_existing_explicit_path_is_refused_default_names_are_numbered(tmp_path: Path) -> None:
    (tmp_path / "run.mcap").write_bytes(b"precious")
    tp = _process(tmp_path, TelemetryConfig(enabled=False))
    with pytest.raises(LogError, match="exists"):
        tp.start()
    assert (tmp_path / "run.mcap").read_bytes() == b"precious"
    meta = run_meta(controller="l00")
    paths = []
    for _ in range(2):
        tp = TelemetryProcess(
            LAYOUT, LogConfig(dir=str(tmp_path)), TelemetryConfig(enabled=False), meta, {}
        )
        tp.start()
        paths.append(Path(tp.stop()["path"]))
    assert paths[0].name.endswith("Z-l00.mcap") and paths[1].name.endswith("Z-l00-2.mcap")
    assert len(paths[0].name) == len("20250101T000000Z-l00.mcap")


def test_run_meta_must_carry_what_the_log_needs() -> None:
    meta = run_meta()
    del meta["torque_bounds"]
    with pytest.raises(ConfigError, match="torque_bounds"):
        TelemetryProcess(LAYOUT, LogConfig(), TelemetryConfig(enabled=False), meta, {})
    with pytest.raises(ConfigError, match="not JSON"):
        TelemetryProcess(
            LAYOUT, LogConfig(), TelemetryConfig(enabled=False), run_meta(config={1j}), {}
        )


def test_consumer_killed_loses_only_what_was_not_flushed(tmp_path: Path) -> None:
    tp = _process(tmp_path, TelemetryConfig(enabled=False), flush_period_s=0.2)
    tp.start()
    path = tmp_path / "run.mcap"
    feed(tp.ring, (synthetic(k) for k in range(200)))  # far less than one chunk
    _wait(lambda: len(read_log(path).messages("/timing")) == 200, what="the periodic flush")
    feed(tp.ring, (synthetic(k) for k in range(200, 260)))
    assert tp.pid is not None
    os.kill(tp.pid, signal.SIGKILL)
    _wait(lambda: not tp.alive(), what="the consumer to die")
    tp.event(1.0, "info", "AFTER", "the loop goes on")  # must not raise
    feed(tp.ring, (synthetic(k) for k in range(260, 300)))
    stats = tp.stop()
    assert not stats["complete"] and "died" in stats["warnings"][-1]

    log = read_log(path)
    assert not log.complete
    for topic in ROW_TOPICS:
        cycles = _cycles(log, topic)
        assert cycles[:200] == list(range(200)) and cycles == list(range(len(cycles)))
    fixed = tmp_path / "fixed.mcap"
    count = recover(path, fixed)
    again = read_log(fixed)
    # recover copies every channel: the foxglove.* views are one per row and one per event
    views = len(log.messages("/joint_state")) + len(log.messages("/events"))
    assert again.complete and count == sum(len(v) for v in log.topics.values()) + views
    assert again.topics == log.topics
    assert again.metadata == {
        **log.metadata,
        "recovery": {"source": "run.mcap", "lost": "", "gaps": "[]"},
    }
    assert {a.name: a.data for a in again.attachments} == ATTACHMENTS

    from mcap.reader import make_reader

    with fixed.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == count


@pytest.mark.slow
def test_producer_and_consumer_killed_together_keeps_every_published_row(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "tel_producer.py"), str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("consumer "), first
        last = -1
        while last < 800:
            line = proc.stdout.readline()
            assert line, "the producer died"
            last = int(line.split()[1])
    finally:
        proc.kill()  # SIGKILL: no stop(), no atexit
        proc.wait()
    # The orphaned consumer notices, drains the ring and finalizes the file.
    _wait(lambda: read_log(path).complete, what="the orphaned consumer to finalize")
    log = read_log(path)
    for topic in ROW_TOPICS:
        cycles = _cycles(log, topic)
        assert cycles == list(range(len(cycles))) and cycles[-1] >= last, topic
    assert [e["code"] for e in log.messages("/events")] == ["START"]
