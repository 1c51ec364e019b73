"""Reading a run's MCAP log back, even one cut short by a crash, and repairing it.

A file without its summary and footer (the recorder was killed) is read up to its last
complete chunk, which is at most one flush period before the crash; a chunk damaged in
the middle of a file is skipped and named, and every other chunk is read
(:mod:`hil.telemetry.mcap_scan`). The content is hostile until checked: every message
must carry its topic's fields with their JSON types, and the run's dimensions must fit.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import LogError
from ..record import LoopState
from ..trajectory import Trajectory
from .messages import (
    CAN,
    CONTROL,
    ESTIMATOR,
    FIELDS,
    JOINT_STATE,
    LIBRARY,
    PART,
    RECOVERY,
    TIMING,
    TOPICS,
    check_message,
    schema,
)

if TYPE_CHECKING:
    from mcap.records import Channel, Schema

    from .mcap_scan import Loss, Scan

#: Joints (n) and parameters (p) a log may declare: far beyond any arm, far below memory.
MAX_DIM = 64


@dataclass(frozen=True)
class LogAttachment:
    name: str
    media_type: str
    data: bytes
    log_time: int
    create_time: int


#: Where a log's data stops being continuous: the log time after which something is
#: missing (None: before its first message) and why.
Gap = tuple[int | None, str]


@dataclass
class LogData:
    """A log's metadata records, attachments and decoded messages per topic (file order).

    For the parts of a split run read together (:func:`read_logs`) it holds their
    messages in part order, the first part's metadata, and each part in :attr:`parts`.
    """

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[LogAttachment] = field(default_factory=list)
    topics: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    complete: bool = False  # the footer was read: the recorder finished the file
    losses: list[Loss] = field(default_factory=list)  # damaged chunks skipped
    torn_at: int | None = None  # the file ends in a record cut short at this offset
    size: int = 0
    parts: list[LogData] = field(default_factory=list)  # a split run's files, in order
    part_gaps: list[Gap] = field(default_factory=list)  # parts of the run not given

    @property
    def run(self) -> dict[str, str]:
        try:
            return self.metadata["run"]
        except KeyError:
            raise LogError(f"{self.path}: no 'run' metadata; not a log written by hil") from None

    @property
    def config(self) -> dict[str, Any]:
        """The resolved config the loop stored (``config`` metadata, key ``resolved``)."""
        try:
            cfg = json.loads(self.metadata["config"]["resolved"])
        except (KeyError, ValueError, RecursionError):
            cfg = None
        if not isinstance(cfg, dict):
            raise LogError(f"{self.path}: no readable 'config' metadata in the log")
        return cfg

    @property
    def start_ns(self) -> int | None:
        return _int(self.metadata.get("run", {}).get("start_time_ns"))

    @property
    def part_index(self) -> int | None:
        """This file's place in a split run (0, 1, ...), None for a log that was not split."""
        return _int(self.metadata.get(PART, {}).get("index"))

    def files(self) -> list[LogData]:
        return self.parts or [self]

    def loss_lines(self) -> list[str]:
        """One line per damaged part of a file that was skipped, times from the run's start."""
        return [f"{f.path}: {loss.describe(f.start_ns)}" for f in self.files() for loss in f.losses]

    @property
    def recovery(self) -> dict[str, str] | None:
        """What `recover` wrote about the source of this file, if it is a recovered one."""
        return self.metadata.get(RECOVERY)

    @property
    def gaps(self) -> list[Gap]:
        """Where data is missing: skipped here, lost in a recovered file's source, not given."""
        out: list[Gap] = []
        for f in self.files():
            out += [
                (loss.gap[0], f"the skipped {loss.label} of {f.path.name}") for loss in f.losses
            ]
            source = (f.recovery or {}).get("source", "")
            out += [
                (lo, f"data lost in {source}")
                for lo, _ in _gaps((f.recovery or {}).get("gaps", "[]"))
            ]
        return out + self.part_gaps

    def messages(self, topic: str) -> list[dict[str, Any]]:
        return self.topics.get(topic, [])


