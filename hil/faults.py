"""Fault injection on the simulated rig: the ``[faults]`` table, a faulty CAN bus, the hooks.

Everything is off by default. :class:`FaultyBus` wraps any python-can bus (the host's,
the simulated drives', or both) and, for the frames that side sends, drops, delays,
duplicates, reorders or corrupts them, puts unknown ids and a babbling node on the wire,
and feeds error frames (bus-off) or send failures to the side it wraps. The simulated
drives' own faults (a drive faulting or rebooting, the node dying) are in
:mod:`firmware_sim.faults`; a second node on the bus (an impersonator, a second master)
is :mod:`hil.rogue`; the loop's (a stalled cycle, a non-finite controller state, a
stalled telemetry process, a full log disk) are installed by :class:`FaultInjector`,
which is what :func:`hil.rig.run` builds from ``cfg.faults``.

Triggers are control cycles (slot numbers: cycle ``k`` starts at ``t = k T_s``, in real
time and in lockstep alike); cycle 0 is start-up and is never disturbed. Each injection
announces itself once as an ``inject_<name>`` event (level ``warning``) in the loop's
event stream, so the log says what was injected and when; detection latency is the
latched fault's cycle minus that onset.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import itertools
import math
import os
import random
import resource
import signal
import threading
import time
import typing
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Literal

import can

from .bus import open_bus
from .canids import RoleMap
from .config import MAX_DURATION_S, load_section, require, tomllib
from .errors import ConfigError, ProtocolError
from .protocols.default import Codec, FrameKind
from .rogue import Attack, RogueNode, attacks_of
from .sample_faults import SampleFaults

if TYPE_CHECKING:
    from .controllers.base import Controller
    from .drives.base import JointIO
    from .loop import ControlLoop
    from .runconfig import RunConfig

#: Frame kinds a ``frames`` list may name; ``foreign`` is an id outside the protocol.
FRAME_KINDS = ("sync", "state", "torque", "heartbeat", "emcy", "command", "limit", "limit_ack",
               "request", "config", "foreign", "all")  # fmt: skip
#: CAN_ERR_BUSOFF in the class (id) of a SocketCAN error frame (linux/can/error.h).
CAN_ERR_BUSOFF = 0x40
_INT32_MAX = (1 << 31) - 1

#: (cycle, code, text) of an injection event.
InjectEvent = Callable[[int, str, str], None]


@dataclass(frozen=True)
class FaultConfig:
    """The ``[faults]`` table (all off by default); see docs/faults.md.

    Frame faults act on the frames the wrapped ``side`` sends ("host": SYNC, TORQUE,
    COMMAND, LIMIT; "sim": STATE, HEARTBEAT, EMCY, LIMIT_ACK) whose kind is in ``frames``,
    with the rates per such frame inside cycles ``[from_cycle, until_cycle]`` (-1: to the
    end). Every ``*_at_cycle`` trigger is -1 (off) or a cycle >= 1. On another drive
    profile ``frames`` names the roles its declared CAN ids carry (:data:`hil.canids.ROLES`:
    MIT's command is a torque, its reply a state; ODrive's RTR poll a request; CiA 402's
    SDOs config, …), by the loop's cycle; the second node's attacks and the payload
    corruptions other than ``length`` are the default protocol's.
    """

    seed: int = 0
    side: Literal["host", "sim", "both"] = "sim"
    frames: tuple[str, ...] = ("state", "torque")
    from_cycle: int = 1
    until_cycle: int = -1
    # frame faults
    drop_rate: float = 0.0
    drop_at_cycle: int = -1  # a burst: drop_count frames from this cycle on
    drop_at_s: float = -1.0  # the same burst, by time (cycle = round(t / T_s))
    drop_count: int = 0
    delay_s: float = 0.0  # every affected frame held this long (wall clock)
    duplicate_rate: float = 0.0
    reorder_rate: float = 0.0  # a frame held back and sent after the next one
    corrupt_rate: float = 0.0
    corrupt: Literal["length", "range", "jump", "state"] = "length"
    unknown_id_rate: float = 0.0  # after an affected frame, one with an unknown id
    unknown_id: int = 0x555
    # the bus
    babble_at_cycle: int = -1
    babble_id: int = 0x001
    babble_frames: int = 1000
    babble_s: float = 0.25
    babble_starves: bool = True  # frames of this side with a higher id lose arbitration
    error_frame_at_cycle: int = -1
    error_frame_class: int = CAN_ERR_BUSOFF
    tx_fail_at_cycle: int = -1
    tx_fail_count: int = 0
    # the simulated drives (firmware_sim.faults)
    drive_joint: int = 1
    drive_fault_at_cycle: int = -1
    drive_reboot_at_cycle: int = -1
    drive_reboot_cycles: int = 10  # SYNCs left unanswered while it boots
    node_dies_at_cycle: int = -1
    # the loop and its telemetry
    loop_stall_at_cycle: int = -1
    loop_stall_s: float = 0.0
    poison_at_cycle: int = -1
    poison: Literal["q_c", "phi_c", "theta_hat", "vartheta"] = "phi_c"
    poison_value: Literal["nan", "inf", "-inf"] = "nan"
    telemetry_stall_at_cycle: int = -1
    telemetry_stall_s: float = 1.0
    log_full_at_cycle: int = -1
    # late and missed samples, drawn per cycle from (seed, sample_stream) as `hil certify`
    # draws its run sample_stream's (hil.sample_faults)
    sample_jitter_s: float = 0.0  # the drives sample up to this late (lockstep only)
    missed_sample_p: float = 0.0  # the controller skips a sample: u and its states held
    sample_stream: int = 0
    # a second node on the bus (hil.rogue); drive_joint names the target drive
    impersonate_at_cycle: int = -1  # forged STATE frames of that drive
    impersonate_rate_deg_s: float = 200.0  # their position offset grows this fast
    foreign_torque_at_cycle: int = -1  # a second master's set-point on every SYNC
    foreign_torque_nm: tuple[float, ...] = ()  # per joint; empty: each joint's T_i
    foreign_sync_at_cycle: int = -1  # a second master's SYNC after each of the host's
    foreign_sync_offset: int = 1000  # its counter minus the host's (negative: behind)
    rtr_at_cycle: int = -1  # one remote frame on that drive's STATE id
    conflict_at_cycle: int = -1  # a different set-point after each of the host's

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_rate"):
                require(0.0 <= v <= 1.0, f"{f.name} must be in [0, 1], got {v:g}")
            elif f.name.endswith("_at_cycle"):
                require(v == -1 or v >= 1, f"{f.name} must be -1 (off) or a cycle >= 1, got {v}")
        require(self.from_cycle >= 1, "from_cycle must be >= 1 (cycle 0 is start-up)")
        require(
            self.until_cycle == -1 or self.until_cycle >= self.from_cycle,
            "until_cycle must be -1 (to the end) or >= from_cycle",
        )
        require(bool(self.frames), "frames must name at least one frame kind")
        for k in self.frames:
            require(k in FRAME_KINDS, f"frames: {k!r} is not one of {', '.join(FRAME_KINDS)}")
        require(
            self.drop_at_s == -1.0 or 0 < self.drop_at_s <= MAX_DURATION_S,
            f"drop_at_s must be -1 (off) or in (0, {MAX_DURATION_S:.10g}] s",
        )
        require(self.drop_count >= 0, "drop_count must be >= 0")
        require(
            (self.drop_count > 0) == (self.drop_at_cycle != -1 or self.drop_at_s != -1.0),
            "a drop burst needs both drop_count > 0 and drop_at_cycle (or drop_at_s)",
        )
        require(0.0 <= self.delay_s <= 1.0, "delay_s must be in [0, 1] s")
        for name in ("unknown_id", "babble_id"):
            v = getattr(self, name)
            require(0 <= v <= 0x7FF, f"{name} must be an 11-bit CAN id (0..0x7FF), got {v:#x}")
        require(1 <= self.babble_frames <= 100_000, "babble_frames must be in [1, 100000]")
        require(0.0 < self.babble_s <= 5.0, "babble_s must be in (0, 5] s")
        require(
            0 < self.error_frame_class <= 0x1FFFFFFF,
            "error_frame_class must be a CAN error class (e.g. 0x40 bus-off, 0x04 controller)",
        )
        require(self.tx_fail_count >= 0, "tx_fail_count must be >= 0")
        require(
            (self.tx_fail_count > 0) == (self.tx_fail_at_cycle != -1),
            "send failures need both tx_fail_at_cycle and tx_fail_count > 0",
        )
        require(self.sample_jitter_s >= 0, "sample_jitter_s must be >= 0")
        require(0 <= self.missed_sample_p < 1, "missed_sample_p must be in [0, 1)")
        require(self.sample_stream >= 0, "sample_stream must be >= 0")
        require(self.drive_joint >= 1, "drive_joint is 1-based (1 = the first joint)")
        require(self.drive_reboot_cycles >= 0, "drive_reboot_cycles must be >= 0")
        require(0.0 <= self.loop_stall_s <= 5.0, "loop_stall_s must be in [0, 5] s")
        require(
            (self.loop_stall_s > 0) == (self.loop_stall_at_cycle != -1),
            "a loop stall needs both loop_stall_at_cycle and loop_stall_s > 0",
        )
        require(0.0 < self.telemetry_stall_s <= 5.0, "telemetry_stall_s must be in (0, 5] s")
        require(abs(self.impersonate_rate_deg_s) <= 1e4, "impersonate_rate_deg_s must be in ±1e4")
        require(
            all(abs(t) <= 1e4 for t in self.foreign_torque_nm),
            "foreign_torque_nm must be within ±1e4 N m",
        )
        require(
            self.foreign_sync_offset != 0 and abs(self.foreign_sync_offset) < 1 << 31,
            "foreign_sync_offset must be a non-zero cycle offset within ±2^31",
        )

    # ------------------------------------------------------------------ what is on
    @property
    def frame_faults(self) -> bool:
        """Whether a bus needs wrapping."""
        return bool(
            self.drop_rate
            or self.drop_count
            or self.delay_s
            or self.duplicate_rate
            or self.reorder_rate
            or self.corrupt_rate
            or self.unknown_id_rate
            or self.babble_at_cycle != -1
            or self.error_frame_at_cycle != -1
            or self.tx_fail_count
        )

    @property
    def sim_faults(self) -> bool:
        return self.sample_jitter_s > 0 or self.drive_faults

    @property
    def drive_faults(self) -> bool:
        """Whether the simulated drives fault, reboot or die (:mod:`firmware_sim.faults`)."""
        return any(
            c != -1
            for c in (
                self.drive_fault_at_cycle,
                self.drive_reboot_at_cycle,
                self.node_dies_at_cycle,
            )
        )

    @property
    def loop_faults(self) -> bool:
        return self.missed_sample_p > 0 or any(
            c != -1
            for c in (
                self.loop_stall_at_cycle,
                self.poison_at_cycle,
                self.telemetry_stall_at_cycle,
                self.log_full_at_cycle,
            )
        )

    @property
    def rogue_faults(self) -> bool:
        """Whether a second node goes on the bus (:mod:`hil.rogue`)."""
        return any(
            c != -1
            for c in (
                self.impersonate_at_cycle,
                self.foreign_torque_at_cycle,
                self.foreign_sync_at_cycle,
                self.rtr_at_cycle,
                self.conflict_at_cycle,
            )
        )

    @property
    def active(self) -> bool:
        return self.frame_faults or self.sim_faults or self.loop_faults or self.rogue_faults

    def burst_cycle(self, period_s: float) -> int:
        """The drop burst's first cycle (-1: none)."""
        if self.drop_at_cycle != -1:
            return self.drop_at_cycle
        if self.drop_at_s != -1.0 and period_s > 0:
            return max(1, round(self.drop_at_s / period_s))
        return -1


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


