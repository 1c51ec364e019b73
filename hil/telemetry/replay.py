"""`hil replay`: a recorded run summarized, plotted, exported, re-published or re-run.

Also registers `hil monitor` (see :mod:`hil.telemetry.monitor`), so the main CLI only
calls :func:`add_replay_parser` and :func:`add_monitor_parser`.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..cliargs import finite, plot_path, port_number, positive, rig_name, seconds
from ..config import MAX_DURATION_S, check_dimensions
from ..errors import ConfigError, LogError
from ..loaders import load_controller_table, load_robot_table
from ..settling import settling_lines
from ..trajectory import Trajectory, format_table, summarize, trajectory_settling
from .config import KEY_SEGMENT, TelemetryConfig
from .mcap_io import LogData, read_logs, recover, to_trajectory
from .messages import (
    CAN_META,
    CONTROL,
    ESTIMATOR,
    EVENTS,
    FIELDS,
    JOINT_STATE,
    TIMING,
    TOPICS,
    dumps,
)
from .naming import free_name

DEFAULT_ENDPOINT = TelemetryConfig().listen[0]


def summary(log: LogData, settle_band_deg: float = 1.0) -> str:
    """The `hil paper` table for the logged run, then its settling and final error worded
    as the run's own summary words them (:func:`hil.settling.settling_lines`)."""
    traj = to_trajectory(log)
    table = format_table({traj.controller: summarize(traj, settle_band_deg)})
    return "\n".join([table, *run_settling_lines(log, traj, settle_band_deg)])


def run_settling_lines(log: LogData, traj: Trajectory, settle_band_deg: float = 1.0) -> list[str]:
    """What the run summary said of settling, from the log: its cycles with the state and
    staleness the loop recorded, the last fault event's reason, the configured duration."""
    faults = [e["code"] for e in log.messages(EVENTS) if str(e["code"]).startswith("fault_")]
    cycles = traj.meta.get("cycles")
    try:
        duration: float | None = float(log.config["run"]["duration_s"])
    except (LogError, KeyError, TypeError, ValueError):  # an old or hand-made log: unknown
        duration = None
    if duration is not None and not math.isfinite(duration):
        duration = None
    return settling_lines(
        trajectory_settling(traj, settle_band_deg),
        fault_reason=faults[-1].removeprefix("fault_").upper() if faults else "",
        last_cycle=int(cycles[-1]) if cycles is not None and len(cycles) else -1,
        period_s=traj.period_s,
        duration_s=duration,
    )


def plot(log: LogData, png: Path) -> None:
    from ..plots import outcome, plot_run

    traj = to_trajectory(log)
    events = sorted(log.messages(EVENTS), key=lambda e: e["t"])
    title = f"{log.path.name} — {traj.controller} — {outcome(events)}"
    plot_run(traj, png, events, log.messages(TIMING), title)


def write_csv(log: LogData, out_dir: Path) -> list[Path]:
    """One ``<topic>.csv`` per topic; a list field ``q`` becomes columns ``q_0 [rad], q_1
    [rad], ...``."""
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogError(f"{out_dir}: cannot create the CSV folder: {exc.strerror or exc}") from None
    written = []
    for topic in TOPICS:
        msgs = log.messages(topic)
        first = msgs[0] if msgs else dict.fromkeys(FIELDS[topic], 0)
        keys = _keys(topic, first)
        header = _columns(keys, first)
        path = out_dir / f"{topic.strip('/')}.csv"
        try:
            with path.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(header)
                for k, m in enumerate(msgs):
                    cells = _cells(keys, m)
                    if cells is None or len(cells) != len(header):
                        raise LogError(
                            f"{log.path}: {topic} message {k} has other fields or arrays of "
                            "other widths than the first message's"
                        )
                    w.writerow(cells)
        except OSError as exc:
            raise LogError(f"{path}: cannot write: {exc.strerror or exc}") from None
        written.append(path)
    return written


#: CSV header units (the log's own: rad, not the status line's degrees); the estimator's
#: fields are the controller's and carry none here.
CSV_UNITS = {
    "t": "s", "q": "rad", "q_d": "rad", "q_err": "rad", "u": "N m", "tau": "N m",
    "margin": "N m", "lateness_us": "us", "compute_us": "us", "rx_wait_us": "us",
    "dq": "rad/s", "tau_meas": "N m", "temp_c": "degC",
}  # fmt: skip