def read_logs(paths: Sequence[Path | str], can: bool = False) -> LogData:
    """One log, or the parts of one split run as one (in part order, whatever the order given).

    A part of the run that is not given is a :attr:`LogData.part_gaps` entry, not an error.
    ``can``: also decode the ``/can`` frames (:func:`read_log`).
    """
    logs = [read_log(p, can) for p in paths]
    if len(logs) == 1:
        log = logs[0]
        if log.part_index:
            log.part_gaps.append((None, f"parts 0-{log.part_index - 1} of the run are not given"))
        return log
    if len({log.run.get("start_time_ns") for log in logs}) != 1:
        raise LogError(
            f"{logs[0].path}, {logs[1].path}...: not parts of one run (start times differ)"
        )
    for log in logs:
        if log.part_index is None:
            raise LogError(f"{log.path}: not a part of a split log; replay it alone")
    logs.sort(key=lambda log: log.part_index or 0)
    indices = [log.part_index for log in logs]
    if len(set(indices)) != len(indices):
        raise LogError(f"{logs[0].path}...: a part is given twice")
    merged = LogData(
        logs[0].path,
        metadata=logs[0].metadata,
        attachments=logs[0].attachments,
        topics={t: [m for log in logs for m in log.topics.get(t, [])] for t in (*TOPICS, CAN)},
        complete=all(log.complete for log in logs),
        parts=logs,
    )
    start = logs[0].start_ns or 0
    expected, last_ns = 0, None
    for log in logs:
        k = log.part_index or 0
        if k != expected:
            which = f"part {expected}" if k == expected + 1 else f"parts {expected}-{k - 1}"
            merged.part_gaps.append((last_ns, f"{which} of the run not given"))
        ts = [m["t"] for msgs in log.topics.values() for m in msgs]
        last_ns = start + round(max(ts) * 1e9) if ts else last_ns
        expected = k + 1
    return merged


def scan(path: Path) -> Scan:
    """``path`` read for :class:`Scan` (LogError when it is missing or not an MCAP file)."""
    from .mcap_scan import BadRecord, Scan

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such log file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read the log: {exc.strerror or exc}") from None
    try:
        return Scan(data)
    except BadRecord as exc:
        raise LogError(f"{path}: not an MCAP file ({exc})") from None


def hil_channel(scan: Scan, channel_id: int) -> tuple[Channel, Schema] | None:
    """A channel of a log written by hil, by its id alone (its records were in a lost chunk).

    The recorder registers :data:`TOPICS` in order, so id ``k`` is ``TOPICS[k - 1]``;
    the summary's repeated channels are used first when the footer is intact.
    """
    from mcap.records import Channel, Schema

    ch = scan.summary_channels.get(channel_id)
    if ch is not None:
        sc = scan.summary_schemas.get(ch.schema_id)
        return (ch, sc) if sc is not None or ch.schema_id == 0 else None  # type: ignore[return-value]
    if not scan.library.startswith(LIBRARY) or not 1 <= channel_id <= len(TOPICS):
        return None
    topic = TOPICS[channel_id - 1]
    name, data = schema(topic)
    return (
        Channel(
            id=channel_id, topic=topic, message_encoding="json", metadata={}, schema_id=channel_id
        ),
        Schema(id=channel_id, data=data, encoding="jsonschema", name=name),
    )


def _decode(path: Path, topic: str, data: bytes, k: int) -> dict[str, Any]:
    """One message's JSON, checked against the topic's fields: LogError on hostile content."""
    try:
        msg = json.loads(data)
    except RecursionError:
        raise LogError(f"{path}: {topic} message {k} is nested too deeply to be a log's") from None
    except ValueError as exc:  # also UnicodeDecodeError
        raise LogError(f"{path}: {topic} message {k} is not JSON ({exc})") from None
    problem = check_message(topic, msg)
    if problem is not None:
        raise LogError(f"{path}: {topic} message {k}: {problem}")
    out: dict[str, Any] = msg
    return out


