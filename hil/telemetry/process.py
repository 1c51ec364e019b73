"""The loop's handle on the telemetry process: start it, feed it, stop it.

The loop writes rows into :attr:`TelemetryProcess.ring` itself (claim, fill, publish);
this class only owns the ring, the spawned consumer and the event queue. Nothing here
blocks a real-time loop or raises into it once started: a dead consumer shows in
:meth:`alive` and in the stats of :meth:`stop`. A lockstep loop waits on a full ring
while :meth:`alive` holds, and ends with a :class:`LogError` once it does not.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import multiprocessing
import os
import re
import time
from collections.abc import Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from ..canlog import FrameRing
from ..errors import ConfigError, LogError
from ..record import RecordLayout, RecordRing
from . import consumer, naming
from .config import LogConfig, TelemetryConfig

# What the loop must put in ``run_meta`` (``git_revision`` is optional).
RUN_META_KEYS = ("controller", "period_s", "start_time_ns", "torque_bounds", "config")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def default_path(log_cfg: LogConfig, run_meta: Mapping[str, Any]) -> Path:
    """``log_cfg.path``, or ``<dir>/<UTC start YYYYmmddTHHMMSSZ>-<controller>.mcap``."""
    if log_cfg.path is not None:
        return Path(log_cfg.path)
    start = datetime.fromtimestamp(int(run_meta["start_time_ns"]) / 1e9, tz=timezone.utc)
    name = _UNSAFE.sub("_", str(run_meta["controller"]))
    return Path(log_cfg.dir) / f"{start:%Y%m%dT%H%M%SZ}-{name}.mcap"


def _create(path: Path, numbered: bool) -> Path:
    """Create the log file empty, here, so a bad path fails before anything is started.

    An existing file is never overwritten: a default name gets a ``-2``, ``-3``... suffix,
    an explicit ``log.path`` is refused.
    """
    if path.is_dir():
        raise LogError(f"{path}: is a folder; give the log a file name ending in .mcap")
    candidates = naming.numbered(path) if numbered else iter([path])
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        for candidate in candidates:
            with contextlib.suppress(FileExistsError):
                candidate.open("xb").close()
                return candidate
    except OSError as exc:
        raise LogError(
            f"{path}: cannot create the log file: {exc.strerror or exc} (check log.dir/log.path)"
        ) from None
    raise LogError(f"{path}: log file exists; remove it or set another log.path")


class TelemetryProcess:
    """Recorder and publisher of one run, in a spawned process fed through a shared ring."""

    ring: RecordRing

    def __init__(
        self,
        layout: RecordLayout,
        log_cfg: LogConfig,
        tel_cfg: TelemetryConfig,
        run_meta: dict[str, Any],
        attachments: dict[str, bytes],
        capacity: int = 8192,
        can_capacity: int = 0,
    ) -> None:
        """``can_capacity``: frames the ``/can`` ring holds (0: no raw CAN capture)."""
        missing = [k for k in RUN_META_KEYS if k not in run_meta]
        if missing:
            raise ConfigError(f"telemetry: run_meta lacks {', '.join(missing)}")
        try:
            json.dumps(run_meta["config"])
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"telemetry: run_meta['config'] is not JSON: {exc}") from None
        self.layout = layout
        self.log_cfg = log_cfg
        self.tel_cfg = tel_cfg
        self.run_meta = run_meta
        self.attachments = attachments
        self.capacity = capacity
        self.can_capacity = can_capacity
        #: Where :class:`hil.canlog.CaptureBus` puts the host's frames (None: not captured).
        self.can_ring: FrameRing | None = None
        self.path: Path | None = default_path(log_cfg, run_meta) if log_cfg.enabled else None
        self.warnings: list[str] = []
        self.telemetry_down: str | None = None  # e.g. "endpoint tcp/127.0.0.1:7447 taken"
        self.run_id: str | None = None
        self._proc: Any = None
        self._conn: Any = None
        self._events: Any = None
        self._stats: dict[str, Any] | None = None

    def start(self, timeout: float = 20.0) -> list[str]:
        """Spawn the consumer and wait until it records; return its warnings (e.g. no Zenoh).

        A log that cannot be written raises :class:`LogError` and leaves nothing running.
        """
        if self.path is not None:
            self.path = _create(self.path, numbered=self.log_cfg.path is None)
        ctx = multiprocessing.get_context("spawn")
        self.ring = RecordRing(self.layout, self.capacity)
        self.ring.reader_alive = self.alive  # a lockstep loop waits for this consumer
        if self.can_capacity:
            self.can_ring = FrameRing(self.can_capacity)
        can_ring = None if self.can_ring is None else (self.can_ring.name, self.can_capacity)
        self._events = ctx.Queue()
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=consumer.main,
            args=(
                self.layout,
                self.log_cfg,
                self.tel_cfg,
                self.run_meta,
                self.attachments,
                None if self.path is None else str(self.path),
                self.ring.name,
                self.capacity,
                os.getpid(),
                self._events,
                child_conn,
            ),
            kwargs={"can_ring": can_ring},
            name="hil-telemetry",
            daemon=True,  # never outlives the loop; SIGTERM makes it finalize the file
        )
        self._proc.start()
        child_conn.close()
        msg = self._receive(timeout)
        if msg is not None and msg[0] == "ready":
            self.warnings = list(msg[1])
            self.telemetry_down, self.run_id = msg[2], msg[3]
            atexit.register(self.stop)  # a loop that exits without stop() still ends cleanly
            return list(self.warnings)
        timed_out = msg is None and self._proc.is_alive()
        self._shutdown()
        if self.path is not None:
            with contextlib.suppress(OSError):
                if self.path.stat().st_size == 0:
                    self.path.unlink()
        if msg is not None:
            raise LogError(str(msg[1]))
        if timed_out:
            raise LogError(
                f"telemetry process did not start within {timeout:g} s "
                "(telemetry.start_timeout_s; the machine may be overloaded)"
            )
        raise LogError(
            f"telemetry process exited during start-up (exit code {self._proc.exitcode}; see its "
            "traceback above; a main module without `if __name__ == '__main__':` does this)"
        )

    @property
    def pid(self) -> int | None:
        """The consumer's process id (diagnostics, tests)."""
        return None if self._proc is None else int(self._proc.pid)

    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def event(self, t: float, level: str, code: str, text: str) -> None:
        """Log an event (``level`` "error" or "fault" also lists it as a fault); never raises."""
        with contextlib.suppress(Exception):
            self._events.put_nowait((float(t), str(level), str(code), str(text), time.time_ns()))

    def io_counters(self, counters: dict[str, int]) -> None:
        """The joint I/O's frame counters, for ``hil/<rig>/status`` (not logged: the run
        summary has the final ones); never raises."""
        with contextlib.suppress(Exception):
            self._events.put_nowait(("io", dict(counters)))

    def stop(self, timeout: float = 10.0) -> dict[str, Any]:
        """End the run: the consumer drains the ring, finalizes the file, leaves Zenoh.

        Returns ``path``, ``rows`` (consumed; each is in the log), ``dropped`` (rows the
        full ring refused), ``messages`` (per topic), ``published`` (Zenoh samples),
        ``warnings``, ``complete`` (False when the consumer died: the file then ends at
        its last flush), ``telemetry_down`` (None, or why nothing was published) and
        ``run_id``.
        """
        if self._stats is not None:
            return self._stats
        if self._proc is None:
            raise LogError("telemetry: stop() before start()")
        with contextlib.suppress(Exception):
            self._events.put_nowait(None)  # the end of the run, after every row of it
        msg = self._receive(timeout)
        if msg is None and self._proc.is_alive():
            self._proc.terminate()  # it finalizes on SIGTERM
            msg = self._receive(5.0)
        if msg is not None and msg[0] == "stats":
            stats = dict(msg[1])
        else:
            consumed = self.ring.written - self.ring.available()
            code = self._proc.exitcode
            state = "did not finish" if code is None else f"died (exit code {code})"
            stats = {
                "path": None if self.path is None else str(self.path),
                "rows": consumed,
                "messages": {},
                "published": 0,
                "telemetry_down": self.telemetry_down,
                "run_id": self.run_id,
                "warnings": [
                    *self.warnings,
                    f"telemetry process {state}: the log ends at its last flush "
                    "(`hil replay FILE --recover` makes it complete)",
                ],
                "complete": False,
            }
        stats["dropped"] = self.ring.dropped
        stats["can_dropped"] = 0 if self.can_ring is None else self.can_ring.dropped
        atexit.unregister(self.stop)
        self._shutdown()
        self._stats = stats
        return stats

    def _receive(self, timeout: float) -> tuple[Any, ...] | None:
        """The child's next message, or None on timeout or when it is gone."""
        try:
            if self._conn.poll(timeout):
                msg: tuple[Any, ...] = self._conn.recv()
                return msg
        except (EOFError, OSError):
            pass
        return None

    def _shutdown(self) -> None:
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
        self._events.cancel_join_thread()  # nobody reads what may be left in it
        self._events.close()
        self._conn.close()
        self.ring.close()
        if self.can_ring is not None:
            self.can_ring.close()