def _keys(topic: str, first: dict[str, Any]) -> list[str]:
    """The topic's contract fields, then what else its first message carries: the
    estimator's are the controller's own state (L00 and SK97 have no ``phi_c``), the joint
    state's the feedback its drives measure (``dq``, ``tau_meas``, ``temp_c``)."""
    base = [k for k in FIELDS[topic] if topic != ESTIMATOR or k in ("t", "cycle")]
    return base + [k for k in first if k not in base]


def _columns(keys: list[str], msg: dict[str, Any]) -> list[str]:
    cols: list[str] = []
    for key in keys:
        v = msg[key]
        unit = f" [{CSV_UNITS[key]}]" if key in CSV_UNITS else ""
        names = [f"{key}_{i}" for i in range(len(v))] if isinstance(v, list) else [key]
        cols += [name + unit for name in names]
    return cols


def _cells(keys: list[str], msg: dict[str, Any]) -> list[Any] | None:
    """``keys``' values in order; None when the message lacks one."""
    cells: list[Any] = []
    for key in keys:
        if key not in msg:
            return None
        v = msg[key]
        for x in v if isinstance(v, list) else (v,):
            cells.append(int(x) if isinstance(x, bool) else x)
    return cells


def publish(
    log: LogData,
    tel_cfg: TelemetryConfig,
    rate: float = 1.0,
    start: float | None = None,
    end: float | None = None,
    rig: str | None = None,
    wait_s: float = 1.0,
    starting: Callable[[str], None] | None = None,
) -> int:
    """Re-publish the log on ``hil/<rig>/replay/<topic>`` at its own pace times ``rate``.

    ``starting`` is told where and how many, as the publishing starts: a stop signal from
    there on is raised again saying how many were published.

    ``start``/``end`` select by message time ``t`` (s from the run's start); ``rig``
    defaults to the log's. Waits up to ``wait_s`` for a subscriber so the start is not
    lost. Returns the number of messages published.
    """
    import zenoh

    from .zenoh_io import open_session

    if not rate > 0:
        raise ConfigError(f"--rate must be positive, got {rate:g}")
    lo = -math.inf if start is None else start
    hi = math.inf if end is None else end
    msgs = sorted(
        ((m["t"], topic, m) for topic in TOPICS for m in log.messages(topic) if lo <= m["t"] <= hi),
        key=lambda item: item[0],
    )
    if rig is None:
        rig = log.run.get("rig", tel_cfg.rig)
        if not KEY_SEGMENT.fullmatch(rig):
            raise LogError(f"{log.path}: the log's rig {rig!r} is not a Zenoh key segment")
    base = f"hil/{rig}/replay"
    session = None
    sent = 0
    try:
        if starting is not None:
            starting(f"publishing {len(msgs)} messages on {base}/… at ×{rate:g} (Ctrl-C stops)")
        session = open_session(tel_cfg)
        pubs = {
            topic: session.declare_publisher(
                f"{base}/{topic.strip('/')}", encoding=zenoh.Encoding.APPLICATION_JSON
            )
            for topic in TOPICS
        }
        deadline = time.monotonic() + wait_s
        # A MatchingStatus is always truthy: its .matching says whether a subscriber is there.
        while time.monotonic() < deadline and not any(
            p.matching_status.matching for p in pubs.values()
        ):
            time.sleep(0.02)
        wall0 = time.perf_counter()
        t0 = msgs[0][0] if msgs else 0.0
        for t, topic, m in msgs:
            delay = wall0 + (t - t0) / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            pubs[topic].put(dumps(m))
            sent += 1
    except KeyboardInterrupt as exc:  # said with how far it got (hil.cli prints it)
        why = f"{exc}: " if str(exc) else ""
        raise KeyboardInterrupt(f"{why}published {sent} of {len(msgs)} messages") from None
    finally:
        if session is not None:
            session.close()
    return len(msgs)


@dataclass(frozen=True)
class RerunResult:
    max_abs_du: float  # largest |u - logged u| over the compared cycles, N m
    cycles: int  # compared: the contiguous cycles from the first (a dropped row ends it)
    logged: int
    stopped: str = ""  # why it ended before the last logged cycle, when it did