def read_log(path: Path | str, can: bool = False) -> LogData:
    """Metadata, attachments and all messages of a log: complete, truncated or damaged.

    A chunk that does not decode is skipped and listed in :attr:`LogData.losses`; a
    message whose content is not what its topic promises raises :class:`LogError`. The
    ``/can`` frames (several per cycle, a real bus's hour is millions) are decoded only
    with ``can``.
    """
    from mcap.records import Attachment, Channel, Message, Metadata

    log = LogData(Path(path), topics={t: [] for t in (*TOPICS, CAN)})
    sc = scan(log.path)
    topic_of: dict[int, str] = {}
    for rec in sc.records():
        if isinstance(rec, Message):
            topic = topic_of.get(rec.channel_id)
            if topic is None:
                known = hil_channel(sc, rec.channel_id)
                if known is None:
                    continue
                topic = topic_of[rec.channel_id] = known[0].topic
            if topic in FIELDS and (can or topic != CAN):
                msgs = log.topics[topic]
                msgs.append(_decode(log.path, topic, rec.data, len(msgs)))
        elif isinstance(rec, Channel):
            topic_of[rec.id] = rec.topic
        elif isinstance(rec, Metadata):
            log.metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Attachment):
            log.attachments.append(
                LogAttachment(rec.name, rec.media_type, rec.data, rec.log_time, rec.create_time)
            )
    log.complete = sc.complete
    log.losses = sc.losses
    log.torn_at = sc.torn_at
    log.size = len(sc.data)
    return log


def recover(src: Path | str, dst: Path | str) -> int:
    """Rewrite ``src`` (truncated or damaged) as a complete, indexed ``dst``; return messages kept.

    Every chunk that decodes is kept; what was skipped is listed in ``dst``'s ``recovery``
    metadata. ``dst`` must not exist: nothing is overwritten.
    """
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import Writer

    src, dst = Path(src), Path(dst)
    sc = scan(src)  # a bad source leaves nothing behind
    try:
        out = dst.open("xb")
    except FileExistsError:
        raise LogError(f"{dst}: exists; recover never overwrites (remove it first)") from None
    except OSError as exc:
        raise LogError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    writer = Writer(out)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    previous: list[str] = []
    gaps: list[tuple[int | None, int | None]] = []
    run_start: int | None = None
    count = 0

    def channel_id(cid: int) -> int | None:
        if cid in channel_ids:
            return channel_ids[cid]
        ch = channels.get(cid)
        sch = schemas.get(ch.schema_id) if ch is not None else None
        if ch is None or (sch is None and ch.schema_id != 0):
            known = hil_channel(sc, cid)
            if known is None:
                return None
            ch, sch = known
        if ch.schema_id not in schema_ids and sch is not None:
            schema_ids[ch.schema_id] = writer.register_schema(sch.name, sch.encoding, sch.data)
        channel_ids[cid] = writer.register_channel(
            ch.topic, ch.message_encoding, schema_ids[ch.schema_id], ch.metadata
        )
        return channel_ids[cid]

    try:
        with out:
            for rec in sc.records():
                if isinstance(rec, Message):
                    cid = channel_id(rec.channel_id)
                    if cid is not None:
                        writer.add_message(
                            cid, rec.log_time, rec.data, rec.publish_time, rec.sequence
                        )
                        count += 1
                elif isinstance(rec, Header):
                    writer.start(profile=rec.profile, library=rec.library)
                elif isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, Metadata):
                    if rec.name == RECOVERY:  # folded into this recovery's record
                        previous += [x for x in rec.metadata.get("lost", "").split("; ") if x]
                        gaps += _gaps(rec.metadata.get("gaps", "[]"))
                        continue
                    if rec.name == "run":
                        run_start = _int(rec.metadata.get("start_time_ns"))
                    writer.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Attachment):
                    writer.add_attachment(
                        rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                    )
            lost = previous + [loss.describe(run_start) for loss in sc.losses]
            gaps += [loss.gap for loss in sc.losses]
            info = {"source": src.name, "lost": "; ".join(lost), "gaps": json.dumps(gaps)}
            if sc.torn_at is not None:
                info["torn"] = f"{src.name}: the last {len(sc.data) - sc.torn_at} bytes"
            writer.add_metadata(RECOVERY, info)
            writer.finish()
    except OSError as exc:
        dst.unlink(missing_ok=True)
        raise LogError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return count


