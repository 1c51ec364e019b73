"""Hostile samples and status replies on Zenoh: `hil monitor` ignores and counts them.

A real ``hil monitor`` subprocess connects to a Zenoh session of the test on loopback
that publishes malformed samples on ``hil/<rig>/*`` and answers the status query with
malformed replies besides one valid one; then valid samples and the loop's ``stop``
event. No traceback, the exit code the README gives, the valid data shown, the rest
counted.
"""

from __future__ import annotations

import json
import re
import secrets
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from tel_helpers import endpoint, free_port

from hil.telemetry.config import TelemetryConfig
from hil.telemetry.monitor import MonitorView, render
from hil.telemetry.zenoh_io import open_session

DEEP = b"[" * 100_000
STATE = {"t": 1.25, "cycle": 500, "q": [0.1, 0.2], "q_d": [0.0, 0.0], "q_err": [0.1, 0.2]}
CONTROL = {
    "t": 1.25, "cycle": 500, "u": [10.0, -3.0], "tau": [10.0, -3.0],
    "clamped": [False, False], "margin": [140.0, 12.0],
}  # fmt: skip
ESTIMATOR = {"t": 1.25, "cycle": 500, "theta_hat": [0.5, -0.25], "phi_c": [1.0, 2.0]}
TIMING = {
    "t": 1.25, "cycle": 500, "lateness_us": 11.0, "compute_us": 31.0, "rx_wait_us": 99.0,
    "missed": 0, "dropped_records": 0, "stale": 0, "state": "RUNNING",
}  # fmt: skip
STATUS = {
    "rig": "r", "node": "n", "controller": "valid-controller", "joints": ["a", "b"],
    "torque_bounds": [150.0, 15.0], "state": "RUNNING", "faults": [],
    "counters": {"cycles": 500, "missed": 0, "stale": 0, "dropped_records": 0, "events": 0},
    "log_path": None, "run_id": "0123abcd", "seq": None,
    "timing": {"window": 3, "lateness_us": {"p50": 5.0, "p99": 9.0, "max": 12.0},
               "compute_us": {"p50": None, "p99": None, "max": None}},
}  # fmt: skip
STOP = {"t": 2.0, "level": "info", "code": "stop", "text": "done \x1b[2J\ud800"}


def _j(msg: Any) -> bytes:
    return json.dumps(msg).encode()


def _with(msg: dict[str, Any], **change: Any) -> bytes:
    return _j(msg | change)


def _without(msg: dict[str, Any], key: str) -> bytes:
    return _j({k: v for k, v in msg.items() if k != key})


HOSTILE_SAMPLES: list[tuple[str, bytes]] = [
    ("state", b'{"q":"x"}'),  # missing keys, a wrong type
    ("state", b"not json at all"),
    ("state", b"\xff\xfe\x00garbage"),
    ("state", DEEP),  # RecursionError in the parser
    ("state", b"[1, 2, 3]"),
    ("state", b"null"),
    ("state", _without(STATE, "t")),
    ("state", _with(STATE, t="1.0")),
    ("state", _j(STATE).replace(b'"t": 1.25', b'"t": NaN')),
    ("state", _j(STATE).replace(b'"t": 1.25', b'"t": 1e999')),
    ("state", _with(STATE, cycle=1.5)),
    ("state", _with(STATE, cycle=True)),
    ("state", _with(STATE, q=[0.1, "x"])),
    ("state", _with(STATE, q_d=[0.0])),  # rows of unequal length
    ("state", _with(STATE, dq=["fast", "slow"])),  # the optional feedback, mistyped
    ("state", _with(STATE, q=[0.0] * 200_000, q_d=[0.0] * 200_000, q_err=[0.0] * 200_000)),
    ("state", _with(STATE, q=[0.0] * 2000, q_d=[0.0] * 2000, q_err=[0.0] * 2000)),
    ("state", _j(STATE).replace(b'"cycle": 500', b'"cycle": ' + b"9" * 4000)),
    ("state", _with(STATE, pad="x" * 1_200_000)),  # more than any sample is
    ("control", b'{"u":"x"}'),
    ("control", _with(CONTROL, clamped=[1, 0])),
    ("control", _with(CONTROL, tau=[1.0])),
    ("estimator", _with(ESTIMATOR, theta_hat=["x"])),
    ("estimator", _with(ESTIMATOR, phi_c={"a": 1})),
    ("timing", _with(TIMING, lateness_us="late")),
    ("timing", _without(TIMING, "rx_wait_us")),
    ("timing", _with(TIMING, state=7)),
    ("events", _with(STOP, level=3)),
    ("events", _without(STOP, "text")),
    ("events", b'{"t": 1, "level": "info", "code": ["stop"], "text": ""}'),
    ("bogus", _j(STATE)),  # not a telemetry key
]
HOSTILE_REPLIES: list[bytes] = [
    b"nope",
    DEEP,
    b'{"counters": {"cycles": "x"}}',
    _with(STATUS, counters={"cycles": 1}),
    _with(STATUS, faults=[{"t": "x", "level": "fault", "code": "E", "text": "t"}]),
    _with(STATUS, faults="all of them"),
    _with(STATUS, torque_bounds="x"),
    _with(STATUS, timing={"window": 3, "lateness_us": {"p50": "a", "p99": 1, "max": 2}}),
    _with(STATUS, timing=[]),
    _with(STATUS, controller=None),
    _with(STATUS, seq="12"),
]


