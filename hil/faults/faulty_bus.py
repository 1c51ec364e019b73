"""A python-can bus that injects the frame faults of ``[faults]`` on the frames one side sends."""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import itertools
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can

from ..canids import RoleMap
from ..errors import ProtocolError
from ..protocols.default import Codec, FrameKind
from .table import CAN_ERR_BUSOFF, FaultConfig, InjectEvent

_INT32_MAX = (1 << 31) - 1

# ---------------------------------------------------------------------- the faulty bus


@dataclass
class FaultCounters:
    """What a :class:`FaultyBus` did (read after the run; plain ints)."""

    dropped: int = 0
    delayed: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    unknown_sent: int = 0
    babbled: int = 0
    starved: int = 0  # frames of this side that lost arbitration to the babbler
    error_frames: int = 0
    tx_failed: int = 0

    def summary(self) -> str:
        parts = [f"{k.replace('_', ' ')} {v}" for k, v in dataclasses.asdict(self).items() if v]
        return ", ".join(parts) or "nothing"


def _copy(msg: can.Message) -> can.Message:
    """A frame of our own: senders reuse their Message objects and rewrite ``data``."""
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
        is_fd=msg.is_fd,  # moteus' CAN-FD frames stay CAN-FD
        bitrate_switch=msg.bitrate_switch,
        dlc=len(msg.data),
        data=bytes(msg.data),
        check=False,
    )