# ---------------------------------------------------------------------- the run's hooks


class _Proxy:
    """Everything but the wrapped methods reaches the wrapped object (same lists, no copies)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self._inner = inner
        self._inj = injector

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class FaultyIO(_Proxy):
    """A ``JointIO`` whose ``begin_cycle`` first fires the cycle-triggered loop faults."""

    def begin_cycle(self, cycle: int) -> None:
        inj, f = self._inj, self._inj.cfg
        inj.slot = cycle
        if f.telemetry_stall_at_cycle != -1 and cycle >= f.telemetry_stall_at_cycle:
            inj._stall_telemetry(cycle)
        if f.log_full_at_cycle != -1 and cycle >= f.log_full_at_cycle:
            inj._fill_disk(cycle)
        self._inner.begin_cycle(cycle)


class FaultyController(_Proxy):
    """A ``Controller`` whose step stalls or is poisoned at the configured cycle, or is
    skipped on a missed sample (its last ``u`` held, its states where they are)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        super().__init__(inner, injector)
        self._u: list[float] = [0.0] * inner.n

    def step(self, q: Sequence[float]) -> list[float]:
        inj, f = self._inj, self._inj.cfg
        slot = inj.slot
        if inj.samples.missed(slot):
            return self._u
        if (
            f.loop_stall_at_cycle != -1
            and slot >= f.loop_stall_at_cycle
            and inj._once("loop_stall", slot, f"loop stalls {f.loop_stall_s:g} s in a cycle")
        ):
            time.sleep(f.loop_stall_s)
        u: list[float] = self._inner.step(q)
        if (
            f.poison_at_cycle != -1
            and slot >= f.poison_at_cycle
            and inj._once("poison", slot, f"controller {f.poison}[0] set to {f.poison_value}")
        ):
            getattr(self._inner, f.poison)[0] = float(f.poison_value)
        self._u = u
        return u