def _gaps(text: str) -> list[tuple[int | None, int | None]]:
    try:
        spans = json.loads(text)
        return [(_int(lo), _int(hi)) for lo, hi in spans]
    except (ValueError, TypeError, RecursionError):
        return [(None, None)]  # unreadable: assume the worst, a loss before everything


def _int(text: Any) -> int | None:
    try:
        return int(text) if text is not None else None
    except (ValueError, TypeError):
        return None


def to_trajectory(log: LogData) -> Trajectory:
    """The cycles present on all of /joint_state, /control and /estimator, as a Trajectory."""
    run = log.run
    try:
        controller = run["controller"]
        period = float(run["period_s"])
        bounds = tuple(float(v) for v in json.loads(run["torque_bounds"]))
        n, p = int(run["n"]), int(run["p"])
    except (KeyError, ValueError, TypeError, RecursionError) as exc:
        raise LogError(f"{log.path}: 'run' metadata incomplete or malformed ({exc})") from None
    if not (1 <= n <= MAX_DIM and 1 <= p <= MAX_DIM and len(bounds) == n and period > 0):
        raise LogError(
            f"{log.path}: 'run' metadata malformed: n = {n}, p = {p} (each 1..{MAX_DIM}), "
            f"{len(bounds)} torque bounds, period {period:g} s"
        )
    js = {m["cycle"]: m for m in log.messages(JOINT_STATE)}
    ctl = {m["cycle"]: m for m in log.messages(CONTROL)}
    est = {m["cycle"]: m for m in log.messages(ESTIMATOR)}
    cycles = sorted(js.keys() & ctl.keys() & est.keys())
    by_topic = {JOINT_STATE: js, CONTROL: ctl, ESTIMATOR: est}

    def column(topic: str, key: str, width: int) -> np.ndarray:
        """A state the controller does not declare (SK97 has no phi_c) reads as zeros."""
        msgs = by_topic[topic]
        if cycles and key not in msgs[cycles[0]]:
            return np.zeros((len(cycles), width))
        for c in cycles:
            if len(msgs[c][key]) != width:
                raise LogError(
                    f"{log.path}: {topic} cycle {c}: {key!r} has {len(msgs[c][key])} values, "
                    f"the run's metadata says {width}"
                )
        return np.array([msgs[c][key] for c in cycles], dtype=float).reshape(len(cycles), width)

    # The loop's state and staleness of each cycle (what settling counts); a cycle whose
    # /timing message is missing counts as unknown.
    tm = {m["cycle"]: m for m in log.messages(TIMING)}
    names = {s.name: int(s) for s in LoopState}
    state = np.array(
        [names.get(str(tm[c].get("state")), -1) if c in tm else -1 for c in cycles],
        dtype=np.int64,
    )
    stale = np.array([bool(tm[c].get("stale", 1)) if c in tm else True for c in cycles], bool)
    return Trajectory(
        controller=controller,
        period_s=period,
        t=np.array([js[c]["t"] for c in cycles], dtype=float),
        q=column(JOINT_STATE, "q", n),
        q_d=column(JOINT_STATE, "q_d", n),
        u=column(CONTROL, "u", n),
        tau=column(CONTROL, "tau", n),
        theta_hat=column(ESTIMATOR, "theta_hat", p),
        phi_c=column(ESTIMATOR, "phi_c", p),
        q_c=column(ESTIMATOR, "q_c", n),
        vartheta=column(ESTIMATOR, "vartheta", n),
        torque_bounds=bounds,
        meta={"run": run, "cycles": np.array(cycles, dtype=np.int64), "path": str(log.path)},
        state=state,
        stale=stale,
    )
