"""Every CAN frame the host sends and receives, into the log without slowing the loop.

:class:`CaptureBus` wraps a host bus: each ``send`` and ``recv`` packs (host time, id,
flags, dlc, data) into a fixed 80-byte slot of a :class:`FrameRing` in shared memory and
returns. The telemetry process drains the ring into the log's ``/can`` channel. A full
ring drops the frame and counts it (reported in the run summary and the log's
metadata); the loop never waits and nothing but a small ``bytes`` is allocated per frame.
A lock (held for one ``pack_into``, never across I/O) keeps the ring single-producer when
a second thread also uses the bus (canopen's SDO notifier at start-up).

Capture is on by default for real buses and off for in-process ones (``virtual``,
``hil_inproc``: simulated drives, nothing on a wire); ``[log] can_frames`` decides.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from multiprocessing import shared_memory
from typing import Any

import can

from .signals import start_helpers_deaf_to_hangup

#: One frame's slot: host time (s, the epoch), id, flags, dlc, data length, bus index, data.
SLOT = struct.Struct("<dIBBBB64s")
_HEADER = 3  # int64 words: written, read, dropped
EXTENDED, REMOTE, ERROR, FD, BRS, ESI, RX = (1 << i for i in range(7))
#: A drained slot: (stamp, id, flags, dlc, length, bus, data).
Frame = tuple[float, int, int, int, int, int, bytes]
#: Buses with no wire behind them: capture is off there unless asked for.
IN_PROCESS = frozenset({"virtual", "hil_inproc"})


def capture_on(setting: str, interfaces: list[str]) -> bool:
    """``[log] can_frames``: "on", "off", or "auto" (on unless every bus is in-process)."""
    if setting == "auto":
        return any(i not in IN_PROCESS for i in interfaces)
    return setting == "on"


class FrameRing:
    """A single-producer, single-consumer ring of ``capacity`` frame slots in shared memory."""

    def __init__(self, capacity: int, name: str | None = None) -> None:
        self.capacity = capacity
        size = 8 * _HEADER + capacity * SLOT.size
        self._owner = name is None
        if self._owner:
            start_helpers_deaf_to_hangup()
        self.shm = shared_memory.SharedMemory(create=self._owner, size=size, name=name)
        buf = self.shm.buf
        assert buf is not None
        self._hdr: memoryview = buf[: 8 * _HEADER].cast("q")
        self.buf: memoryview = buf[8 * _HEADER : size]
        if self._owner:
            for i in range(_HEADER):
                self._hdr[i] = 0
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return self.shm.name

    def put(self, stamp: float, msg: can.Message, flags: int, bus: int) -> None:
        """Append one frame, or count it dropped when the ring is full; never waits."""
        hdr = self._hdr
        with self._lock:
            w = hdr[0]
            if w - hdr[1] >= self.capacity:
                hdr[2] += 1
                return
            data = msg.data
            SLOT.pack_into(
                self.buf,
                (w % self.capacity) * SLOT.size,
                stamp,
                msg.arbitration_id,
                flags
                | (EXTENDED if msg.is_extended_id else 0)
                | (REMOTE if msg.is_remote_frame else 0)
                | (ERROR if msg.is_error_frame else 0)
                | (FD if msg.is_fd else 0)
                | (BRS if msg.bitrate_switch else 0)
                | (ESI if msg.error_state_indicator else 0),
                msg.dlc,
                len(data),
                bus,
                bytes(data),
            )
            hdr[0] = w + 1

    @property
    def dropped(self) -> int:
        return int(self._hdr[2])

    def drain(self) -> Iterator[Frame]:
        """Each unread frame as (stamp, id, flags, dlc, length, bus, data), then freed."""
        r, w = self._hdr[1], self._hdr[0]
        while r < w:
            stamp, arb, flags, dlc, length, bus, data = SLOT.unpack_from(
                self.buf, (r % self.capacity) * SLOT.size
            )
            r += 1
            self._hdr[1] = r
            yield stamp, arb, flags, dlc, length, bus, data[:length]

    def close(self) -> None:
        self._hdr.release()
        self.buf.release()
        self.shm.close()
        if self._owner:
            self.shm.unlink()


class CaptureBus(can.BusABC):
    """``inner`` with every frame sent or received copied into ``ring`` (bus ``index``).

    A received frame keeps its own timestamp when it is on the host clock (SocketCAN's
    kernel stamp, python-can's virtual buses); a device clock far from it is replaced by
    the host's time of reading. A frame whose send raised was not sent: not captured.
    """

    def __init__(self, inner: can.BusABC, ring: FrameRing, index: int = 0) -> None:
        self.inner = inner
        self.ring = ring
        self.index = index
        super().__init__(channel=getattr(inner, "channel_info", "capture"))
        self.channel_info = f"capture of {inner.channel_info}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)
        self.ring.put(time.time(), msg, 0, self.index)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.inner.recv(timeout)
        if msg is not None:
            now = time.time()
            ts = msg.timestamp
            self.ring.put(ts if abs(now - ts) < 1.0 else now, msg, RX, self.index)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False  # pragma: no cover - recv() is overridden

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()

    def __getattr__(self, name: str) -> Any:
        """What else the wrapped bus offers (``handler``, ``counters``...)."""
        if name == "inner":  # not set yet (during __init__)
            raise AttributeError(name)
        return getattr(self.inner, name)


def frame_message(m: dict[str, Any], start_ns: int) -> can.Message:
    """A ``/can`` message as python-can's Message, timestamp on the epoch (s)."""
    data = bytes.fromhex(m["data"])
    return can.Message(
        timestamp=start_ns / 1e9 + m["t"],
        arbitration_id=m["id"],
        is_extended_id=m["extended"],
        is_remote_frame=m["remote"],
        is_error_frame=m["error"],
        is_fd=m["fd"],
        bitrate_switch=m["brs"],
        error_state_indicator=m["esi"],
        dlc=m["dlc"],
        data=data,
        channel=m["bus"],
        is_rx=m["dir"] == "rx",
        check=False,
    )


def frame_dict(frame: Frame, start_ns: int) -> dict[str, Any]:
    """A drained slot as the ``/can`` message (:data:`hil.telemetry.messages.FIELDS`)."""
    stamp, arb, flags, dlc, _, bus, data = frame
    return {
        "t": stamp - start_ns / 1e9,
        "bus": bus,
        "dir": "rx" if flags & RX else "tx",
        "id": arb,
        "extended": bool(flags & EXTENDED),
        "remote": bool(flags & REMOTE),
        "error": bool(flags & ERROR),
        "fd": bool(flags & FD),
        "brs": bool(flags & BRS),
        "esi": bool(flags & ESI),
        "dlc": dlc,
        "data": data.hex(),
    }
