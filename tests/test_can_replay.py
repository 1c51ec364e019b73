"""`hil replay --export` and `--to-bus`: the log's /can frames through python-can."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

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


def _with_can_message(src: Path, dst: Path, change: dict[str, Any], at: int = 5) -> Path:
    """A copy of the log ``src`` (header, schemas, channels, metadata, attachments, every
    message) with /can message ``at`` changed by ``change``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with src.open("rb") as fh, dst.open("wb") as out:
        reader = make_reader(fh)
        w = Writer(out)
        w.start(profile="", library=reader.get_header().library)
        ids: dict[int, int] = {}
        k = 0
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if channel.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, sid)
            data = msg.data
            if channel.topic == "/can":
                if k == at:
                    data = json.dumps({**json.loads(data), **change}).encode()
                k += 1
            w.add_message(ids[channel.id], msg.log_time, data, msg.publish_time, msg.sequence)
        fh.seek(0)
        for m in make_reader(fh).iter_metadata():
            w.add_metadata(m.name, m.metadata)
        fh.seek(0)
        for a in make_reader(fh).iter_attachments():
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.finish()
    return dst


HOSTILE_FRAMES = {
    "data not hex": {"data": "zz11"},
    "data with spaces": {"data": "01 02"},
    "id 2**40": {"id": 2**40},
    "standard id 0x800": {"id": 0x800, "extended": False},
    "negative id": {"id": -1},
    "dlc 100": {"dlc": 100},
    "classic data of 9 bytes": {"data": "00" * 9, "fd": False},
    "dir sideways": {"dir": "up"},
}


@pytest.mark.parametrize("case", list(HOSTILE_FRAMES))
def test_a_hostile_can_frame_is_one_line_and_exit_6_neither_exported_nor_sent(
    can_log: Path, tmp_path: Path, case: str
) -> None:
    """One forged /can message among real ones: refused before anything is written or sent.
    (python-can itself takes ``id`` 2**40 and ``dlc`` 100 with check=False, as a log is read.)"""
    bad = _with_can_message(can_log, tmp_path / "x.mcap", HOSTILE_FRAMES[case])
    out = tmp_path / "x.asc"
    for extra in (["--export", str(out)], ["--to-bus", "vcan0"]):
        r = hil("replay", str(bad), *extra)
        assert r.returncode == 6, (r.returncode, r.stderr[-2000:])
        assert "Traceback" not in r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert line.startswith(f"hil replay: error: {bad}: /can message 5:"), line
        assert r.stdout == ""
    assert not out.exists()


def test_the_copy_helper_keeps_a_replayable_log(can_log: Path, tmp_path: Path) -> None:
    same = _with_can_message(can_log, tmp_path / "same.mcap", {})
    r = hil("replay", str(same), "--export", str(tmp_path / "x.log"))
    assert r.returncode == 0, r.stderr
    assert read_log(same, can=True).messages("/can") == read_log(can_log, can=True).messages(
        "/can"
    )
