"""`hil monitor`: a terminal view of a running loop, from its Zenoh keys and status queryable."""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import deque
from typing import IO, Any

from ..errors import HilError
from .config import TelemetryConfig
from .zenoh_io import open_session

REFRESH_S = 0.2
STATUS_EVERY_S = 1.0
_RED, _YELLOW, _GREEN, _BOLD, _RESET = "\x1b[31m", "\x1b[33m", "\x1b[32m", "\x1b[1m", "\x1b[0m"
_HOME_CLEAR = "\x1b[H\x1b[J"


class MonitorView:
    """The latest sample of each key and the latest status, filled from Zenoh threads."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.latest: dict[str, dict[str, Any]] = {}
        self.status: dict[str, Any] | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=5)
        self.lock = threading.Lock()
        self.last_rx = 0.0

    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr).rsplit("/", 1)[-1]
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.latest[key] = msg
            if key == "events":
                self.events.append(msg)
            self.last_rx = time.monotonic()

    def on_reply(self, reply: Any) -> None:
        if reply.ok is None:
            return
        status = json.loads(reply.ok.payload.to_bytes())
        with self.lock:
            self.status = status
            self.last_rx = time.monotonic()

    def received(self) -> bool:
        with self.lock:
            return bool(self.latest) or self.status is not None


def _paint(text: str, code: str, colour: bool) -> str:
    return f"{code}{text}{_RESET}" if colour else text


def _vec(values: Any, fmt: str = "{:+.3f}") -> str:
    if not isinstance(values, list):
        return "-"
    return ", ".join("null" if v is None else fmt.format(v) for v in values)


def _stats(d: dict[str, Any] | None) -> str:
    if not d or d.get("max") is None:
        return "-"
    return f"{d['p50']:.0f} / {d['p99']:.0f} / {d['max']:.0f} us"


def render(view: MonitorView, colour: bool) -> str:
    """The view as text (ANSI colours when ``colour``); pure, so it can be tested."""
    with view.lock:
        latest = dict(view.latest)
        status = view.status or {}
        events = list(view.events)
    state = latest.get("timing", {}).get("state") or status.get("state") or "?"
    state_colour = {"RUNNING": _GREEN, "FAULT": _RED}.get(state, _YELLOW)
    st = latest.get("state", {})
    head = (
        f"hil monitor  rig {view.rig}  controller {status.get('controller', '?')}  "
        f"state {_paint(state, state_colour, colour)}"
    )
    if st:
        head += f"  t = {st['t']:.3f} s  cycle {st['cycle']}"
    lines = [_paint(head, _BOLD, colour), ""]
    ctl = latest.get("control", {})
    bounds = status.get("torque_bounds") or []
    lines.append(
        f"{'joint':>5} {'q [deg]':>10} {'q_d [deg]':>10} {'err [deg]':>10} "
        f"{'u [N m]':>10} {'tau [N m]':>10} {'bound':>8}"
    )
    for i in range(len(st.get("q", ctl.get("u", [])))):
        cells = [f"{i + 1:>5}"]
        for key in ("q", "q_d", "q_err"):
            v = st.get(key, [None] * (i + 1))[i]
            cells.append(f"{'-' if v is None else f'{math.degrees(v):+.3f}':>10}")
        u = ctl.get("u", [None] * (i + 1))[i]
        tau = ctl.get("tau", [None] * (i + 1))[i]
        bound = bounds[i] if i < len(bounds) else None
        clamped = bool(ctl.get("clamped", [False] * (i + 1))[i])
        torque = " ".join(f"{'-' if v is None else f'{v:+.2f}':>10}" for v in (u, tau))
        if u is not None and bound is not None:
            if clamped or abs(u) >= bound:
                torque = _paint(torque, _RED, colour)
            elif abs(u) >= 0.9 * bound:
                torque = _paint(torque, _YELLOW, colour)
        cells.append(torque)
        cells.append(f"{'-' if bound is None else f'{bound:g}':>8}")
        lines.append(" ".join(cells))
    est = latest.get("estimator", {})
    lines += [
        "",
        f"theta_hat  {_vec(est.get('theta_hat'))}    phi_c  {_vec(est.get('phi_c'))}",
    ]
    tim = latest.get("timing", {})
    timing = status.get("timing", {})
    if tim:
        lines.append(
            f"last cycle  lateness {tim['lateness_us']:.0f} us  compute {tim['compute_us']:.0f} us"
            f"  rx wait {tim['rx_wait_us']:.0f} us"
        )
    lines.append(
        f"p50 / p99 / max over {timing.get('window', 0)} cycles  "
        f"lateness {_stats(timing.get('lateness_us'))}  compute {_stats(timing.get('compute_us'))}"
    )
    c = status.get("counters", {})
    if c:
        lines.append(
            f"cycles {c['cycles']}  missed {c['missed']}  stale {c['stale']}  "
            f"dropped records {c['dropped_records']}"
        )
    faults = status.get("faults", [])
    lines.append("")
    lines.append(_paint(f"faults: {len(faults)}", _RED, colour) if faults else "faults: none")
    for f in faults[-3:]:
        lines.append(_paint(f"  t={f['t']:.3f} {f['code']}: {f['text']}", _RED, colour))
    if events:
        lines.append("recent events:")
        lines += [f"  t={e['t']:.3f} [{e['level']}] {e['code']}: {e['text']}" for e in events]
    if status.get("log_path"):
        lines.append(f"log: {status['log_path']}")
    return "\n".join(lines)


def run_monitor(
    rig: str, connect: str, once: bool = False, timeout: float = 5.0, out: IO[str] | None = None
) -> int:
    """Show the view until Ctrl-C (or, with ``once``, one snapshot); HilError on silence."""
    out = out or sys.stdout
    cfg = TelemetryConfig(rig=rig, listen=(), connect=(connect,))
    view = MonitorView(rig)
    session = open_session(cfg)
    try:
        with session.declare_subscriber(f"hil/{rig}/*", view.on_sample):
            return _watch(session, view, out, once, timeout, connect)
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _watch(
    session: Any, view: MonitorView, out: IO[str], once: bool, timeout: float, connect: str
) -> int:
    colour = not once and out.isatty()
    status_key = f"hil/{view.rig}/status"
    started = time.monotonic()
    next_query = 0.0
    while True:
        now = time.monotonic()
        if now >= next_query:
            session.get(status_key, view.on_reply, timeout=STATUS_EVERY_S)
            next_query = now + (0.25 if once else STATUS_EVERY_S)
        if once:
            with view.lock:
                ready = "state" in view.latest and view.status is not None
            if ready or (now - started > timeout and view.received()):
                print(render(view, colour=False), file=out)
                return 0
        elif view.received():
            silent = now - view.last_rx
            text = render(view, colour)
            if silent > timeout:
                text += f"\n\n(no data for {silent:.0f} s)"
            print(_HOME_CLEAR + text, file=out, flush=True)
        if not view.received() and now - started > timeout:
            raise HilError(
                f"no telemetry on hil/{view.rig}/* from {connect} within {timeout:g} s "
                "(is the loop running with telemetry enabled, and is --rig right?)"
            )
        time.sleep(REFRESH_S if not once else 0.05)