def rerun(log: LogData) -> RerunResult:
    """Feed each logged ``q`` through a fresh controller built from the logged config.

    A deterministic loop reproduces ``u`` exactly, so anything but 0 means the loop
    did something the controller alone does not explain.
    """
    from ..controllers import make_controller
    from ..model import make_model

    cfg = log.config
    source = str(log.path)
    try:
        table = dict(cfg["robot"])
        if table.get("theta_max") is None and table.get("theta_uncertainty") is None:
            # A log from before θ bounds were required: replay needs no certificate.
            table.pop("theta_max", None)
            table["theta_uncertainty"] = 0.0
        # the model plug-in's [robot.params] and what it computes, as on load
        robot = load_robot_table(table, source)
        gains = load_controller_table(cfg["controller"], source)
        q_d = [float(v) for v in cfg["q_d"]]
        period = float(cfg["period_s"])
        check_dimensions(robot, gains, source)
        controller = make_controller(make_model(robot), gains, period, q_d)
    except KeyError as exc:
        raise LogError(f"{source}: the config metadata lacks {exc}") from None
    except (TypeError, ValueError, ArithmeticError) as exc:  # a ConfigError is a ValueError
        raise LogError(f"{source}: the logged config does not make a controller: {exc}") from None
    logged_u = {m["cycle"]: m["u"] for m in log.messages(CONTROL)}
    timing = {m["cycle"]: m for m in log.messages(TIMING)}
    states = [m for m in log.messages(JOINT_STATE) if m["cycle"] in logged_u]
    # The controller's state after lost data is unknown: the chain ends before it.
    # In integer log-time ns, as the recorder stamps a slot (start_ns + round(t * 1e9)): a
    # float comparison of t with (lo - start_ns) / 1e9 dropped the gap's last whole cycle
    # whenever t * 1e9 rounded down.
    start_ns, limit_ns, stopped = log.start_ns or 0, math.inf, ""
    for lo, why in log.gaps:
        at = -math.inf if lo is None else lo
        if at < limit_ns:
            limit_ns = at
            where = "before the first message"
            if lo is not None:
                where = f"after t = {(lo - start_ns) / 1e9:.3f} s"
            stopped = f"stopped {where}: {why}"
    worst = 0.0
    compared = 0
    for m in states:
        if start_ns + round(m["t"] * 1e9) > limit_ns:
            break
        # Cycle numbers are time slots: a slot skipped in real time is no gap. The chain
        # breaks at a dropped record (the counter is read at drain time, so this stops at or
        # before the first loss) and at a fault (the controller no longer steps).
        tm = timing.get(m["cycle"])
        if tm is None or tm["dropped_records"] or tm.get("state") not in ("RUNNING", "DRY_RUN"):
            break
        if len(m["q"]) != controller.n or len(logged_u[m["cycle"]]) != controller.n:
            raise LogError(f"{source}: cycle {m['cycle']}: q or u is not {controller.n} wide")
        if m["q_d"] != controller.q_d:
            controller.set_target(m["q_d"])
        u = controller.step(m["q"])
        worst = max([worst, *(_diff(a, b) for a, b in zip(u, logged_u[m["cycle"]]))])
        compared += 1
    return RerunResult(worst, compared, len(states), stopped if compared < len(states) else "")


def _diff(a: float, b: float | None) -> float:
    """|a - b|, with a logged null (NaN) matching only a NaN, and any other NaN as inf."""
    if b is None:
        return 0.0 if math.isnan(a) else math.inf
    d = abs(a - b)
    return math.inf if math.isnan(d) else d


# ---------------------------------------------------------------------- CLI


