"""`hil replay --export` and `--to-bus`: a log's ``/can`` frames for the CAN tool chain.

The frames go through python-can's own writers (``.asc`` Vector ASCII, ``.blf`` Vector
binary, ``.log`` candump/canutils), so any tool that reads those reads them; `--to-bus`
plays them onto a bus as ``python -m can.player`` does, through ``can.MessageSync``
(each frame at its recorded offset from the first; a silence beyond ``skip`` shortened).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can

from ..bus import BusConfig, open_bus
from ..canlog import frame_message
from ..errors import BusError, LogError
from .mcap_io import LogData
from .messages import CAN

#: What ``--export`` writes, by the file's suffix.
WRITERS: dict[str, Callable[[Path], Any]] = {
    ".asc": lambda p: can.ASCWriter(p),
    ".blf": lambda p: can.BLFWriter(p),
    ".log": lambda p: can.CanutilsLogWriter(p),
}


def export_path(text: str) -> Path:
    """argparse type of ``--export``: a path whose suffix names a writer."""
    path = Path(text)
    if path.suffix.lower() not in WRITERS:
        raise argparse.ArgumentTypeError(
            f"{text}: unknown format {path.suffix or '(no suffix)'!r}; use {', '.join(WRITERS)}"
        )
    return path


def frames(log: LogData) -> list[can.Message]:
    """The log's ``/can`` frames in time order; LogError when it recorded none."""
    msgs = log.messages(CAN)
    if not msgs:
        raise LogError(
            f"{log.path}: no /can channel (raw CAN frames were not recorded; "
            '[log] can_frames = "on" records them)'
        )
    start = log.start_ns or 0
    return sorted((frame_message(m, start) for m in msgs), key=lambda m: m.timestamp)


def export(log: LogData, path: Path) -> int:
    """Write the frames to ``path`` (format by suffix, never overwritten); return the count."""
    msgs = frames(log)
    if path.exists():
        raise LogError(f"{path}: exists; --export never overwrites (remove it first)")
    try:
        writer = WRITERS[path.suffix.lower()](path)
    except OSError as exc:
        raise LogError(f"{path}: cannot write: {exc.strerror or exc}") from None
    with writer:
        for m in msgs:
            writer.on_message_received(m)
    return len(msgs)


def to_bus(
    log: LogData,
    channel: str,
    interface: str = "socketcan",
    skip: float = 60.0,
    only: Sequence[str] = ("rx", "tx"),
) -> int:
    """Play the frames (of the directions in ``only``) onto ``interface``/``channel``;
    error frames are not sent (as can.player). Returns the number sent."""
    msgs = [m for m in frames(log) if not m.is_error_frame and ("rx" if m.is_rx else "tx") in only]
    bus = open_bus(BusConfig(interface=interface, channel=channel))
    sent = 0
    try:
        for m in can.MessageSync(msgs, timestamps=True, skip=skip):
            m.channel = None  # the log's bus index is no channel of the bus played onto
            bus.send(m)
            sent += 1
    except can.CanError as exc:
        raise BusError(f"{interface} {channel}: sending frame {sent + 1} failed: {exc}") from None
    finally:
        bus.shutdown()
    return sent
