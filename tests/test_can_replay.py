"""`hil replay --export` and `--to-bus`: the log's /can frames through python-can."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import pytest
from can_helpers import demo_config as demo_config_of

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.node import SimNode
from firmware_sim.plant import Arm2DofPlant
from hil.errors import BusError
from hil.protocols.default import Codec, WireConfig
from hil.protocols.drive_states import DriveState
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
    """Both directions onto a bus where nothing answers (the listener only listens)."""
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
        log = read_log(can_log, can=True)
        sent = to_bus(log, "replay-to-bus", "virtual", host_frames=True, listen_s=0.5)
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


#: Not a frame of the default protocol (an extended id): the twin counts it foreign.
SENTINEL = 0x1FFFFFFF


class _Gate:
    """Lets every frame through to the twin and notes the sentinel's arrival."""

    def __init__(self) -> None:
        self.sentinel = threading.Event()

    def admit(self, msg: can.Message) -> bool:
        if msg.arbitration_id == SENTINEL:
            self.sentinel.set()
        return True


def handled_all(node: SimNode, channel: str) -> None:
    """Wait until the twin has handled every frame sent before now (a virtual bus keeps
    their order: the sentinel sent last is handled last)."""
    node.gate.sentinel.clear()
    with can.Bus(interface="virtual", channel=channel) as bus:
        bus.send(can.Message(arbitration_id=SENTINEL, is_extended_id=True))
    assert node.gate.sentinel.wait(30)


@contextmanager
def twin_drives(channel: str) -> Iterator[tuple[SimNode, set[DriveState]]]:
    """The demo's simulated drives (real time, their own thread) on ``channel``, the arm at
    rest, and every drive state they pass through (watched from another thread)."""
    cfg = demo_config_of()
    plant = Arm2DofPlant(cfg.robot.plant, cfg.robot.torque_bounds)
    bus = can.Bus(interface="virtual", channel=channel)
    timing = NodeTiming(cfg.run.period_s, TimeMode.REALTIME, 30.0, 0.02, heartbeat_period_s=0.05)
    node = SimNode(bus, Codec(WireConfig()), plant, timing)
    node.gate = _Gate()
    seen: set[DriveState] = set()
    done = threading.Event()

    def watch() -> None:
        while not done.wait(0.001):
            seen.update(d.state for d in node.drives)

    threads = [node.start_thread(), threading.Thread(target=watch)]
    threads[1].start()
    try:
        yield node, seen
    finally:
        done.set()
        node.stop()
        for t in threads:
            t.join(5)
        bus.shutdown()


def test_to_bus_plays_only_what_the_drives_sent(can_log: Path) -> None:
    """By default the host's frames (SYNC, ENABLE, limits, torques) stay in the log: drives
    on the bus played onto receive none of them, never enable, and the arm gets no torque."""
    logged = read_log(can_log, can=True).messages("/can")
    drives_sent = [m for m in logged if m["dir"] == "rx" and not m["error"]]
    assert drives_sent and len(drives_sent) < len(logged)
    with twin_drives("replay-drives-only") as (node, seen):
        sent = to_bus(read_log(can_log, can=True), "replay-drives-only", "virtual")
        handled_all(node, "replay-drives-only")
    assert sent == len(drives_sent)
    assert node.counters.syncs == 0
    assert seen == {DriveState.DISABLED} and node.plant.tau == [0.0, 0.0]


def test_host_frames_are_refused_where_a_drive_is_heard(can_log: Path) -> None:
    refused = pytest.raises(BusError, match=r"heard within 0\.5 s: drives answer on this bus")
    with twin_drives("replay-heard") as (node, seen), refused:
        to_bus(read_log(can_log, can=True), "replay-heard", "virtual", host_frames=True,
               listen_s=0.5)  # fmt: skip
    assert node.counters.syncs == 0 and seen == {DriveState.DISABLED}


def test_drives_may_move_plays_the_host_frames_and_the_drives_obey(can_log: Path) -> None:
    """What the danger flag's name says: the log's ENABLE and torques reach the drives."""
    log = read_log(can_log, can=True)
    with twin_drives("replay-may-move") as (node, seen):
        sent = to_bus(log, "replay-may-move", "virtual", host_frames=True, drives_may_move=True)
        handled_all(node, "replay-may-move")
    assert sent == sum(not m["error"] for m in log.messages("/can"))
    assert node.counters.syncs > 0 and DriveState.ENABLED in seen


def test_the_cli_refuses_host_frames_onto_answering_drives_in_one_line(
    can_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hil.cli import main

    with twin_drives("replay-cli") as (node, seen):
        rc = main(["replay", str(can_log), "--to-bus", "replay-cli", "--interface", "virtual",
                   "--include-host-frames"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 3, err
    (line,) = err.strip().splitlines()
    assert "drives answer on this bus" in line and "--drives-may-move" in line
    assert node.counters.syncs == 0 and seen == {DriveState.DISABLED}


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--include-host-frames"], "--include-host-frames apply to --to-bus only"),
        (["--to-bus", "x", "--drives-may-move"], "--drives-may-move applies to"),
    ],
)
def test_host_frame_options_out_of_place_are_one_line(
    can_log: Path, extra: list[str], says: str
) -> None:
    r = hil("replay", str(can_log), *extra)
    assert r.returncode == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1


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
    assert read_log(same, can=True).messages("/can") == read_log(can_log, can=True).messages("/can")
