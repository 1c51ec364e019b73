"""The in-process bus: python-can semantics (copies, filters, blocking receive) on a lean path."""

from __future__ import annotations

import threading
import time

import can
import pytest

from hil.inproc import InProcBus


@pytest.fixture
def pair():
    channel = f"test-inproc-{time.monotonic_ns()}"
    a = can.Bus(interface="hil_inproc", channel=channel)
    b = can.Bus(interface="hil_inproc", channel=channel)
    yield a, b
    a.shutdown()
    b.shutdown()


def test_a_received_copy_sets_every_slot_python_can_declares(pair):
    # The bus builds a receiver's copy slot by slot: a slot added by a python-can upgrade
    # and left unset would raise on access, so every declared slot must be readable.
    a, b = pair
    msg = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False, dlc=3)
    before = time.time()
    a.send(msg)
    c = b.recv(0.1)
    assert c is not None
    for slot in can.Message.__slots__:
        if slot != "__weakref__":
            getattr(c, slot)
    ref = can.Message(
        arbitration_id=0x123,
        data=b"\x01\x02\x03",
        is_extended_id=False,
        channel=a.channel_id,
        is_rx=True,
    )
    assert c.equals(ref, timestamp_delta=None)
    assert before <= c.timestamp <= time.time()
    msg.data[0] = 0xFF  # the sender reuses its Message: the receiver's copy must not change
    assert c.data[0] == 0x01


def test_every_peer_receives_its_own_copy_and_the_sender_none(pair):
    a, b = pair
    c = can.Bus(interface="hil_inproc", channel=a.channel_id)
    try:
        msg = can.Message(arbitration_id=0x80, data=b"\x00\x00\x00\x07", is_extended_id=False)
        a.send(msg)
        rb, rc = b.recv(0.1), c.recv(0.1)
        assert rb is not None and rc is not None and rb is not rc
        assert rb.is_rx and bytes(rb.data) == b"\x00\x00\x00\x07"
        assert a.recv(0.0) is None
    finally:
        c.shutdown()
    a.send(msg)  # the closed peer is gone from the channel: b alone receives
    assert b.recv(0.1) is not None


def test_filters_apply_on_the_fast_path(pair):
    a, b = pair
    b.set_filters([{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    a.send(can.Message(arbitration_id=0x200, is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    got = b.recv(0.1)
    assert got is not None and got.arbitration_id == 0x100


def test_a_blocked_receiver_wakes_on_a_frame_from_another_thread(pair):
    a, b = pair
    got: list[can.Message | None] = []
    th = threading.Thread(target=lambda: got.append(b.recv(5.0)))
    th.start()
    time.sleep(0.05)  # let it block first: the notify path, not the queued one
    a.send(can.Message(arbitration_id=0x42, is_extended_id=False))
    th.join(5.0)
    assert got and got[0] is not None and got[0].arbitration_id == 0x42


def test_receive_times_out_with_none(pair):
    _, b = pair
    t0 = time.monotonic()
    assert b.recv(0.02) is None
    assert time.monotonic() - t0 >= 0.015


def test_send_after_shutdown_raises():
    bus = InProcBus(channel=f"test-inproc-closed-{time.monotonic_ns()}")
    bus.shutdown()
    with pytest.raises(can.CanOperationError):
        bus.send(can.Message(arbitration_id=1))