class FaultInjector:
    """The faults of one run: built by :func:`hil.rig.run` from ``cfg.faults``.

    ``wrap`` puts a :class:`FaultyBus` around the host's and/or the drives' bus,
    ``on_sim`` installs the drives' faults, ``attackers`` puts a second node on the bus
    (:class:`hil.rogue.RogueNode`), ``on_loop`` installs the loop's and links every
    injection's announcement to the loop's event stream. Inactive, they do nothing.
    Refuses (ConfigError, before anything starts) what cannot be injected here.
    """

    def __init__(self, cfg: RunConfig, with_sim: bool) -> None:
        f = cfg.faults
        self.cfg = f
        self.period_s = cfg.run.period_s
        self.buses: list[FaultyBus] = []
        self.sim: Any = None
        self.rogue: RogueNode | None = None
        self._attacks: list[Attack] = []
        self._event: Callable[..., None] | None = None
        self._pending: list[tuple[int, str, str]] = []
        single_hil = len(cfg.groups) == 1 and cfg.groups[0].profile == "hil"
        self._codec = Codec(cfg.protocol) if f.active and single_hil else None
        self._roles = _roles(cfg) if f.active and not single_hil else None
        #: Frame faults on a profile without SYNC follow the loop's cycle (FaultyIO).
        self._loop_cycle = f.frame_faults and not single_hil
        self._fired: set[str] = set()
        self._telemetry: Any = None
        self.slot = 0  # the cycle the loop is in (FaultyIO sets it, FaultyController reads it)
        self.samples = SampleFaults(f.seed, f.sample_stream, f.sample_jitter_s, f.missed_sample_p)
        if not f.active:
            return
        where = f"{cfg.path}: faults"
        if not with_sim:
            raise ConfigError(
                f"{where}: fault injection is for the simulated rig only (hil demo); "
                "remove [faults] to run against drives"
            )
        if len(cfg.groups) != 1:
            raise ConfigError(f"{where}: fault injection needs one drive group (run.profile)")
        if not single_hil:
            _refuse_beyond_frames(f, where, cfg.groups[0].profile, self._roles)
        if f.drive_joint > cfg.robot.n:
            raise ConfigError(f"{where}.drive_joint: the rig has {cfg.robot.n} joints")
        host = f.frame_faults and f.side in ("host", "both")
        if cfg.run.inline_sim and host and (f.delay_s or f.babble_at_cycle != -1):
            raise ConfigError(
                f"{where}: delay_s and babble on the host side send from a thread of their "
                "own; drives served inline need run.inline_sim = false"
            )
        if host and f.duplicate_rate and cfg.run.lockstep and not single_hil:
            raise ConfigError(
                f"{where}.duplicate_rate: in lockstep the {cfg.groups[0].profile} twin counts "
                "time in the host's frames (a SYNC or a command starts a period), so a copy of "
                "one would advance the simulated arm a period; copy the host's frames in real "
                'time (run.lockstep = false), or the drives\' (side = "sim")'
            )
        if f.sample_jitter_s and not (cfg.run.lockstep and f.sample_jitter_s < cfg.run.period_s):
            raise ConfigError(
                f"{where}.sample_jitter_s: late samples are simulated in lockstep only "
                f"(run.lockstep = true), and below the period {cfg.run.period_s:g} s"
            )
        if f.log_full_at_cycle != -1 and not cfg.log.enabled:
            raise ConfigError(f"{where}.log_full_at_cycle needs a log (log.enabled = true)")
        n = cfg.robot.n
        if f.foreign_torque_nm and len(f.foreign_torque_nm) != n:
            raise ConfigError(f"{where}.foreign_torque_nm needs {n} entries, one per joint")
        if single_hil:
            self._attacks = attacks_of(f, cfg.protocol.node_ids, cfg.robot.torque_bounds)

    # ------------------------------------------------------------------ events
    def _announce(self, cycle: int, code: str, text: str) -> None:
        if self._event is None:
            self._pending.append((cycle, code, text))
        else:
            self._event(max(cycle, 0) * self.period_s, "warning", code, text)

    def _once(self, code: str, cycle: int, text: str) -> bool:
        if code in self._fired:
            return False
        self._fired.add(code)
        self._announce(cycle, f"inject_{code}", text)
        return True

    # ------------------------------------------------------------------ hooks
    def wrap(self, side: Literal["host", "sim"], bus: can.BusABC) -> can.BusABC:
        f = self.cfg
        if not f.frame_faults or f.side not in (side, "both"):
            return bus
        cycle_of = (lambda: self.slot) if self._loop_cycle else None
        fb = FaultyBus(
            bus, f, self._codec, self.period_s, side, self._announce, cycle_of, self._roles
        )
        self.buses.append(fb)
        return fb

    def attackers(self, bus_cfg: Any) -> list[Any]:
        """A second node on the rig's bus for the bus attacks (its handle, to shut down)."""
        if not self.cfg.rogue_faults:
            return []
        assert self._codec is not None
        self.rogue = RogueNode(
            open_bus(bus_cfg), self._codec, self.period_s, self._attacks, self._announce
        )
        self.rogue.start()
        return [self.rogue]

    def on_sim(self, node: Any) -> None:
        if not self.cfg.sim_faults:
            return
        if self.cfg.sample_jitter_s > 0:
            if not hasattr(node, "late"):
                raise ConfigError(
                    f"faults.sample_jitter_s: the simulated drives ({type(node).__name__}) "
                    "take no late samples"
                )
            node.late = self.samples.late
        if not self.cfg.drive_faults:
            return
        install = getattr(node, "install_faults", None)  # the simulator plugs its faults in
        if install is None:
            raise ConfigError(f"faults: the simulated drives ({type(node).__name__}) inject none")
        self.sim = install(self.cfg, self._announce)

    def on_loop(self, loop: ControlLoop, telemetry: Any = None) -> None:
        """Link every injection's announcement to the loop's events; telemetry to stall."""
        if not self.cfg.active:
            return
        self._event = loop.event
        pending, self._pending = self._pending, []
        for ev in pending:
            self._announce(*ev)
        self._telemetry = telemetry

    def wrap_io(self, io: JointIO) -> JointIO:
        """The loop's faults that start with a cycle (a stalled telemetry, a full disk);
        the cycle that frame faults without SYNC follow."""
        if not (self.cfg.loop_faults or self._loop_cycle):
            return io
        return typing.cast("JointIO", FaultyIO(io, self))

    def wrap_controller(self, ctrl: Controller) -> Controller:
        """The loop's faults inside a step (a stall, a poisoned controller state)."""
        if not self.cfg.loop_faults:
            return ctrl
        return typing.cast("Controller", FaultyController(ctrl, self))

    def _stall_telemetry(self, cycle: int) -> None:
        tel = self._telemetry
        if "telemetry_stall" in self._fired:
            return
        pid = None if tel is None else tel.pid
        if pid is None or not tel.alive():
            self._once("telemetry_stall", cycle, "no telemetry process to stall; not injected")
            return
        s = self.cfg.telemetry_stall_s
        self._once("telemetry_stall", cycle, f"telemetry process stopped (SIGSTOP) for {s:g} s")
        os.kill(pid, signal.SIGSTOP)
        timer = threading.Timer(s, _resume, args=(pid,))
        timer.daemon = True
        timer.start()

    def _fill_disk(self, cycle: int) -> None:
        tel = self._telemetry
        if "log_full" in self._fired:
            return
        pid = None if tel is None else tel.pid
        path = None if tel is None else tel.path
        if pid is None or path is None or not tel.alive():
            self._once("log_full", cycle, "no log being written; not injected")
            return
        try:
            size = os.path.getsize(path)
            _, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, hard))
        except (OSError, ValueError) as exc:
            self._once("log_full", cycle, f"cannot limit the log's size here: {exc}")
            return
        self._once(
            "log_full", cycle, f"log disk full: the recorder may not grow {path} past {size} B"
        )

    def summary(self) -> list[str]:
        return [f"{b.side} bus: {b.counters.summary()}" for b in self.buses]