class FaultyBus(can.BusABC):
    """A python-can bus that wraps ``bus`` and injects the frame faults of ``cfg``.

    ``side`` names the wrapped side ("host" or "sim") in events and seeds its own RNG
    (``random.Random(f"{seed}/{side}")``), so a run is reproducible. ``codec`` (the default
    protocol) tells frame kinds apart and lets the bus follow the cycle from the SYNC
    frames it sends or receives; without it every frame is "foreign" and the cycle is
    ``cycle_of()`` (the loop's, for a profile without SYNC), or stays -1 (rates then apply
    from the first frame, cycle triggers never fire).

    A receiver that installs ``handler`` (the inline lockstep drives on ``hil_inproc``)
    gets it installed on the wrapped bus, behind the cycle tracking and the injected
    frames. Delayed frames and the babbler are sent from threads of their own; the
    wrapped bus must be thread-safe for sending (python-can's ``virtual`` is).
    """

    def __init__(
        self,
        bus: can.BusABC,
        cfg: FaultConfig,
        codec: Codec | None = None,
        period_s: float = 0.0,
        side: str = "host",
        on_event: InjectEvent | None = None,
        cycle_of: Callable[[], int] | None = None,
        roles: RoleMap | None = None,
    ) -> None:
        self.inner = bus
        self._cycle_of = None if codec is not None else cycle_of
        self.cfg = cfg
        self.codec = codec
        self.roles = roles
        self.side = side
        self.on_event = on_event
        self.counters = FaultCounters()
        self.cycle = -1
        self._rng = random.Random(f"{cfg.seed}/{side}")
        kinds = set(cfg.frames)
        self._all = "all" in kinds
        self._kinds = kinds - {"all", "foreign"}
        self._foreign = "foreign" in kinds
        self._sync_id = codec.cfg.sync_id if codec is not None else None
        self._burst_at = cfg.burst_cycle(period_s)
        self._burst_left = cfg.drop_count
        self._tx_fail_left = cfg.tx_fail_count
        self._fired: set[str] = set()
        self._lock = threading.RLock()
        self._rx: deque[can.Message] = deque()
        self._held: can.Message | None = None
        self._handler: Callable[[can.Message], None] | None = None
        self._closing = threading.Event()
        self._babbling = threading.Event()
        self._babbler: threading.Thread | None = None
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._delay_seq = itertools.count()
        self._delivering = False  # a held frame popped, not yet on the wire
        self._delay_cv = threading.Condition()
        self._delayer: threading.Thread | None = None
        super().__init__(channel=str(getattr(bus, "channel_info", side)))
        self.channel_info = f"fault injection ({side}) over {bus.channel_info}"

    # ------------------------------------------------------------------ bookkeeping
    def _fire(self, code: str, text: str) -> None:
        """Announce an injection once per code, at the cycle it first acts."""
        if code in self._fired:
            return
        self._fired.add(code)
        if self.on_event is not None:
            self.on_event(self.cycle, f"inject_{code}", f"{self.side} bus: {text}")

    def _kind(self, msg: can.Message) -> str | None:
        """The frame's kind (the default protocol's) or role (another profile's)."""
        if self.roles is not None:
            return self.roles.role(msg)
        if self.codec is None or msg.is_error_frame:
            return None
        try:
            return self.codec.node_of(msg.arbitration_id)[0].value
        except ProtocolError:
            return None

    def _affected(self, kind: str | None) -> bool:
        if self._all:
            return True
        return self._foreign if kind is None else kind in self._kinds

    def _in_window(self) -> bool:
        c, cfg = self.cycle, self.cfg
        return c >= cfg.from_cycle and (cfg.until_cycle == -1 or c <= cfg.until_cycle)

    def _observe(self, msg: can.Message) -> None:
        """Follow the cycle from SYNC frames (or ``cycle_of``); fire the cycle triggers."""
        if self._cycle_of is not None:
            c = self._cycle_of()
            if c != self.cycle:
                self.cycle = c
                self._on_cycle(c)
            return
        if (
            msg.arbitration_id == self._sync_id
            and not msg.is_error_frame
            and not msg.is_extended_id
            and len(msg.data) == 4
        ):
            c = int.from_bytes(msg.data, "little")
            if c != self.cycle:
                self.cycle = c
                self._on_cycle(c)

    def _on_cycle(self, c: int) -> None:
        cfg = self.cfg
        due = cfg.error_frame_at_cycle != -1 and c >= cfg.error_frame_at_cycle
        if due and "error_frame" not in self._fired:
            cls = cfg.error_frame_class
            what = "bus-off" if cls & CAN_ERR_BUSOFF else "no bus-off"
            self._fire("error_frame", f"CAN error frame, class {cls:#x} ({what})")
            self.counters.error_frames += 1
            self._rx.append(
                can.Message(
                    arbitration_id=cls,
                    is_error_frame=True,
                    is_extended_id=True,
                    dlc=8,
                    data=bytes(8),
                    check=False,
                )
            )
        if cfg.babble_at_cycle != -1 and c >= cfg.babble_at_cycle and self._babbler is None:
            self._fire(
                "babble",
                f"babbling node on id {cfg.babble_id:#05x}: {cfg.babble_frames} frames "
                f"within {cfg.babble_s:g} s"
                + (", lower-priority frames starve" if cfg.babble_starves else ""),
            )
            self._babbling.set()
            self._babbler = threading.Thread(target=self._babble, name="fault-babbler", daemon=True)
            self._babbler.start()

    # ------------------------------------------------------------------ receive
    @property
    def handler(self) -> Callable[[can.Message], None] | None:
        return self._handler

    @handler.setter
    def handler(self, fn: Callable[[can.Message], None] | None) -> None:
        self._handler = fn
        inner: Any = self.inner
        inner.handler = None if fn is None else self._on_frame

    def _on_frame(self, msg: can.Message) -> None:
        self._observe(msg)
        h = self._handler
        if h is None:
            return
        while self._rx:
            h(self._rx.popleft())
        h(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._rx.popleft(), False
        msg = self.inner.recv(timeout)
        if msg is not None:
            self._observe(msg)
        return msg, False

    # ------------------------------------------------------------------ send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._observe(msg)
        with self._lock:
            out = self._plan(msg)
        if out and self._behind_delayed(out):
            return
        for m in out:
            self.inner.send(m, timeout)

    def _plan(self, msg: can.Message) -> list[can.Message]:
        """The frames that go on the wire now for ``msg`` (may raise a send failure)."""
        cfg, c = self.cfg, self.counters
        if cfg.tx_fail_count and self.cycle >= cfg.tx_fail_at_cycle and self._tx_fail_left > 0:
            self._tx_fail_left -= 1
            c.tx_failed += 1
            self._fire("tx_fail", f"{cfg.tx_fail_count} sends fail")
            raise can.CanOperationError("injected send failure (transmit buffer full)")
        if cfg.babble_starves and self._babbling.is_set() and msg.arbitration_id > cfg.babble_id:
            c.starved += 1
            return []  # lost arbitration to the babbler for as long as it babbles
        held, self._held = self._held, None
        out: list[can.Message] = []
        kind = self._kind(msg)
        if not self._affected(kind):
            out.append(msg)
        else:
            out += self._faulty(msg, kind)
        if held is not None:
            out.append(held)  # the swapped frame goes right after the one that overtook it
        return out

    def _faulty(self, msg: can.Message, kind: str | None) -> list[can.Message]:
        cfg, c, rng = self.cfg, self.counters, self._rng
        if self._burst_at != -1 and self.cycle >= self._burst_at and self._burst_left > 0:
            self._burst_left -= 1
            c.dropped += 1
            self._fire("drop_burst", f"dropping {cfg.drop_count} frames from cycle {self.cycle}")
            return []
        if not self._in_window():
            return [msg]
        if cfg.drop_rate and rng.random() < cfg.drop_rate:
            c.dropped += 1
            self._fire("drop", f"dropping frames at random (rate {cfg.drop_rate:g})")
            return []
        if cfg.corrupt_rate and rng.random() < cfg.corrupt_rate:
            bad = self._corrupt(msg, kind)
            if bad is not None:
                c.corrupted += 1
                self._fire("corrupt", f"corrupting payloads ({cfg.corrupt})")
                msg = bad
        out = [msg]
        if cfg.unknown_id_rate and rng.random() < cfg.unknown_id_rate:
            c.unknown_sent += 1
            self._fire("unknown_id", f"sending frames with unknown id {cfg.unknown_id:#05x}")
            out.append(
                can.Message(arbitration_id=cfg.unknown_id, data=b"\xde\xad", is_extended_id=False)
            )
        if cfg.duplicate_rate and rng.random() < cfg.duplicate_rate:
            c.duplicated += 1
            self._fire("duplicate", f"duplicating frames (rate {cfg.duplicate_rate:g})")
            out.insert(1, msg)
        if cfg.reorder_rate and rng.random() < cfg.reorder_rate:
            c.reordered += 1
            self._fire("reorder", f"swapping adjacent frames (rate {cfg.reorder_rate:g})")
            self._held = _copy(out[0])
            out = out[1:]
        if cfg.delay_s and out:
            c.delayed += len(out)
            self._fire("delay", f"delaying frames by {cfg.delay_s * 1e3:g} ms")
            self._delay([_copy(m) for m in out])
            return []
        return out

    def _corrupt(self, msg: can.Message, kind: str | None) -> can.Message | None:
        mode = self.cfg.corrupt
        data = bytearray(msg.data)
        if mode == "length":
            data = data[:-1] if len(data) > 1 else data + b"\x00"
        elif kind == FrameKind.STATE.value and self.codec is not None and len(data) == 8:
            counts = int.from_bytes(data[0:4], "little", signed=True)
            if mode == "range":
                counts = _INT32_MAX
            elif mode == "jump":
                counts += self.codec.cfg.counts_per_rev // 8  # 45 degrees in one sample
                counts = (counts + (1 << 31)) % (1 << 32) - (1 << 31)
            else:  # "state": a drive state byte no drive sends
                data[6] = 0xEE
            data[0:4] = counts.to_bytes(4, "little", signed=True)
        else:
            return None
        bad = _copy(msg)
        bad.data = data
        bad.dlc = len(data)
        return bad

    # ------------------------------------------------------------------ threads
    def _delay(self, msgs: Sequence[can.Message]) -> None:
        due = time.monotonic() + self.cfg.delay_s
        with self._delay_cv:
            for m in msgs:
                heapq.heappush(self._delayed, (due, next(self._delay_seq), m))
            if self._delayer is None:
                self._delayer = threading.Thread(
                    target=self._deliver_delayed, name="fault-delay", daemon=True
                )
                self._delayer.start()
            self._delay_cv.notify()

    def _behind_delayed(self, msgs: Sequence[can.Message]) -> bool:
        """Frames sent while earlier ones are held wait behind them (a bridge's queue, a
        drive held up: what one node sends stays in order), so that a delay that ends
        does not let the next frames overtake the last held ones."""
        with self._delay_cv:
            if not self._delayed and not self._delivering:
                return False
            due = max((d for d, _, _ in self._delayed), default=0.0)
            for m in msgs:
                heapq.heappush(self._delayed, (due, next(self._delay_seq), _copy(m)))
            self._delay_cv.notify()
        return True

    def _deliver_delayed(self) -> None:
        cv = self._delay_cv
        while True:
            with cv:
                while not self._closing.is_set() and (
                    not self._delayed or self._delayed[0][0] > time.monotonic()
                ):
                    wait = self._delayed[0][0] - time.monotonic() if self._delayed else None
                    cv.wait(wait)
                if self._closing.is_set():
                    return
                _, _, msg = heapq.heappop(self._delayed)
                self._delivering = True  # until sent: a frame sent meanwhile goes behind it
            try:
                with contextlib.suppress(can.CanError, OSError):  # the bus is going away
                    self.inner.send(msg, 0.01)
            finally:
                with cv:
                    self._delivering = False

    def _babble(self) -> None:
        cfg = self.cfg
        msg = can.Message(
            arbitration_id=cfg.babble_id, data=b"\xba\xbb\x1e" + bytes(5), is_extended_id=False
        )
        t0 = time.monotonic()
        sent = 0
        try:
            while sent < cfg.babble_frames and not self._closing.is_set():
                elapsed = time.monotonic() - t0
                if elapsed >= cfg.babble_s:
                    break
                due = min(cfg.babble_frames, int(cfg.babble_frames * elapsed / cfg.babble_s) + 1)
                while sent < due:
                    self.inner.send(msg, 0.01)
                    sent += 1
                time.sleep(0.0005)
        except (can.CanError, OSError):
            pass
        finally:
            self.counters.babbled = sent
            self._babbling.clear()

    def shutdown(self) -> None:
        """Stop the threads (frames still held are lost), then shut the wrapped bus down."""
        if self._is_shutdown:
            return
        if self.on_event is not None:
            self.on_event(
                self.cycle, "inject_summary", f"{self.side} bus: {self.counters.summary()}"
            )
        self._closing.set()
        with self._delay_cv:
            self._delay_cv.notify_all()
        for th in (self._babbler, self._delayer):
            if th is not None:
                th.join(2.0)
        self._babbling.clear()
        super().shutdown()
        self.inner.shutdown()
