"""The telemetry process: drains the record ring into an MCAP file and onto Zenoh.

It runs in a process of its own (spawned by :class:`~hil.telemetry.process.TelemetryProcess`)
because JSON encoding, compression and Zenoh are CPU work that, in the loop's process,
would hold the GIL against the loop. It polls the ring every few milliseconds and sleeps
in between; it never waits on the loop, and a real-time loop never waits on it (a
lockstep loop, which has no deadline, waits for a free row rather than drop one).

It ends, after draining the ring and finalizing the file, when the loop says so (a
``None`` on the event queue), :data:`TERM_GRACE_S` after a SIGTERM, or when the loop's
process is gone (SIGKILL: its parent pid changes). SIGINT and SIGHUP are ignored: Ctrl-C
and a hang-up are the loop's to handle. The grace is for a SIGTERM to the whole process
group (a service manager stopping the run): the loop stops on its own SIGTERM and says so,
and the cycles up to its stop event belong in the log.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import socket
import subprocess
import threading
import time
from collections import deque
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

from .. import __version__
from ..canlog import Frame, FrameRing, frame_dict
from ..errors import HilError, LogError
from ..record import RecordLayout, RecordRing
from . import foxglove, identity
from .config import LogConfig, TelemetryConfig, read_secret
from .messages import (
    CAN,
    CAN_META,
    EVENTS,
    FAULT_LEVELS,
    LIBRARY,
    LIVE_KEYS,
    PART,
    ROW_TOPICS,
    TOPICS,
    RowEncoder,
    dumps,
    schema,
)
from .naming import part_path
from .zenoh_io import open_session

POLL_S = 0.005
#: After a SIGTERM, how long the loop's own end of the run is waited for (the parent's
#: :meth:`~hil.telemetry.process.TelemetryProcess.stop` waits 5 s for the file after its).
TERM_GRACE_S = 2.0
TIMING_WINDOW = 1000  # cycles the status percentiles are taken over
MAX_FAULTS = 100  # the status keeps the latest ones
TOML = "application/toml"


def _git_revision() -> str | None:
    """``git describe`` of a source checkout of this package; None when installed from a wheel."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        r = subprocess.run(
            ["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=12"],
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if r.returncode != 0:
        return None
    return r.stdout.strip() or None


def run_metadata(
    run_meta: Mapping[str, Any], tel_cfg: TelemetryConfig, layout: RecordLayout
) -> dict[str, str]:
    """The ``run`` metadata record: what `hil replay` needs for a Trajectory, and provenance."""
    start_ns = int(run_meta["start_time_ns"])
    period = float(run_meta["period_s"])
    meta = {
        "controller": str(run_meta["controller"]),
        "rate_hz": f"{1.0 / period:g}",
        "period_s": repr(period),
        "torque_bounds": json.dumps([float(v) for v in run_meta["torque_bounds"]]),
        "n": str(layout.n),
        "p": str(layout.p),
        "version": __version__,
        "host": socket.gethostname(),
        "start_time": datetime.fromtimestamp(start_ns / 1e9, tz=timezone.utc).isoformat(),
        "start_time_ns": str(start_ns),
        "rig": tel_cfg.rig,
        "node": tel_cfg.node,
    }
    revision = run_meta.get("git_revision") or _git_revision()
    if revision:
        meta["git_revision"] = str(revision)
    return meta


def _down_reason(error: str, listen: tuple[str, ...]) -> str:
    """What the status line says when the session failed: a taken endpoint by name."""
    if "Address already in use" in error:
        taken = [ep for ep in listen if ep in error] or list(listen)
        return f"endpoint {', '.join(taken)} taken"
    return "Zenoh session failed"


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    s = sorted(values)
    last = len(s) - 1
    return {"p50": s[round(0.5 * last)], "p99": s[round(0.99 * last)], "max": s[-1]}


