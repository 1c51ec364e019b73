"""`hil replay --export` and `--to-bus`: a log's ``/can`` frames for the CAN tool chain.

The frames go through python-can's own writers (``.asc`` Vector ASCII, ``.blf`` Vector
binary, ``.log`` candump/canutils), so any tool that reads those reads them; `--to-bus`
plays them onto a bus as ``python -m can.player`` does, through ``can.MessageSync``
(each frame at its recorded offset from the first; a silence beyond ``skip`` shortened).
A log from elsewhere is hostile input: by default only the drives' frames are played,
never the host's commands (:func:`to_bus`).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from ..bus import BusConfig, open_bus
from ..canlog import frame_message
from ..errors import BusError, LogError
from .mcap_io import LogData
from .messages import CAN

#: ``--include-host-frames`` listens this long first: longer than a heartbeat period
#: (CANopen's and ODrive's are commonly 0.1 to 1 s).
LISTEN_S = 2.0
#: The option that plays the host's frames onto a bus where drives answer.
DANGER_FLAG = "--drives-may-move"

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
    host_frames: bool = False,
    drives_may_move: bool = False,
    listen_s: float = LISTEN_S,
    starting: Callable[[str], None] | None = None,
) -> int:
    """Play the drives' frames (``dir`` rx) onto ``interface``/``channel``; error frames
    are not sent (as can.player). Returns the number sent.

    ``host_frames`` adds what the host sent (ENABLE, limits, torques: played onto drives
    they move the arm open loop, with no feedback, soft limits or ``tau_max``). Unless
    ``drives_may_move``, the bus is first listened to for ``listen_s`` and refused if
    anything speaks on it (a drive's heartbeat), and the playing stops at the first frame
    heard from another device (a drive that answers only when spoken to). ``starting`` is
    told what is played where as the playing starts: a stop signal from there on is raised
    again saying how many frames went out.
    """
    msgs = [m for m in frames(log) if not m.is_error_frame and (host_frames or m.is_rx)]
    where = f"{interface} {channel}"
    guard = host_frames and not drives_may_move
    bus = open_bus(BusConfig(interface=interface, channel=channel))
    sent = 0
    try:
        heard = _listen(bus, listen_s) if guard else None
        if heard is not None:
            raise BusError(
                f"{where}: {_who(heard)} heard within {listen_s:g} s: drives answer on this "
                "bus, and the log's host frames (ENABLE, limits, torques) would move them "
                f"open loop; {DANGER_FLAG} plays them anyway"
            )
        if starting is not None:
            starting(f"sending {len(msgs)} CAN frames to {where} (Ctrl-C stops)")
        for m in can.MessageSync(msgs, timestamps=True, skip=skip):
            m.channel = None  # the log's bus index is no channel of the bus played onto
            bus.send(m)
            sent += 1
            heard = bus.recv(0) if guard else None
            if heard is not None:
                raise BusError(
                    f"{where}: stopped after {sent} frames: {_who(heard)} answered; "
                    f"{DANGER_FLAG} plays the host's frames onto answering drives"
                )
    except can.CanError as exc:
        raise BusError(f"{where}: sending frame {sent + 1} failed: {exc}") from None
    except KeyboardInterrupt as exc:  # said with how far it got (hil.cli prints it)
        why = f"{exc}: " if str(exc) else ""
        raise KeyboardInterrupt(f"{why}sent {sent} of {len(msgs)} CAN frames to {where}") from None
    finally:
        bus.shutdown()
    return sent


def _listen(bus: can.BusABC, seconds: float) -> can.Message | None:
    """The first frame another device sends within ``seconds``, or None."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        msg = bus.recv(left)
        if msg is not None:
            return msg
    return None


def _who(msg: can.Message) -> str:
    return f"a frame of id {msg.arbitration_id:#x}" + (
        " (an error frame)" if msg.is_error_frame else ""
    )