@contextmanager
def _peer(rig: str, replies: list[bytes]) -> Iterator[tuple[Any, list[int], Any]]:
    """A Zenoh session listening on a free loopback port; it answers every status query
    with ``replies``, counts the queries, and has a publisher on ``hil/<rig>/state``."""
    import zenoh

    ep = endpoint(free_port())
    session = open_session(TelemetryConfig(rig=rig, listen=(ep,)))
    queries: list[int] = []
    key = f"hil/{rig}/status"

    def answer(query: Any) -> None:
        queries.append(1)
        for payload in replies:
            query.reply(key, payload)

    try:
        queryable = session.declare_queryable(key, answer)
        pub = session.declare_publisher(
            f"hil/{rig}/state", congestion_control=zenoh.CongestionControl.BLOCK
        )
        yield session, queries, (ep, pub)
        queryable.undeclare()
    finally:
        session.close()


def _put(session: Any, rig: str, key: str, payload: bytes) -> None:
    import zenoh

    session.put(f"hil/{rig}/{key}", payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _monitor(*args: str, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "monitor", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=cwd,
    )


def _wait(cond: Any, what: str, within: float = 20.0) -> None:
    deadline = time.monotonic() + within
    while not cond():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def _last_frame(stdout: str) -> str:
    return stdout.rsplit("\x1b[H\x1b[J", 1)[-1]


@pytest.mark.zenoh
def test_hostile_samples_and_replies_are_counted_the_valid_ones_shown(tmp_path: Path) -> None:
    rig = "hostile"
    with _peer(rig, [*HOSTILE_REPLIES, _j(STATUS)]) as (session, queries, (ep, pub)):
        mon = _monitor("--rig", rig, "--connect", ep, "--timeout", "10", cwd=tmp_path)
        try:
            _wait(lambda: pub.matching_status.matching, "the monitor never subscribed")
            _wait(lambda: len(queries) >= 2, "the monitor never asked twice for the status")
            for key, payload in HOSTILE_SAMPLES:
                _put(session, rig, key, payload)
            for key, msg in (("state", STATE), ("control", CONTROL), ("estimator", ESTIMATOR),
                             ("timing", TIMING), ("events", STOP)):  # fmt: skip
                _put(session, rig, key, _j(msg))
            out, err = mon.communicate(timeout=30)
        finally:
            if mon.poll() is None:
                mon.kill()
                mon.communicate()
    assert "Traceback" not in err and "Error" not in err, err
    assert mon.returncode == 0, out[-2000:] + err
    frame = _last_frame(out)
    assert frame.rstrip().endswith("(the loop stopped)"), frame
    assert "t = 1.250 s  cycle 500" in frame and "+5.730" in frame  # 0.1 rad
    assert "controller valid-controller" in frame and "+10.00" in frame
    assert "theta_hat  +0.500, -0.250" in frame and "lateness 11 us" in frame
    m = re.search(r"dropped as malformed: (\d+) samples, (\d+) status replies", frame)
    assert m is not None, frame
    assert int(m[1]) == len(HOSTILE_SAMPLES)
    assert int(m[2]) >= 2 * len(HOSTILE_REPLIES)
    assert "stop: done" in frame and "\x1b[2J" not in out  # a peer's text cannot drive the tty


@pytest.mark.zenoh
def test_once_waits_past_hostile_samples_for_a_valid_one(tmp_path: Path) -> None:
    rig = "hostileonce"
    stop = threading.Event()
    with _peer(rig, [*HOSTILE_REPLIES, _j(STATUS)]) as (session, _, (ep, pub)):
        mon = _monitor("--rig", rig, "--connect", ep, "--once", "--timeout", "10", cwd=tmp_path)

        def flood() -> None:
            while not stop.is_set():
                for key, payload in HOSTILE_SAMPLES[:12]:
                    _put(session, rig, key, payload)
                time.sleep(0.05)

        th = threading.Thread(target=flood)
        try:
            _wait(lambda: pub.matching_status.matching, "the monitor never subscribed")
            th.start()
            time.sleep(0.6)
            assert mon.poll() is None  # nothing valid yet: still waiting, not crashed
            _put(session, rig, "state", _j(STATE))
            out, err = mon.communicate(timeout=30)
        finally:
            stop.set()
            if th.is_alive():
                th.join()
            if mon.poll() is None:
                mon.kill()
                mon.communicate()
    assert "Traceback" not in err and err == "", err
    assert mon.returncode == 0, out + err
    assert "t = 1.250 s  cycle 500" in out and "controller valid-controller" in out
    assert re.search(r"dropped as malformed: [1-9]\d* samples", out), out


@pytest.mark.zenoh
def test_only_an_impostor_answering_the_silence_is_counted_from_the_start(
    tmp_path: Path,
) -> None:
    rig = "impostorsilence"
    secret = tmp_path / "identity.secret"
    secret.write_text(secrets.token_hex(32))
    secret.chmod(0o600)
    config = tmp_path / "monitor.toml"
    config.write_text('[telemetry]\nlisten = []\nidentity_secret = "identity.secret"\n')
    with _peer(rig, [_j(STATUS)]) as (_, _, (ep, pub)):
        mon = _monitor(
            "--config", str(config), "--rig", rig, "--connect", ep, "--timeout", "1.5",
            cwd=tmp_path,
        )  # fmt: skip
        try:
            _wait(lambda: pub.matching_status.matching, "the monitor never subscribed")
            deadline = time.monotonic() + 20
            while mon.poll() is None and time.monotonic() < deadline:
                pub.put(_j(STATE))  # unsigned: the impostor's
                time.sleep(0.05)
            out, err = mon.communicate(timeout=30)
        finally:
            if mon.poll() is None:
                mon.kill()
                mon.communicate()
    assert mon.returncode == 1, out + err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "impostor" in lines[0], err
    m = re.search(r"for (\d+) s", lines[0])
    assert m is not None and int(m[1]) <= 5, lines[0]
    assert "IMPOSTOR" in out and "valid-controller" not in out


class _Sample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.attachment = key, None
        self.payload = type("Z", (), {"to_bytes": lambda _self: payload})()


def test_each_hostile_sample_is_dropped_for_what_is_wrong_with_it() -> None:
    view = MonitorView("r")
    reasons = []
    for key, payload in HOSTILE_SAMPLES:
        view.on_sample(_Sample(f"hil/r/{key}", payload))
        reasons.append(view.malformed_last.split(": ", 1)[1])
    assert view.latest == {} and view.last_rx is None
    assert view.malformed_samples == len(HOSTILE_SAMPLES) and len(set(reasons)) > 20
    expect = {3: "nested too deeply", 6: "no 't'", 8: "'t' is not a finite number",
              13: "differ in length", 15: "more than 1048576", 16: "more than 1024",
              17: "an integer of 4000 digits", 18: "more than 1048576"}  # fmt: skip
    for i, what in expect.items():
        assert what in reasons[i], (i, reasons[i])
    view.on_sample(_Sample("hil/r/state", _j(STATE)))
    assert view.latest == {"state": STATE} and view.last_rx is not None


def test_render_survives_partial_and_mismatched_rows() -> None:
    """What a bridge keeps directly, or rows of another run's joint count: no exception."""
    view = MonitorView("r")
    view.latest = {
        "state": STATE | {"q": [0.1, 0.2, 0.3]},
        "control": {"u": [1.0]},
        "timing": {"state": "RUNNING"},
    }
    view.status = {"counters": {"cycles": 3}, "faults": [{"t": 1.0}], "torque_bounds": [1.0]}
    text = render(view, colour=False)
    assert "cycles 3" in text and "faults: 1" in text