def _roles(cfg: RunConfig) -> RoleMap | None:
    """The roles of the drive group's declared CAN ids; None where it declares none."""
    contexts = cfg.contexts()
    if len(contexts) != 1 or contexts[0][0].can_ids is None:
        return None
    prof, ctx = contexts[0]
    assert prof.can_ids is not None
    roles = RoleMap(prof.can_ids(ctx))
    return roles if roles.roles else None


def _refuse_beyond_frames(f: FaultConfig, where: str, profile: str, roles: RoleMap | None) -> None:
    """On a profile other than the default protocol's, the frame faults act on the roles
    its declared ids carry (every frame where it declares none: ``frames = ["all"]``), by
    the loop's cycle; the rest need the default protocol."""
    need = "needs the default protocol's frames (run.profile = 'hil')"
    if f.rogue_faults:
        raise ConfigError(f"{where}: the second node on the bus (impersonate, foreign_*, rtr, "
                          f"conflict) {need}")  # fmt: skip
    named = set(f.frames) - {"all", "foreign"}
    if f.frame_faults and roles is None and tuple(f.frames) != ("all",):
        raise ConfigError(
            f"{where}.frames: the {profile} profile declares no frame roles (DriveProfile."
            "can_ids): frames = ['all'] (the frame faults then act on every frame of that side)"
        )
    if f.frame_faults and roles is not None and named and not named & roles.roles:
        raise ConfigError(
            f"{where}.frames: the {profile} profile has no {', '.join(sorted(named))} frames "
            f"(its frames: {', '.join(sorted(roles.roles))}, or 'all')"
        )
    if f.corrupt_rate and f.corrupt != "length":
        raise ConfigError(f"{where}.corrupt = {f.corrupt!r} acts on STATE frames: it {need}")


