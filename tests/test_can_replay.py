"""`hil replay --export` and `--to-bus`: the log's /can frames through python-can."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

from hil.telemetry.canreplay import to_bus
from hil.telemetry.mcap_io import read_log
from tests.test_can_capture import ROOT, demo_config, run_demo

READERS = {".asc": can.ASCReader, ".blf": can.BLFReader, ".log": can.CanutilsLogReader}


@pytest.fixture(scope="module")
def can_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short real-time demo (the cycle's gaps are real) with /can recorded."""
    tmp = tmp_path_factory.mktemp("canlog")
    out = tmp / "run.mcap"
    r = run_demo(demo_config(tmp), out, "--duration", "0.4", lockstep=False)
    assert r.returncode == 0, r.stderr
    return out


def hil(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, timeout=120,
        cwd=ROOT,
    )  # fmt: skip


@pytest.mark.parametrize("suffix", list(READERS))
def test_an_export_reads_back_frame_for_frame(can_log: Path, tmp_path: Path, suffix: str) -> None:
    out = tmp_path / f"frames{suffix}"
    r = hil("replay", str(can_log), "--export", str(out))
    assert r.returncode == 0, r.stderr
    logged = sorted(read_log(can_log, can=True).messages("/can"), key=lambda m: m["t"])
    assert len(logged) > 100 and {m["dir"] for m in logged} == {"rx", "tx"}
    assert f"wrote {len(logged)} CAN frames" in r.stdout
    back = list(READERS[suffix](str(out)))
    assert len(back) == len(logged)
    t0 = back[0].timestamp
    for m, b in zip(logged, back):
        assert b.arbitration_id == m["id"] and b.is_extended_id == m["extended"]
        assert bytes(b.data) == bytes.fromhex(m["data"]) and b.dlc == m["dlc"]
        assert b.is_remote_frame == m["remote"] and b.is_fd == m["fd"]
        if suffix != ".blf":  # BLF keeps no direction of a CAN_MESSAGE
            assert b.is_rx == (m["dir"] == "rx")
        assert b.timestamp - t0 == pytest.approx(m["t"] - logged[0]["t"], abs=2e-5)


def test_to_bus_plays_the_frames_in_order_with_their_gaps(can_log: Path) -> None:
    logged = sorted(read_log(can_log, can=True).messages("/can"), key=lambda m: m["t"])
    got: list[tuple[float, can.Message]] = []
    rx = can.Bus(interface="virtual", channel="replay-to-bus")
    done = threading.Event()

    def listen() -> None:
        while not done.is_set() or len(got) < len(logged):
            m = rx.recv(0.5)
            if m is None and done.is_set():
                return
            if m is not None:
                got.append((m.timestamp, m))

    t = threading.Thread(target=listen)
    t.start()
    try:
        sent = to_bus(read_log(can_log, can=True), "replay-to-bus", "virtual")
    finally:
        done.set()
        t.join(10)
        rx.shutdown()
    assert sent == len(got) == len(logged)
    for m, (_, b) in zip(logged, got):
        assert (b.arbitration_id, bytes(b.data)) == (m["id"], bytes.fromhex(m["data"]))
    # Timing kept, loosely: no frame goes out before its recorded offset from the first
    # (the gaps are not squashed), and most are within a generous margin of it (a loaded
    # machine sleeps late now and then; can.MessageSync does not let that accumulate).
    late = [
        (b[0] - got[0][0]) - (m["t"] - logged[0]["t"]) for m, b in zip(logged, got)
    ]  # fmt: skip
    assert min(late) > -2e-3
    assert sorted(late)[len(late) // 2] < 0.05
    span_logged = logged[-1]["t"] - logged[0]["t"]
    assert span_logged > 0.3  # a 0.4 s run: the check above is about real gaps


def test_a_log_without_can_is_refused_in_one_line(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    r = run_demo(demo_config(tmp_path, "off"), out, "--duration", "0.1")
    assert r.returncode == 0, r.stderr
    for extra in (["--export", str(tmp_path / "x.asc")], ["--to-bus", "vcan0"]):
        r = hil("replay", str(out), *extra)
        assert r.returncode == 6
        assert r.stderr.strip().splitlines() == [
            f"hil replay: error: {out}: no /can channel (raw CAN frames were not recorded; "
            '[log] can_frames = "on" records them)'
        ]
        assert r.stdout == ""
    assert not (tmp_path / "x.asc").exists()


def test_export_refuses_an_unknown_format_and_an_existing_file(
    can_log: Path, tmp_path: Path
) -> None:
    r = hil("replay", str(can_log), "--export", str(tmp_path / "x.csv"))
    assert r.returncode == 2 and "unknown format '.csv'; use .asc, .blf, .log" in r.stderr
    existing = tmp_path / "x.asc"
    existing.write_text("keep")
    r = hil("replay", str(can_log), "--export", str(existing))
    assert r.returncode == 6 and "exists; --export never overwrites" in r.stderr
    assert existing.read_text() == "keep"
