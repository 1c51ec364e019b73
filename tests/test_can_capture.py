"""Raw CAN frames in the log (``/can``), and the last cycle's frames after DISABLE."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest
from can_helpers import init_demo

from hil.canlog import RX, CaptureBus, FrameRing, capture_on, frame_dict
from hil.protocols.default import Codec, Command, DriveCommand, TorqueCommand, WireConfig
from hil.telemetry.mcap_io import read_log

ROOT = Path(__file__).resolve().parent.parent


def demo_config(tmp_path: Path, can_frames: str = "on") -> Path:
    """The shipped demo config, editable, with ``[log] can_frames`` set."""
    cfg = init_demo(tmp_path)
    cfg.write_text(cfg.read_text() + f'\ncan_frames = "{can_frames}"\n')
    return cfg


def run_demo(
    cfg: Path, out: Path, *extra: str, lockstep: bool = True
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hil.cli", "demo", "--config", str(cfg),
         *(["--lockstep"] if lockstep else []), "--no-telemetry", "--out", str(out), *extra],
        capture_output=True, text=True, timeout=180, cwd=ROOT,
    )  # fmt: skip


def test_capture_default_is_on_for_real_buses_only() -> None:
    assert capture_on("auto", ["socketcan"])
    assert capture_on("auto", ["hil_inproc", "socketcan"])
    assert not capture_on("auto", ["virtual"])
    assert not capture_on("auto", ["hil_inproc", "virtual"])
    assert capture_on("on", ["virtual"]) and not capture_on("off", ["socketcan"])


def test_a_full_ring_drops_and_counts_and_the_rest_comes_out_in_order() -> None:
    ring = FrameRing(256)
    try:
        sent = [
            can.Message(arbitration_id=0x100 + k, data=bytes([k % 256] * (k % 9)),
                        is_extended_id=k % 3 == 0)
            for k in range(300)
        ]  # fmt: skip
        for k, m in enumerate(sent):
            ring.put(1000.0 + k, m, RX if k % 2 else 0, k % 4)
        assert ring.dropped == 300 - 256
        got = list(ring.drain())
        assert [g[1] for g in got] == [0x100 + k for k in range(256)]
        for k, (stamp, arb, flags, dlc, length, bus, data) in enumerate(got):
            d = frame_dict((stamp, arb, flags, dlc, length, bus, data), 0)
            assert d["t"] == 1000.0 + k and d["bus"] == k % 4
            assert d["dir"] == ("rx" if k % 2 else "tx") and d["extended"] == (k % 3 == 0)
            assert bytes.fromhex(d["data"]) == bytes(sent[k].data) and d["dlc"] == sent[k].dlc
        ring.put(5.0, sent[0], 0, 0)  # drained rows are free again
        assert len(list(ring.drain())) == 1 and ring.dropped == 44
    finally:
        ring.close()


def test_capture_bus_records_what_is_sent_and_received() -> None:
    ring = FrameRing(1024)
    a = CaptureBus(can.Bus(interface="virtual", channel="cap-test"), ring, 1)
    b = can.Bus(interface="virtual", channel="cap-test")
    try:
        a.send(can.Message(arbitration_id=0x10, data=b"\x01\x02", is_extended_id=False))
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"\xff" * 8))
        assert a.recv(1.0) is not None
        got = [frame_dict(f, 0) for f in ring.drain()]
        assert [(g["dir"], g["id"], g["extended"], g["data"], g["bus"]) for g in got] == [
            ("tx", 0x10, False, "0102", 1),
            ("rx", 0x1ABCDE, True, "ff" * 8, 1),
        ]
    finally:
        a.shutdown()
        b.shutdown()
        ring.close()


def test_the_zero_torques_sent_before_disable_are_in_the_log(tmp_path: Path) -> None:
    """A node that dies latches FEEDBACK_LOST; the loop's last cycle sends zero torques, then
    disables the drives. That cycle is in /control (failed once: the last /control row was
    the cycle before it), and its zero set-points are in /can just before the DISABLE
    command: the last each drive got."""
    cfg = demo_config(tmp_path)
    out = tmp_path / "run.mcap"
    r = run_demo(cfg, out, "--duration", "3", "--inject", "node_dies=1.5s")
    assert r.returncode == 4, r.stderr
    log = read_log(out, can=True)
    disabled = [e for e in log.messages("/events") if e["code"] == "drives_disabled"]
    assert len(disabled) == 1
    last = log.messages("/control")[-1]
    assert last["t"] == disabled[0]["t"]
    assert last["tau"] == [0.0, 0.0]
    codec = Codec(WireConfig(node_ids=(1, 2)))
    disable_id, disable_data = codec.encode(DriveCommand(Command.DISABLE, 0))
    tx = [m for m in log.messages("/can") if m["dir"] == "tx"]
    first_disable = next(
        k for k, m in enumerate(tx)
        if m["id"] == disable_id and bytes.fromhex(m["data"]) == disable_data
    )  # fmt: skip
    before = [codec.decode(m["id"], bytes.fromhex(m["data"])) for m in tx[:first_disable]]
    torques = [m for m in before if isinstance(m, TorqueCommand)][-2:]
    assert sorted(m.node for m in torques) == [1, 2]
    assert all(m.raw == 0 and m.cycle == last["cycle"] & 0xFFFF for m in torques)


def test_in_process_demo_records_no_can_by_default(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    r = run_demo(demo_config(tmp_path, "auto"), out, "--duration", "0.2")
    assert r.returncode == 0, r.stderr
    log = read_log(out, can=True)
    assert log.messages("/can") == [] and "can" not in log.metadata


@pytest.mark.parametrize("field", ["data", "dir"])
def test_a_hostile_can_message_is_refused(tmp_path: Path, field: str) -> None:
    from hil.telemetry.messages import check_message

    good = frame_dict((1.0, 0x10, 0, 2, 2, 0, b"\x01\x02"), 0)
    assert check_message("/can", good) is None
    bad = dict(good, **{field: 3})
    assert check_message("/can", bad) == f"{field!r} is not a string"
    assert json.dumps(good)


def test_replay_warns_of_frames_the_ring_dropped() -> None:
    from hil.telemetry.mcap_io import LogData
    from hil.telemetry.replay import _notes

    log = LogData(Path("run.mcap"), metadata={"can": {"dropped": "3"}}, complete=True)
    assert _notes(log) == [
        "warning: run.mcap: /can lacks 3 frames the full capture ring dropped (log.can_ring)"
    ]
    assert (
        _notes(LogData(Path("run.mcap"), metadata={"can": {"dropped": "0"}}, complete=True)) == []
    )