def _resume(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)


# ---------------------------------------------------------------------- --inject


def _trigger_names() -> dict[str, str]:
    """Short names for the triggers: ``node_dies`` for ``node_dies_at_cycle``."""
    return {
        f.name.removesuffix("_at_cycle"): f.name
        for f in fields(FaultConfig)
        if f.name.endswith("_at_cycle")
    }


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_injections(cfg: RunConfig, specs: Sequence[str]) -> RunConfig:
    """``cfg`` with ``--inject NAME[=VALUE]`` applied to its ``[faults]`` table.

    NAME is a ``[faults]`` key (``drop_rate=0.01``, ``side=host``, ``frames=state,torque``)
    or a trigger's short name (``node_dies`` for ``node_dies_at_cycle``) whose VALUE is a
    cycle or a time with an ``s`` suffix, 1 s into the run when omitted.
    """
    keys = {f.name for f in fields(FaultConfig)}
    triggers = _trigger_names()
    table: dict[str, Any] = {
        k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg.faults).items()
    }
    period = cfg.run.period_s
    for spec in specs:
        name, eq, raw = spec.partition("=")
        name = name.strip().replace("-", "_")
        raw = raw.strip()
        if name in triggers or (name.endswith("_at_cycle") and name in keys):
            key = triggers.get(name, name)
            if not eq:
                value: Any = round(1.0 / period)
            elif raw.endswith("s") and _is_number(raw[:-1]):
                value = _cycle_at(spec, float(raw[:-1]), period)
            else:
                value = _parse_value(raw)
            table[key] = value
            continue
        if name not in keys:
            known = ", ".join(sorted(set(triggers) | keys))
            raise ConfigError(f"--inject: unknown fault {name!r} (known: {known})")
        if not eq:
            raise ConfigError(f"--inject {name}: needs a value ({name}=VALUE)")
        value = _parse_value(raw)
        if name == "frames" and isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        table[name] = value
    faults = load_section(FaultConfig, table, "--inject", "faults")
    return dataclasses.replace(cfg, faults=faults)


def _cycle_at(spec: str, t: float, period: float) -> int:
    """The cycle of a trigger time: refused unless after start-up and within a run's length."""
    if not 0 < t <= MAX_DURATION_S:
        raise ConfigError(
            f"--inject {spec}: a trigger time must be in (0, {MAX_DURATION_S:.10g}] s "
            "(cycle 0 is start-up)"
        )
    return max(1, round(t / period))


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False