class Consumer:
    """Turns rows and events into MCAP messages and Zenoh samples; usable in-process (bench)."""

    def __init__(
        self,
        layout: RecordLayout,
        log_cfg: LogConfig,
        tel_cfg: TelemetryConfig,
        run_meta: Mapping[str, Any],
        attachments: Mapping[str, bytes],
        path: str | None,
        can: bool = False,
    ) -> None:
        """``can``: a ``/can`` channel for the host's raw frames (:meth:`handle_frame`)."""
        self.layout = layout
        self.can = can
        self.can_dropped = 0  # frames the full ring refused so far (a part's metadata says)
        self.log_cfg = log_cfg
        self.tel_cfg = tel_cfg
        self.run_meta = run_meta
        self.attachments = attachments
        self.path = path
        self.encoder = RowEncoder(layout)
        self.foxglove = foxglove.FoxgloveEncoder(
            foxglove.joint_names(run_meta, layout.n), f"hil/{tel_cfg.rig}"
        )
        self._stamp_s, self._stamp_ns = layout.offsets["stamp_s"][0], layout.offsets["stamp_ns"][0]
        self.start_ns = int(run_meta["start_time_ns"])
        self.rows = 0
        self.messages = dict.fromkeys((*TOPICS, CAN) if can else TOPICS, 0)
        self.published = 0
        self.warnings: list[str] = []
        self.run_id = identity.new_run_id()
        self.telemetry_down: str | None = None  # why nothing is published, for the status line
        self.parts: list[str] = [] if path is None else [path]
        self._file: IO[bytes] | None = None
        self._writer: Any = None
        self._part_start_ns: int | None = None  # log time of the open part's first row
        self._split = log_cfg.split_size_mb > 0 or log_cfg.split_duration_s > 0
        self._channels: dict[str, int] = {}
        self._dirty = False
        self._last_flush = time.monotonic()
        self._session: Any = None
        self._pubs: dict[str, Any] = {}
        self._keys: dict[str, str] = {}
        self._ident: identity.Identity | None = None
        self._signer: identity.SampleSigner | None = None
        self._keep: list[Any] = []  # token and queryable: undeclared when dropped
        # Status for the queryable, read from a Zenoh thread.
        self._lock = threading.Lock()
        self._lateness: deque[float] = deque(maxlen=TIMING_WINDOW)
        self._compute: deque[float] = deque(maxlen=TIMING_WINDOW)
        self._faults: deque[dict[str, Any]] = deque(maxlen=MAX_FAULTS)
        self._io: dict[str, int] = {}
        self._missed = 0
        self._stale = 0
        self._dropped = 0
        self._state: str | None = None
        self._events = 0

    # ------------------------------------------------------------------ set-up
    def open(self) -> list[str]:
        """Open the log (LogError on failure) and Zenoh (a warning on failure); return warnings."""
        if self.path is not None:
            self._open_log(self.path)
        if self.tel_cfg.enabled:
            try:
                self._open_zenoh()
            except HilError as exc:
                self.warnings.append(f"{exc}; running without Zenoh, still recording")
                self.telemetry_down = _down_reason(str(exc), self.tel_cfg.listen)
        return list(self.warnings)

    def _open_log(self, path: str, mode: str = "wb") -> None:
        """Start a complete MCAP file: header, schemas, channels, metadata, attachments."""
        from mcap.writer import CompressionType, Writer

        cfg = self.log_cfg
        try:
            self._file = open(path, mode)  # noqa: SIM115 - closed in _close_log()
            writer = Writer(
                self._file,
                chunk_size=cfg.chunk_size,
                compression=CompressionType[cfg.compression.upper()],
            )
            writer.start(profile="", library=f"{LIBRARY} {__version__}")
            for topic in TOPICS:
                name, data = schema(topic, self.layout)
                sid = writer.register_schema(name=name, encoding="jsonschema", data=data)
                self._channels[topic] = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=sid
                )
            for topic in foxglove.FOXGLOVE_TOPICS:  # after TOPICS: their ids are 1..5
                name, data = foxglove.schema(topic)
                sid = writer.register_schema(name=name, encoding="jsonschema", data=data)
                self._channels[topic] = writer.register_channel(
                    topic=topic, message_encoding="json", schema_id=sid
                )
            if self.can:  # last: the ids of the channels above do not depend on it
                name, data = schema(CAN)
                sid = writer.register_schema(name=name, encoding="jsonschema", data=data)
                self._channels[CAN] = writer.register_channel(
                    topic=CAN, message_encoding="json", schema_id=sid
                )
            meta = run_metadata(self.run_meta, self.tel_cfg, self.layout)
            writer.add_metadata("run", meta | {"run_id": self.run_id})
            writer.add_metadata("config", {"resolved": json.dumps(self.run_meta["config"])})
            if self._split:
                first = Path(self.parts[0]).name
                writer.add_metadata(PART, {"index": str(len(self.parts) - 1), "first": first})
            for name, data in self.attachments.items():
                writer.add_attachment(self.start_ns, self.start_ns, name, TOML, data)
            self._writer = writer
            self._dirty = True
            self.flush()
        except OSError as exc:
            raise LogError(f"{path}: cannot write the log: {exc.strerror or exc}") from None

    def _maybe_split(self, log_time: int) -> None:
        """Finish the open part and start the next when it is as long or as large as allowed.

        Parts end at row boundaries (a cycle's messages stay together); the size is checked
        against what is on disk, so a part overshoots it by about a chunk and its summary.
        """
        if self._part_start_ns is None:
            self._part_start_ns = log_time
            return
        if self._file is None:
            return
        cfg = self.log_cfg
        long = (
            cfg.split_duration_s > 0
            and log_time - self._part_start_ns >= cfg.split_duration_s * 1e9
        )
        large = cfg.split_size_mb > 0 and self._file.tell() >= cfg.split_size_mb * 1e6
        if not (long or large):
            return
        nxt = str(part_path(Path(self.parts[0]), len(self.parts)))
        if Path(nxt).exists():  # never overwrite: the open part goes on growing
            self.warnings.append(f"{nxt} exists; not split further, {self.parts[-1]} grows on")
            self._split = False
            return
        if not self._close_log():
            return
        self.parts.append(nxt)
        self._part_start_ns = log_time
        try:
            self._open_log(nxt, "xb")
        except LogError as exc:
            self._writer = None
            self.warnings.append(f"{exc}; recording stopped")

    def _open_zenoh(self) -> None:
        import zenoh

        cfg = self.tel_cfg
        if cfg.identity_secret is not None:
            self._ident = identity.Identity(read_secret(Path(cfg.identity_secret)))
            self._signer = identity.SampleSigner(self._ident, self.run_id)
        session = open_session(cfg)
        base = f"hil/{cfg.rig}"
        for topic, key in LIVE_KEYS.items():
            self._keys[topic] = f"{base}/{key}"
            self._pubs[topic] = session.declare_publisher(
                self._keys[topic],
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
        status_key = f"{base}/status"

        def answer(query: Any) -> None:
            payload = dumps(self.status())
            tag = None
            if self._ident is not None:
                nonce = b"" if query.payload is None else bytes(query.payload.to_bytes())
                tag = self._ident.status_tag(status_key, nonce, payload)
            query.reply(
                status_key, payload, encoding=zenoh.Encoding.APPLICATION_JSON, attachment=tag
            )

        self._keep.append(session.declare_queryable(status_key, answer))
        self._keep.append(session.liveliness().declare_token(f"{base}/alive/{cfg.node}"))
        self._session = session

    # ------------------------------------------------------------------ work
    def handle_row(self, row: Any, dropped: int) -> None:
        values: list[float] = row.tolist()
        msgs = self.encoder.messages(values, dropped)
        timing = msgs[3]
        cycle = timing["cycle"]
        slot_time = self.start_ns + round(timing["t"] * 1e9)
        stamp_s = int(values[self._stamp_s])
        # When the SYNC was sent (wall clock); a row without a stamp (synthetic) has its slot's.
        log_time = stamp_s * 1_000_000_000 + int(values[self._stamp_ns]) if stamp_s else slot_time
        payloads = [dumps(m) for m in msgs]
        if self._split and self._writer is not None:
            self._maybe_split(slot_time)  # split on run time: lockstep runs faster than the wall
        if self._writer is not None:
            for topic, data in zip(ROW_TOPICS, payloads):
                self._record(topic, log_time, data, cycle)
            fox = self.foxglove.joint_states(log_time, msgs[0]["q"], msgs[1]["tau"])
            self._record(foxglove.JOINT_STATES, log_time, fox, cycle)
        if self._pubs and self.rows % self.tel_cfg.decimation == 0:
            for topic, data in zip(ROW_TOPICS, payloads):
                self._put(topic, data)
            self.published += len(payloads)
        self.rows += 1
        with self._lock:
            self._lateness.append(timing["lateness_us"])
            self._compute.append(timing["compute_us"])
            self._missed += timing["missed"]
            self._stale += timing["stale"]
            self._dropped = dropped
            self._state = timing["state"]

    def handle_event(
        self, t: float, level: str, code: str, text: str, stamp_ns: int | None = None
    ) -> None:
        """``stamp_ns``: the wall clock when the loop raised it (None: its time on the run's)."""
        msg = {"t": t, "level": level, "code": code, "text": text}
        data = dumps(msg)
        self._events += 1
        if self._writer is not None:
            log_time = self.start_ns + round(t * 1e9) if stamp_ns is None else stamp_ns
            self._record(EVENTS, log_time, data, self._events)
            fox = self.foxglove.log(log_time, level, code, text)
            self._record(foxglove.LOG, log_time, fox, self._events)
        if self._pubs:
            self._put(EVENTS, data)
            self.published += 1
        if level in FAULT_LEVELS:
            with self._lock:
                self._faults.append(msg)

    def handle_io(self, counters: dict[str, int]) -> None:
        """The loop's frame counters as of its last status tick (``status()['io']``)."""
        with self._lock:
            self._io = {str(k): int(v) for k, v in counters.items()}

    def handle_frame(self, frame: Frame) -> None:
        """One captured frame into ``/can``, its log time its host time stamp."""
        if self._writer is not None:
            msg = frame_dict(frame, self.start_ns)
            self._record(CAN, round(frame[0] * 1e9), dumps(msg), self.messages[CAN])

    def _put(self, topic: str, data: bytes) -> None:
        if self._signer is None:
            self._pubs[topic].put(data)
        else:
            self._pubs[topic].put(data, attachment=self._signer.attachment(self._keys[topic], data))

    def _record(self, topic: str, log_time: int, data: bytes, sequence: int) -> None:
        if self._writer is None:  # recording ended (disk full): telemetry goes on
            return
        try:
            self._writer.add_message(  # publish time: now, when it is recorded
                self._channels[topic], log_time, data, time.time_ns(), sequence & 0xFFFFFFFF
            )
        except OSError as exc:
            self._log_failed(exc)
            return
        if topic in self.messages:  # the contract topics' counts; foxglove.* are views
            self.messages[topic] += 1
        self._dirty = True

    def _log_failed(self, exc: OSError) -> None:
        """A full or vanished disk ends the recording, not the telemetry."""
        self.warnings.append(
            f"{self.parts[-1]}: writing the log failed ({exc.strerror or exc}); recording stopped"
        )
        self._writer = None

    def status(self) -> dict[str, Any]:
        """What ``hil/<rig>/status`` answers."""
        with self._lock:
            lateness, compute = list(self._lateness), list(self._compute)
            out: dict[str, Any] = {
                "rig": self.tel_cfg.rig,
                "node": self.tel_cfg.node,
                "controller": str(self.run_meta["controller"]),
                "joints": self.foxglove.joints,  # the config's names, for a live JointStates
                "torque_bounds": [float(v) for v in self.run_meta["torque_bounds"]],
                "state": self._state,
                "faults": list(self._faults),
                "counters": {
                    "cycles": self.rows,
                    "missed": self._missed,
                    "stale": self._stale,
                    "dropped_records": self._dropped,
                    "events": self._events,
                },
                # The joint I/O's frame counters (rx, foreign, bad, stale, duplicate, lost
                # and late replies, ...), as of the loop's last status tick.
                "io": dict(self._io),
                "log_path": self.path,
                "run_id": self.run_id,
                # Samples signed from now on have this sequence number or higher.
                "seq": None if self._signer is None else self._signer.seq,
            }
        out["timing"] = {
            "window": len(lateness),
            "lateness_us": _percentiles(lateness),
            "compute_us": _percentiles(compute),
        }
        return out

    def maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.log_cfg.flush_period_s:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk and fsync: a crash loses at most one flush period."""
        self._last_flush = time.monotonic()
        if self._writer is None or self._file is None or not self._dirty:
            return
        try:
            self._writer.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            self._log_failed(exc)
        self._dirty = False

    def _close_log(self) -> bool:
        """Finish the open part (summary, indexes, footer) and close it; True if complete."""
        complete = False
        if self._writer is not None and self._file is not None:
            try:
                if self.can:
                    self._writer.add_metadata(CAN_META, {"dropped": str(self.can_dropped)})
                self._writer.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
                complete = True
            except OSError as exc:
                self._log_failed(exc)
        if self._file is not None:
            try:
                self._file.close()
            except OSError as exc:
                self._log_failed(exc)
                complete = False
        self._writer = self._file = None
        return complete

    def close(self) -> dict[str, Any]:
        """Finalize the file and leave Zenoh; return the stats (``parts``: every file written)."""
        complete = self._close_log()
        self._keep.clear()
        self._pubs.clear()
        if self._session is not None:
            self._session.close()
        return {
            "path": self.path,
            "parts": list(self.parts),
            "rows": self.rows,
            "messages": dict(self.messages),
            "published": self.published,
            "warnings": list(self.warnings),
            "complete": complete,
            "telemetry_down": self.telemetry_down,
            "run_id": self.run_id,
        }


# ---------------------------------------------------------------------- the child process


def main(
    layout: RecordLayout,
    log_cfg: LogConfig,
    tel_cfg: TelemetryConfig,
    run_meta: dict[str, Any],
    attachments: dict[str, bytes],
    path: str | None,
    ring_name: str,
    capacity: int,
    parent_pid: int,
    events: Any,
    conn: Any,
    can_ring: tuple[str, int] | None = None,
) -> None:
    """Entry point of the spawned process; reports ``ready``/``error``, then ``stats``.

    ``can_ring``: name and capacity of the :class:`~hil.canlog.FrameRing` to drain.
    """
    terminated = threading.Event()
    # Ctrl-C and a hang-up reach the whole process group: the loop's process ends this one
    # when its run has shut down, so the log is finalized after the last cycle.
    for name in ("SIGINT", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: terminated.set())
    ring = RecordRing(layout, capacity, name=ring_name)
    frames = None if can_ring is None else FrameRing(can_ring[1], name=can_ring[0])
    consumer = Consumer(layout, log_cfg, tel_cfg, run_meta, attachments, path, frames is not None)
    try:
        warnings = consumer.open()
    except LogError as exc:
        consumer.close()
        ring.close()
        if frames is not None:
            frames.close()
        _send(conn, ("error", str(exc)))
        conn.close()
        return
    _send(conn, ("ready", warnings, consumer.telemetry_down, consumer.run_id))
    try:
        _poll(ring, frames, consumer, events, parent_pid, terminated)
    finally:
        stats = consumer.close()
        ring.close()
        if frames is not None:
            frames.close()
        _send(conn, ("stats", stats))
        conn.close()


def _poll(
    ring: RecordRing,
    frames: FrameRing | None,
    consumer: Consumer,
    events: Any,
    parent_pid: int,
    terminated: threading.Event,
) -> None:
    def drain() -> None:
        for row in ring.drain():
            consumer.handle_row(row, ring.dropped)
        if frames is not None:
            for frame in frames.drain():
                consumer.handle_frame(frame)
            consumer.can_dropped = frames.dropped

    term_at = math.inf  # when SIGTERM came
    while True:
        drain()
        told = _take_events(events, consumer)
        if terminated.is_set() and term_at == math.inf:
            term_at = time.monotonic()
        if told or os.getppid() != parent_pid or time.monotonic() - term_at >= TERM_GRACE_S:
            # The producer is closed or gone: what is in the ring now is all there will be.
            drain()
            return
        consumer.maybe_flush()
        time.sleep(POLL_S)


def _take_events(events: Any, consumer: Consumer) -> bool:
    """Record queued events; True once the loop's end-of-run ``None`` arrives."""
    while True:
        try:
            item = events.get_nowait()
        except queue.Empty:
            return False
        except (EOFError, OSError):  # the loop's process is gone
            return True
        if item is None:
            return True
        if item[0] == "io":
            consumer.handle_io(item[1])
            continue
        consumer.handle_event(*item)


def _send(conn: Any, msg: tuple[Any, ...]) -> None:
    with contextlib.suppress(OSError):  # the loop is gone; the file is finalized all the same
        conn.send(msg)