def cmd_replay(args: argparse.Namespace) -> int:
    """Exit 0 for a complete or crash-truncated log; 6 (after the analysis of everything
    readable) for one with damaged chunks. ``--recover`` never overwrites: it writes
    ``<stem>.recovered.mcap``, or ``-2``, ``-3``... when that exists."""
    if not args.publish and (args.rate != 1.0 or args.start is not None or args.end is not None):
        raise ConfigError("--rate, --start and --end apply to --publish only")
    if args.to_bus is None and (args.interface is not None or args.include_host_frames):
        raise ConfigError("--interface and --include-host-frames apply to --to-bus only")
    if args.drives_may_move and not args.include_host_frames:
        raise ConfigError("--drives-may-move applies to --include-host-frames only")
    if args.start is not None and args.end is not None and args.start > args.end:
        raise ConfigError(f"--start {args.start:g} is after --end {args.end:g}: nothing to publish")
    paths: list[Path] = args.file
    if args.recover:
        fixed = []
        for path in paths:
            dst = free_name(path.with_name(f"{path.stem}.recovered.mcap"))
            count = recover(path, dst)
            print(f"recovered {count} messages into {dst}")
            fixed.append(dst)
        paths = fixed
    log = read_logs(paths, can=args.export is not None or args.to_bus is not None)
    if args.export is not None or args.to_bus is not None:
        from . import canreplay

        canreplay.frames(log)  # no /can: one line, before anything else is printed
    for line in _notes(log):
        print(line, file=sys.stderr)
    print(summary(log))
    if args.plot is not None:
        plot(log, args.plot)
        print(f"wrote {args.plot}")
    if args.csv is not None:
        files = write_csv(log, args.csv)
        print(f"wrote {len(files)} CSV files to {args.csv}")
    if args.rerun:
        r = rerun(log)
        print(
            f"rerun: {r.cycles} of {r.logged} cycles through {log.run['controller']}, "
            f"max |u - logged u| = {r.max_abs_du:.3g} N m"
            + (f" ({r.stopped})" if r.stopped else "")
        )
    if args.export is not None:
        count = canreplay.export(log, args.export)
        print(f"wrote {count} CAN frames to {args.export}")
    if args.to_bus is not None:
        count = canreplay.to_bus(
            log,
            args.to_bus,
            args.interface or "socketcan",
            host_frames=args.include_host_frames,
            drives_may_move=args.drives_may_move,
            starting=lambda line: print(line, flush=True),
        )
        which = "" if args.include_host_frames else " (the drives' only, not the host's)"
        print(f"sent {count} CAN frames{which} to {args.to_bus}")
    if args.publish:
        tel = TelemetryConfig(
            listen=tuple(args.listen or (() if args.connect else (DEFAULT_ENDPOINT,))),
            connect=tuple(args.connect or ()),
        )
        count = publish(log, tel, args.rate, args.start, args.end, args.rig,
                        starting=lambda line: print(line, flush=True))  # fmt: skip
        print(f"published {count} messages")
    losses = [loss for f in log.files() for loss in f.losses]
    if losses:
        known = [loss.messages for loss in losses]
        lost = f"{sum(k for k in known if k)} messages" + (" and more" if None in known else "")
        raise LogError(
            f"{log.path}: damaged: {len(losses)} unreadable part(s) skipped ({lost} lost), the "
            "rest analysed above; `hil replay FILE --recover` writes a copy without them"
        )
    return 0


def _notes(log: LogData) -> list[str]:
    """What the reader should know before the figures: damage, torn ends, recovered files,
    parts of a split run not given."""
    lines = [f"warning: {line}" for line in log.loss_lines()]
    for f in log.files():
        if not f.complete:
            end = f" (the last {f.size - f.torn_at} bytes are torn)" if f.torn_at else ""
            lines.append(
                f"note: {f.path} has no footer (recorder killed?); read up to its last complete "
                f"chunk{end} (--recover writes a complete copy)"
            )
        rec = f.recovery
        if rec is not None:
            lost = [x for x in (rec.get("lost", ""), rec.get("torn", "")) if x]
            lines.append(
                f"note: {f.path} was recovered from {rec.get('source', '?')}"
                + (f"; lost there: {'; '.join(lost)}" if lost else "; nothing was lost")
            )
    lines += [f"note: {log.path}: {why}" for _, why in log.part_gaps]
    for f in log.files():
        dropped = f.metadata.get(CAN_META, {}).get("dropped", "0")
        if dropped != "0":
            lines.append(
                f"warning: {f.path}: /can lacks {dropped} frames the full capture ring "
                "dropped (log.can_ring)"
            )
    if not log.parts and log.part_index is not None:
        lines.append(
            f"note: {log.path} is part {log.part_index} of a split run; give all its parts "
            "(FILE FILE_1 FILE_2 ...) to analyse the whole run"
        )
    return lines


