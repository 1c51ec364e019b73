"""Smoke test of the vcan stage: real SocketCAN traffic on vcan0.

Two separate python processes talk over python-can's socketcan interface,
candump records the traffic, and can-utils' cansend injects a frame that
python-can receives.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

pytestmark = pytest.mark.vcan

TIMEOUT = float(os.environ.get("VCAN_TEST_TIMEOUT", "120"))
SYNC_ID = 0x1FFFFFFF  # the candump fixture's sync frames

# 100 frames: standard and extended ids, every length from 0 to 8 bytes.
FRAMES = [
    {
        "id": (0x1ABCD000 + i) if i % 3 == 0 else (0x100 + i),
        "ext": i % 3 == 0,
        "data": bytes((i + k) & 0xFF for k in range(i % 9)).hex(),
    }
    for i in range(100)
]

RECEIVER = r"""
import json, sys, time
import can
n, timeout, channel = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
with can.Bus(interface="socketcan", channel=channel) as bus:
    print("READY", flush=True)
    got, deadline = 0, time.monotonic() + timeout
    while got < n and time.monotonic() < deadline:
        msg = bus.recv(timeout=1.0)
        if msg is None or (msg.is_extended_id and msg.arbitration_id == 0x1FFFFFFF):
            continue
        print(json.dumps({"id": msg.arbitration_id, "ext": msg.is_extended_id,
                          "data": bytes(msg.data).hex()}), flush=True)
        got += 1
"""

SENDER = r"""
import json, sys
import can
frames, channel = json.loads(sys.argv[1]), sys.argv[2]
with can.Bus(interface="socketcan", channel=channel) as bus:
    print("READY", flush=True)
    assert sys.stdin.readline().strip() == "GO"
    for f in frames:
        bus.send(can.Message(arbitration_id=f["id"], is_extended_id=f["ext"],
                             data=bytes.fromhex(f["data"])), timeout=5.0)
print("SENT", len(frames), flush=True)
"""


def _as_tuples(frames):
    return [(f["id"], f["ext"], f["data"]) for f in frames]


def test_two_processes_exchange_frames(vcan_channel, candump):
    # Both processes start at once (importing python-can takes seconds in the
    # emulated VM); the sender sends only once the receiver's bus is open.
    receiver = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, str(len(FRAMES)), str(TIMEOUT), vcan_channel],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sender = subprocess.Popen(
        [sys.executable, "-c", SENDER, json.dumps(FRAMES), vcan_channel],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # Watchdog: a hung child must not hang the stage.
    watchdog = threading.Timer(3 * TIMEOUT, lambda: (receiver.kill(), sender.kill()))
    watchdog.start()
    try:
        for name, proc in (("receiver", receiver), ("sender", sender)):
            ready = proc.stdout.readline()  # blocks until its bus is open
            assert ready.strip() == "READY", f"{name} did not start: {ready!r} {proc.stderr.read()}"
        sent_out, sent_err = sender.communicate("GO\n", timeout=TIMEOUT)
        assert sender.returncode == 0, sent_err
        assert sent_out.split() == ["SENT", str(len(FRAMES))]
        out, err = receiver.communicate(timeout=TIMEOUT + 30)
    finally:
        watchdog.cancel()
        for proc in (receiver, sender):
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert receiver.returncode == 0, err
    received = [json.loads(line) for line in out.splitlines()]
    assert _as_tuples(received) == _as_tuples(FRAMES)

    log = candump.stop()
    assert log.exists()
    logged = candump.frames()
    assert {f.channel for f in logged} == {vcan_channel}
    as_logged = [(f.arbitration_id, f.is_extended_id, f.data.hex()) for f in logged]
    assert as_logged == _as_tuples(FRAMES)
    stamps = [f.timestamp for f in logged]
    assert stamps == sorted(stamps)
    assert abs(stamps[-1] - time.time()) < 3600  # real wall-clock timestamps


def test_cansend_frame_reaches_python_can(vcan_channel, candump, cansend):
    import can

    with can.Bus(interface="socketcan", channel=vcan_channel) as bus:
        cansend("123#DEADBEEF")
        deadline = time.monotonic() + TIMEOUT
        msg = None
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=1.0)
            if msg is not None and not (msg.is_extended_id and msg.arbitration_id == SYNC_ID):
                break
            msg = None
    assert msg is not None, "python-can received nothing from cansend"
    assert msg.arbitration_id == 0x123
    assert not msg.is_extended_id
    assert bytes(msg.data) == bytes.fromhex("DEADBEEF")
    assert msg.channel == vcan_channel

    candump.stop()
    logged = candump.frames()
    assert [(f.arbitration_id, f.is_extended_id, f.data) for f in logged] == [
        (0x123, False, bytes.fromhex("DEADBEEF"))
    ]
