"""`hil monitor`: a terminal view of a running loop, from its Zenoh keys and status queryable.

With the rig's identity secret it shows only what the rig signed (see
:mod:`hil.telemetry.identity`) and names whatever else answers as an impostor; without it,
what arrives is shown marked UNVERIFIED.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from ..errors import HilError
from . import identity
from .config import TelemetryConfig, read_secret
from .zenoh_io import open_session

REFRESH_S = 0.2
STATUS_EVERY_S = 1.0
_RED, _YELLOW, _GREEN, _BOLD, _RESET = "\x1b[31m", "\x1b[33m", "\x1b[32m", "\x1b[1m", "\x1b[0m"
_HOME_CLEAR = "\x1b[H\x1b[J"
VERIFIED_FOR_S = 3 * STATUS_EVERY_S  # a verification older than this no longer counts


def _bytes(z: Any) -> bytes | None:
    return None if z is None else bytes(z.to_bytes())


def _json(data: bytes) -> dict[str, Any] | None:
    try:
        msg = json.loads(data)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) else None


class MonitorView:
    """The latest sample of each key and the latest status, filled from Zenoh threads.

    With ``secret``, only what the rig signed gets in: a status reply tagged for the
    challenge it answers, and samples of the run that status named, newer than it and
    than the last one kept for their key; each verified status drops what is older than
    itself, so nothing shown predates the last verification. Bad tags are counted as the
    impostor's.
    """

    def __init__(self, rig: str, secret: bytes | None = None) -> None:
        self.rig = rig
        self.ident = None if secret is None else identity.Identity(secret)
        self.latest: dict[str, dict[str, Any]] = {}
        self.status: dict[str, Any] | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=5)
        self.lock = threading.Lock()
        self.last_rx = 0.0
        self.verified_at: float | None = None
        self.forged_replies = 0
        self.forged_samples = 0
        self.queries_done = 0
        self._seq_floor = 0
        self._last_seq: dict[str, int] = {}

    def on_sample(self, sample: Any) -> None:
        key_expr = str(sample.key_expr)
        key = key_expr.rsplit("/", 1)[-1]
        payload = bytes(sample.payload.to_bytes())
        if self.ident is not None:
            signed = self.ident.open_sample(key_expr, payload, _bytes(sample.attachment))
            with self.lock:
                if signed is None:
                    self.forged_samples += 1
                    return
                run, seq = signed
                current = self.status is not None and self.status.get("run_id") == run
                if not current or seq < self._seq_floor or seq <= self._last_seq.get(key, -1):
                    return  # another run's, or older than what is shown: a replay at best
                self._last_seq[key] = seq
        msg = _json(payload)
        if msg is None:
            return
        self.keep(key, msg)

    def keep(self, key: str, msg: dict[str, Any]) -> None:
        """A sample that passed the checks (a bridge forwards it as well)."""
        with self.lock:
            self.latest[key] = msg
            if key == "events":
                self.events.append(msg)
            self.last_rx = time.monotonic()

    def on_reply(self, nonce: bytes, reply: Any) -> None:
        if reply.ok is None:
            return
        payload = bytes(reply.ok.payload.to_bytes())
        status = _json(payload)
        key = f"hil/{self.rig}/status"
        if self.ident is not None and (
            status is None
            or not self.ident.status_ok(key, nonce, payload, _bytes(reply.ok.attachment))
        ):
            with self.lock:
                self.forged_replies += 1
            return
        if status is None:
            return
        with self.lock:
            if self.ident is not None:
                if self.status is None or self.status.get("run_id") != status.get("run_id"):
                    self.latest.clear()  # a new run: what the last one said is not its
                    self._last_seq.clear()
                self._seq_floor = int(status.get("seq") or 0)
                for old in [k for k, seq in self._last_seq.items() if seq < self._seq_floor]:
                    self.latest.pop(old, None)  # e.g. held back by a relay, or just in flight
                self.verified_at = time.monotonic()
            self.status = status
            self.last_rx = time.monotonic()

    def on_query_done(self) -> None:
        with self.lock:
            self.queries_done += 1

    def received(self) -> bool:
        with self.lock:
            return bool(self.latest) or self.status is not None

    def impostor(self) -> bool:
        """Whether something failed the identity check and the rig itself has not answered."""
        with self.lock:
            return (self.forged_replies + self.forged_samples) > 0 and self.verified_at is None

    def identity_line(self, colour: bool, now: float | None = None) -> str:
        with self.lock:
            verified_at, forged = self.verified_at, (self.forged_replies, self.forged_samples)
            run = (self.status or {}).get("run_id")
        if self.ident is None:
            return _paint(
                "identity UNVERIFIED: no identity secret (hil monitor --config FILE with "
                "telemetry.identity_secret), anyone on the endpoint could be answering",
                _YELLOW,
                colour,
            )
        failed = (
            f"{forged[0]} status replies and {forged[1]} samples on hil/{self.rig}/* failed "
            "the identity check"
        )
        if verified_at is None:
            if any(forged):
                return _paint(f"IMPOSTOR: {failed}: not the rig, nothing of it shown", _RED, colour)
            return _paint("identity not verified yet", _YELLOW, colour)
        age = (time.monotonic() if now is None else now) - verified_at
        if age > VERIFIED_FOR_S:
            line = _paint(f"identity LOST: no verified status for {age:.0f} s", _RED, colour)
        else:
            line = _paint(f"identity VERIFIED, run {run}", _GREEN, colour)
        if any(forged):
            line += "\n" + _paint(f"IMPOSTOR also answering: {failed}", _RED, colour)
        return line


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


_FEEDBACK_COLUMNS = (("dq", "dq [deg/s]"), ("tau_meas", "tau_m [N m]"), ("temp_c", "temp [°C]"))
_FEEDBACK_FORMAT = {
    "dq": lambda v: f"{math.degrees(v):+.1f}",
    "tau_meas": lambda v: f"{v:+.2f}",
    "temp_c": lambda v: f"{v:.1f}",
}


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
    lines = [_paint(head, _BOLD, colour), view.identity_line(colour), ""]
    if view.ident is not None and view.verified_at is None:
        return "\n".join(lines)
    ctl = latest.get("control", {})
    bounds = status.get("torque_bounds") or []
    # the feedback the drives measure, where the run records it (optional /joint_state fields)
    extra = [(k, h) for k, h in _FEEDBACK_COLUMNS if k in st]
    lines.append(
        f"{'joint':>5} {'q [deg]':>10} {'q_d [deg]':>10} {'err [deg]':>10} "
        f"{'u [N m]':>10} {'tau [N m]':>10} {'bound':>8}" + "".join(f" {h:>11}" for _, h in extra)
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
        for key, _ in extra:
            v = st[key][i] if i < len(st[key]) else None
            cells.append(f"{'-' if v is None else _FEEDBACK_FORMAT[key](v):>11}")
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
    rig: str,
    connect: str | Sequence[str],
    once: bool = False,
    timeout: float = 5.0,
    out: IO[str] | None = None,
    *,
    tel: TelemetryConfig | None = None,
) -> int:
    """Show the view until Ctrl-C (or, with ``once``, one snapshot); HilError on silence.

    ``tel`` brings the connecting side's TLS, credentials and identity secret; its
    listening side (ACL, password dictionary) is the rig's business, not applied here.
    """
    out = out or sys.stdout
    endpoints = (connect,) if isinstance(connect, str) else tuple(connect)
    cfg = dataclasses.replace(
        tel or TelemetryConfig(),
        rig=rig,
        mode="peer",
        listen=(),
        connect=endpoints,
        usrpwd_dictionary=None,
        access_control=None,
    )
    secret = None if cfg.identity_secret is None else read_secret(Path(cfg.identity_secret))
    view = MonitorView(rig, secret)
    session = open_session(cfg)
    try:
        with session.declare_subscriber(f"hil/{rig}/*", view.on_sample):
            return _watch(session, view, out, once, timeout, ", ".join(endpoints))
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()


def _query(session: Any, view: MonitorView) -> None:
    """Ask every queryable on the status key, each with a fresh challenge."""
    import zenoh

    nonce = identity.challenge()
    session.get(
        f"hil/{view.rig}/status",
        zenoh.handlers.Callback(functools.partial(view.on_reply, nonce), view.on_query_done),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        payload=nonce,
        timeout=STATUS_EVERY_S,
    )


def _watch(
    session: Any, view: MonitorView, out: IO[str], once: bool, timeout: float, connect: str
) -> int:
    colour = not once and out.isatty()
    started = time.monotonic()
    next_query = 0.0
    if not once:  # not a blank screen while the loop is not up yet
        print(
            f"hil monitor: waiting for telemetry on hil/{view.rig}/* from {connect} "
            f"(gives up after {timeout:g} s)",
            file=out,
            flush=True,
        )
    while True:
        now = time.monotonic()
        if now >= next_query:
            _query(session, view)
            next_query = now + (0.25 if once else STATUS_EVERY_S)
        if once:
            with view.lock:
                ready = "state" in view.latest and view.status is not None and view.queries_done
            late = now - started > timeout
            if ready or (late and (view.received() or view.impostor())):
                print(render(view, colour=False), file=out)
                if view.impostor():
                    raise HilError(
                        f"an impostor answers on hil/{view.rig}/* from {connect}: "
                        f"{view.forged_replies} status replies and {view.forged_samples} "
                        "samples failed the identity check, and the rig itself did not answer "
                        "(or it runs with another telemetry.identity_secret, or none)"
                    )
                return 0
        elif view.received() or view.impostor():
            silent = now - view.last_rx
            text = render(view, colour)
            with view.lock:
                stopped = any(e.get("code") == "stop" for e in view.events)
            if stopped:  # the loop's last event: nothing more will come
                print(_HOME_CLEAR + text + "\n\n(the loop stopped)", file=out, flush=True)
                return 0
            print(_HOME_CLEAR + text, file=out, flush=True)
            if silent > timeout:
                raise HilError(
                    f"no telemetry on hil/{view.rig}/* for {silent:.0f} s (--timeout "
                    f"{timeout:g}): the loop ended without its stop event reaching the monitor,"
                    " or the link is down"
                )
        if not (view.received() or view.impostor()) and now - started > timeout:
            raise HilError(
                f"no telemetry on hil/{view.rig}/* from {connect} within {timeout:g} s "
                "(is the loop running with telemetry enabled, and is --rig right?)"
            )
        time.sleep(REFRESH_S if not once else 0.05)