def add_replay_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("replay", help="summarize, plot, export or re-publish a run's log")
    p.add_argument(
        "file",
        type=Path,
        nargs="+",
        help="MCAP log written by the loop, or the parts of a split one",
    )
    p.add_argument(
        "--plot", type=plot_path, metavar="PNG", help="plot the run (paper layout; .png/.pdf/.svg)"
    )
    p.add_argument("--csv", type=Path, metavar="DIR", help="write one CSV per topic")
    p.add_argument("--rerun", action="store_true", help="re-run the controller on the logged q")
    p.add_argument(
        "--export",
        type=_export_path,
        metavar="FILE",
        help="write the log's /can frames as .asc, .blf or .log (candump), by python-can",
    )
    p.add_argument(
        "--to-bus",
        metavar="CHANNEL",
        help="play the drives' /can frames onto a CAN bus with their timing (as can.player)",
    )
    p.add_argument(
        "--interface",
        default=None,
        help="python-can interface of --to-bus (default: socketcan)",
    )
    p.add_argument(
        "--include-host-frames",
        action="store_true",
        help="--to-bus also plays what the host sent (ENABLE, limits, torques: drives that "
        "take them move open loop); refused where anything is heard on the bus first",
    )
    p.add_argument(
        "--drives-may-move",
        action="store_true",
        help="--include-host-frames onto a bus where drives answer: they obey the log's "
        "commands with no feedback, soft limits or tau_max",
    )

    p.add_argument(
        "--recover",
        action="store_true",
        help="first rewrite a truncated or damaged log as FILE.recovered (never overwritten)",
    )
    p.add_argument("--publish", action="store_true", help="re-publish on hil/<rig>/replay/...")
    p.add_argument("--rate", type=positive, default=1.0, help="replay speed factor (default 1)")
    p.add_argument("--start", type=finite, default=None, metavar="S", help="from t = S s")
    p.add_argument("--end", type=finite, default=None, metavar="S", help="up to t = S s")
    p.add_argument(
        "--rig", type=rig_name, default=None, help="rig name in the keys (default: the log's)"
    )
    p.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help=f"default {DEFAULT_ENDPOINT}"
    )
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="e.g. a router")
    p.set_defaults(func=cmd_replay)


def _export_path(text: str) -> Path:
    from .canreplay import export_path

    return export_path(text)


def add_monitor_parser(subparsers: Any) -> None:
    p = subparsers.add_parser("monitor", help="watch a running loop's telemetry")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a [telemetry] table (a run config, or a file of that table): rig, endpoints, "
        "TLS, credentials and the identity secret that tells the rig from an impostor",
    )
    p.add_argument(
        "--rig",
        type=rig_name,
        default=None,
        help=f"rig name (default: the config's, or {TelemetryConfig().rig})",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"the loop's endpoint, repeatable (default: the config's, or {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument(
        "--foxglove",
        action="store_true",
        help="serve the telemetry to Foxglove (WebSocket, foxglove-sdk) instead of the "
        "terminal view, until Ctrl-C",
    )
    p.add_argument(
        "--port",
        type=port_number,
        default=8765,
        metavar="P",
        help="--foxglove: the port on 127.0.0.1 (default: 8765; 0: any free one, printed)",
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="--foxglove: a browser origin admitted (repeatable, e.g. https://app.foxglove.dev;"
        " default: none; a client that sends no Origin, not a web page, is admitted)",
    )
    p.add_argument(
        "--timeout",
        type=seconds(MAX_DURATION_S),
        default=5.0,
        metavar="S",
        help="give up after S s of silence, before the first sample or after the last"
        " (default: 5); the loop's stop event ends the monitor at once (exit 0)",
    )
    p.set_defaults(func=cmd_monitor)


def cmd_monitor(args: argparse.Namespace) -> int:
    from .config import load_telemetry, monitor_endpoints
    from .monitor import run_monitor

    tel = TelemetryConfig() if args.config is None else load_telemetry(args.config)
    connect = args.connect or tel.connect or monitor_endpoints(tel.listen) or (DEFAULT_ENDPOINT,)
    rig = args.rig or tel.rig
    if args.foxglove:
        if args.once:
            raise ConfigError("--once and --foxglove do not go together")
        from .foxglove_live import serve

        return serve(rig, connect, args.port, tel, allowed_origins=args.allow_origin)
    if args.port != 8765 or args.allow_origin:
        raise ConfigError("--port and --allow-origin apply to --foxglove only")
    return run_monitor(rig, connect, once=args.once, timeout=args.timeout, tel=tel)
