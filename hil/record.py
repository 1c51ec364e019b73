"""The hand-off from the control loop to everything that is not control.

The loop writes one fixed-width row of float64 per cycle into a ring in shared
memory and moves on: no allocation, no lock, no pickling, nothing that can
block. A consumer in another process (recorder, telemetry) turns rows into
messages. In real time a full ring drops the row and counts it; the loop never
waits. A lockstep loop has no deadline to keep, so it waits for the consumer to free a
row instead (:meth:`RecordRing.claim_wait`) and loses nothing.

Single producer, single consumer. The producer writes the row, then bumps the
write counter; the consumer reads rows below it, then bumps the read counter.
Each counter has one writer, and x86's store order makes the row visible
before the counter (the platform this runs on; documented, not hidden).
"""

from __future__ import annotations

import enum
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

from .errors import LogError
from .signals import start_helpers_deaf_to_hangup

_HEADER = 8  # int64 words: write count, read count, dropped, then spare
_WAIT_POLL_S = 0.0005


class LoopState(enum.IntEnum):
    """The loop's state as carried in each record's ``state`` field."""

    STARTING = 0
    RUNNING = 1
    FAULT = 2
    STOPPING = 3
    DRY_RUN = 4
    STOPPED = 5


@dataclass(frozen=True)
class RecordLayout:
    """Where each field of a cycle's record lives in a row (a contract with the sinks)."""

    n: int
    p: int
    #: The controller's declared state (``Controller.state_layout()``): (name, width) pairs.
    state: tuple[tuple[str, int], ...] = ()
    #: Feedback beyond position the drives measure (of :data:`FEEDBACK_FIELDS`, in that
    #: order), each ``n`` wide; NaN for a joint whose profile does not measure it.
    feedback: tuple[str, ...] = ()

    def fields(self) -> list[tuple[str, int]]:
        """``stamp_s``/``stamp_ns``: the host's wall clock when the cycle's SYNC was sent,
        whole seconds and nanoseconds apart (each exact in a float64), the record's log time."""
        n = self.n
        return [
            ("t", 1), ("cycle", 1), ("stamp_s", 1), ("stamp_ns", 1), ("q", n), ("q_d", n),
            ("u", n), ("tau", n), ("clamped", n), ("margin", n), *self.state,
            *((name, n) for name in self.feedback), ("lateness_us", 1),
            ("compute_us", 1), ("rx_wait_us", 1), ("missed", 1), ("stale", 1), ("state", 1),
        ]  # fmt: skip

    @property
    def offsets(self) -> dict[str, tuple[int, int]]:
        out, off = {}, 0
        for name, width in self.fields():
            out[name] = (off, width)
            off += width
        return out

    @property
    def width(self) -> int:
        return sum(w for _, w in self.fields())

    def unpack(self, row: Any) -> dict[str, Any]:
        """A row as a dict of floats / lists of floats (consumer side, allocates)."""
        d: dict[str, Any] = {}
        for name, (off, w) in self.offsets.items():
            if name in SCALAR_FIELDS:
                d[name] = float(row[off])
            else:
                d[name] = [float(v) for v in row[off : off + w]]
        return d


#: Optional per-joint feedback (``JointIO``'s names): joint velocity (rad/s), measured
#: torque (N m), drive temperature (°C).
FEEDBACK_FIELDS = ("dq", "tau_meas", "temp_c")

SCALAR_FIELDS = frozenset(
    {
        "t",
        "cycle",
        "stamp_s",
        "stamp_ns",
        "lateness_us",
        "compute_us",
        "rx_wait_us",
        "missed",
        "stale",
        "state",
    }
)


class RecordRing:
    """A shared-memory ring of ``capacity`` rows of ``layout.width`` float64."""

    #: Set by whoever runs the consumer: while it returns True a lockstep producer waits
    #: for a free row; None (no known reader) keeps drop-and-count.
    reader_alive: Callable[[], bool] | None = None

    def __init__(self, layout: RecordLayout, capacity: int = 4096, name: str | None = None) -> None:
        self.layout = layout
        self.capacity = capacity
        self.width = layout.width
        size = 8 * (_HEADER + capacity * self.width)
        self._owner = name is None
        if name is None:
            start_helpers_deaf_to_hangup()
            self.shm = shared_memory.SharedMemory(create=True, size=size)
        else:
            # Attached from a spawned child, which shares the owner's resource tracker: the
            # owner's unlink is the one that counts, so nothing to untrack here.
            self.shm = shared_memory.SharedMemory(name=name)
        buf = self.shm.buf
        assert buf is not None
        self._hdr: memoryview = buf[: 8 * _HEADER].cast("q")
        self.data: Any = buf[8 * _HEADER : size].cast("d")
        self._buf = buf
        self._pack_row = struct.Struct(f"={self.width}d").pack_into
        if self._owner:
            for i in range(_HEADER):
                self._hdr[i] = 0

    @property
    def name(self) -> str:
        return self.shm.name

    # ---------------------------------------------------------------- producer
    def claim(self) -> int:
        """Base index of the next free row, or -1 when full (the row is then dropped)."""
        w = self._hdr[0]
        if w - self._hdr[1] >= self.capacity:
            self._hdr[2] += 1
            return -1
        return (w % self.capacity) * self.width

    def claim_wait(self, timeout_s: float) -> int:
        """Lockstep's claim: wait for the reader to free a row rather than drop one.

        Gives up (:class:`LogError`) when the reader has exited, or has freed nothing for
        ``timeout_s`` (stopped): the run then ends instead of leaving holes in its log.
        """
        alive = self.reader_alive
        w = self._hdr[0]
        if alive is None or w - self._hdr[1] < self.capacity:
            return self.claim()
        read, since = self._hdr[1], time.monotonic()
        while w - self._hdr[1] >= self.capacity:
            time.sleep(_WAIT_POLL_S)
            now = time.monotonic()
            if self._hdr[1] != read:
                read, since = self._hdr[1], now
            elif not alive():
                raise LogError(
                    "lockstep: the telemetry process exited with the record ring full; the "
                    "run stops rather than leave cycles out of its log"
                )
            elif now - since > timeout_s:
                raise LogError(
                    f"lockstep: the telemetry process freed no record row for {timeout_s:g} s "
                    "(stopped?); the run stops rather than leave cycles out of its log "
                    "(log.lockstep_wait_s)"
                )
        return (w % self.capacity) * self.width

    def write(self, base: int, row: Any) -> None:
        """Row ``base`` (from :meth:`claim`) set to ``row``'s ``width`` numbers at once: one
        conversion in C, where storing them one by one costs a Python step each."""
        self._pack_row(self._buf, 8 * (_HEADER + base), *row)

    def publish(self) -> None:
        self._hdr[0] += 1

    @property
    def dropped(self) -> int:
        return int(self._hdr[2])

    @property
    def written(self) -> int:
        return int(self._hdr[0])

    # ---------------------------------------------------------------- consumer
    def available(self) -> int:
        return int(self._hdr[0] - self._hdr[1])

    def drain(self, limit: int | None = None) -> Iterator[Any]:
        """Yield each unread row (a view valid until the next iteration), then free them."""
        r = self._hdr[1]
        w = self._hdr[0]
        if limit is not None:
            w = min(w, r + limit)
        width = self.width
        while r < w:
            base = (r % self.capacity) * width
            yield self.data[base : base + width]
            r += 1
            self._hdr[1] = r

    def close(self) -> None:
        self._hdr.release()
        self.data.release()
        del self._buf
        self.shm.close()
        if self._owner:
            self.shm.unlink()
