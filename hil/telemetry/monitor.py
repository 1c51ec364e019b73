"""`hil monitor`: a terminal view of a running loop, from its Zenoh keys and status queryable.

With the rig's identity secret it shows only what the rig signed (see
:mod:`hil.telemetry.identity`) and names whatever else answers as an impostor; without it,
what arrives is shown marked UNVERIFIED.

Whoever reaches the endpoint can publish anything: every sample is checked against its
topic's contract (:func:`~hil.telemetry.messages.check_message`, as `hil replay` checks a
log), every status reply against what the rig's status holds, before it is kept; what
fails is dropped and counted (the view says how many, and the last one's fault).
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
from .messages import (
    CONTROL,
    EVENTS,
    JOINT_STATE,
    LIVE_KEYS,
    check_message,
    is_number,
    is_numbers,
)
from .zenoh_io import open_session

REFRESH_S = 0.2
STATUS_EVERY_S = 1.0
_RED, _YELLOW, _GREEN, _BOLD, _RESET = "\x1b[31m", "\x1b[33m", "\x1b[32m", "\x1b[1m", "\x1b[0m"
_HOME_CLEAR = "\x1b[H\x1b[J"
VERIFIED_FOR_S = 3 * STATUS_EVERY_S  # a verification older than this no longer counts
#: Bounds on what a peer may send; the rig's samples and status are a few kB, its arrays
#: one value per joint or parameter, its integers cycle numbers and counters.
MAX_PAYLOAD = 1 << 20
MAX_ARRAY = 1024
_INT_DIGITS = 19
_TEXT_SHOWN = 200  # characters of a peer's string shown
_VALUES_SHOWN = 64  # values of an array shown on one line
_TOPIC_OF = {key: topic for topic, key in LIVE_KEYS.items()}
_FEEDBACK = ("dq", "tau_meas", "temp_c")  # optional /joint_state fields (drive feedback)


def _bytes(z: Any) -> bytes | None:
    return None if z is None else bytes(z.to_bytes())


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > _INT_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits")
    return int(text)


def _load(data: bytes) -> Any:
    """The JSON value of a payload; ValueError saying why for anything else."""
    if len(data) > MAX_PAYLOAD:
        raise ValueError(f"{len(data)} bytes, more than {MAX_PAYLOAD}")
    try:
        return json.loads(data, parse_int=_parse_int)
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as exc:  # also UnicodeDecodeError
        raise ValueError(f"not JSON ({exc})") from None


def _is_num(v: Any) -> bool:
    return type(v) in (int, float)


def _too_long(msg: dict[str, Any]) -> str | None:
    for key, v in msg.items():
        if type(v) is list and len(v) > MAX_ARRAY:
            return f"{key!r} has {len(v)} values, more than {MAX_ARRAY}"
    return None


def _same_length(msg: dict[str, Any], keys: Sequence[str]) -> str | None:
    present = [k for k in keys if k in msg]
    if len({len(msg[k]) for k in present}) > 1:
        return f"{', '.join(map(repr, present))} differ in length"
    return None


def sample_problem(key: str, msg: Any) -> str | None:
    """What is wrong with a decoded sample on ``hil/<rig>/<key>``, or None: its topic's
    contract (:func:`check_message`), arrays of at most :data:`MAX_ARRAY` values, one
    per joint alike in a message, and the optional feedback fields as numbers."""
    topic = _TOPIC_OF.get(key)
    if topic is None:
        return "not a telemetry key"
    problem = check_message(topic, msg)
    if problem is not None:
        return problem
    problem = _too_long(msg)
    if problem is None and topic == JOINT_STATE:
        for name in _FEEDBACK:
            if name in msg and not is_numbers(msg[name]):
                return f"{name!r} is not an array of numbers"
        problem = _same_length(msg, ("q", "q_d", "q_err", *_FEEDBACK))
    elif problem is None and topic == CONTROL:
        problem = _same_length(msg, ("u", "tau", "clamped", "margin"))
    return problem


_STATS = ("p50", "p99", "max")


def _is_stats(v: Any) -> bool:
    return type(v) is dict and all(k in v and is_number(v[k]) for k in _STATS)


_STATUS_FIELDS: dict[str, tuple[bool, Any, str]] = {  # required, check, what
    "controller": (True, lambda v: type(v) is str, "a string"),
    "state": (True, lambda v: type(v) is str, "a string"),
    "run_id": (True, lambda v: type(v) is str, "a string"),
    "torque_bounds": (True, is_numbers, "an array of numbers"),
    "faults": (True, lambda v: type(v) is list, "an array"),
    "counters": (True, lambda v: type(v) is dict, "an object"),
    "timing": (True, lambda v: type(v) is dict, "an object"),
    "rig": (False, lambda v: type(v) is str, "a string"),
    "node": (False, lambda v: type(v) is str, "a string"),
    "joints": (False, lambda v: type(v) is list and all(type(x) is str for x in v), "names"),
    "log_path": (False, lambda v: v is None or type(v) is str, "a string or null"),
    "seq": (False, lambda v: v is None or type(v) is int, "an integer or null"),
}


def status_problem(msg: Any) -> str | None:
    """What is wrong with a decoded status reply, or None: the fields and types of what
    the rig's status queryable answers
    (:meth:`~hil.telemetry.consumer.Consumer.status`), each fault an ``/events`` message."""
    if type(msg) is not dict:
        return f"not a JSON object but {type(msg).__name__}"
    for key, (required, ok, what) in _STATUS_FIELDS.items():
        if key not in msg:
            if required:
                return f"no {key!r}"
        elif not ok(msg[key]):
            return f"{key!r} is not {what}"
    problem = _too_long(msg)
    if problem is not None:
        return problem
    for i, fault in enumerate(msg["faults"]):
        problem = check_message(EVENTS, fault)
        if problem is not None:
            return f"fault {i}: {problem}"
    counters = msg["counters"]
    for key in ("cycles", "missed", "stale", "dropped_records"):
        if type(counters.get(key)) is not int:
            return f"counter {key!r} is not an integer"
    timing = msg["timing"]
    if type(timing.get("window")) is not int:
        return "timing 'window' is not an integer"
    for key in ("lateness_us", "compute_us"):
        if not _is_stats(timing.get(key)):
            return f"timing {key!r} is not p50, p99 and max in numbers"
    return None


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
        self.last_rx: float | None = None  # when the last sample or status was kept
        self.verified_at: float | None = None
        self.forged_replies = 0
        self.forged_samples = 0
        self.queries_done = 0
        self.malformed_samples = 0
        self.malformed_replies = 0
        self.malformed_last = ""  # what was wrong with the last one dropped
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
        try:
            msg = _load(payload)
        except ValueError as exc:
            problem: str | None = str(exc)
        else:
            problem = sample_problem(key, msg)
        if problem is not None:
            self._drop(key_expr, problem, reply=False)
            return
        if self.ident is not None:
            with self.lock:
                self._last_seq[key] = max(seq, self._last_seq.get(key, -1))
        self.keep(key, msg)

    def _drop(self, what: str, problem: str, *, reply: bool) -> None:
        with self.lock:
            if reply:
                self.malformed_replies += 1
            else:
                self.malformed_samples += 1
            self.malformed_last = f"{what}: {problem}"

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
        key = f"hil/{self.rig}/status"
        if self.ident is not None and not self.ident.status_ok(
            key, nonce, payload, _bytes(reply.ok.attachment)
        ):
            with self.lock:
                self.forged_replies += 1
            return
        try:
            status = _load(payload)
        except ValueError as exc:
            problem: str | None = str(exc)
        else:
            problem = status_problem(status)
        if problem is not None:
            self._drop(f"{key} reply", problem, reply=True)
            return
        with self.lock:
            if self.ident is not None:
                if self.status is None or self.status.get("run_id") != status.get("run_id"):
                    self.latest.clear()  # a new run: what the last one said is not its
                    self._last_seq.clear()
                self._seq_floor = status.get("seq") or 0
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
            line = _paint(f"identity VERIFIED, run {_text(run)}", _GREEN, colour)
        if any(forged):
            line += "\n" + _paint(f"IMPOSTOR also answering: {failed}", _RED, colour)
        return line


def _paint(text: str, code: str, colour: bool) -> str:
    return f"{code}{text}{_RESET}" if colour else text


def _text(v: Any) -> str:
    """A peer's string as shown: printable characters only (no terminal control
    sequences, no lone surrogates), at most :data:`_TEXT_SHOWN` of them."""
    s = v if isinstance(v, str) else str(v)
    if len(s) > _TEXT_SHOWN:
        s = s[:_TEXT_SHOWN] + "…"
    return "".join(c if c.isprintable() else "?" for c in s)


def _num(v: Any, spec: str) -> str:
    """A number formatted, or "-" for none (or anything else)."""
    return format(v, spec) if _is_num(v) else "-"


def _int(v: Any) -> str:
    return str(v) if type(v) is int else _num(v, "g")


def _at(values: Any, i: int) -> Any:
    return values[i] if isinstance(values, list) and 0 <= i < len(values) else None


def _vec(values: Any, fmt: str = "{:+.3f}") -> str:
    if not isinstance(values, list):
        return "-"
    shown = ", ".join(fmt.format(v) if _is_num(v) else "null" for v in values[:_VALUES_SHOWN])
    more = len(values) - _VALUES_SHOWN
    return shown + (f", … {more} more" if more > 0 else "")


def _stats(d: Any) -> str:
    if not isinstance(d, dict) or not all(_is_num(d.get(k)) for k in _STATS):
        return "-"
    return f"{d['p50']:.0f} / {d['p99']:.0f} / {d['max']:.0f} us"


def _dict(v: Any) -> dict[str, Any]:
    return v if isinstance(v, dict) else {}


_FEEDBACK_COLUMNS = (("dq", "dq [deg/s]"), ("tau_meas", "tau_m [N m]"), ("temp_c", "temp [°C]"))
_FEEDBACK_FORMAT = {
    "dq": lambda v: f"{math.degrees(v):+.1f}",
    "tau_meas": lambda v: f"{v:+.2f}",
    "temp_c": lambda v: f"{v:.1f}",
}


def render(view: MonitorView, colour: bool) -> str:
    """The view as text (ANSI colours when ``colour``); pure, so it can be tested.

    What it is given has passed :func:`sample_problem` and :func:`status_problem`; it
    still copes with partial messages and rows of another joint count, and shows a
    peer's strings only as printable text.
    """
    with view.lock:
        latest = dict(view.latest)
        status = view.status or {}
        events = list(view.events)
        malformed = (view.malformed_samples, view.malformed_replies, view.malformed_last)
    tim = _dict(latest.get("timing"))
    state = _text(tim.get("state") or status.get("state") or "?")
    state_colour = {"RUNNING": _GREEN, "FAULT": _RED}.get(state, _YELLOW)
    st = _dict(latest.get("state"))
    head = (
        f"hil monitor  rig {view.rig}  controller {_text(status.get('controller', '?'))}  "
        f"state {_paint(state, state_colour, colour)}"
    )
    if st:
        head += f"  t = {_num(st.get('t'), '.3f')} s  cycle {_int(st.get('cycle'))}"
    lines = [_paint(head, _BOLD, colour), view.identity_line(colour)]
    if any(malformed[:2]):
        lines.append(
            _paint(
                f"dropped as malformed: {malformed[0]} samples, {malformed[1]} status replies"
                f" (last: {_text(malformed[2])})",
                _YELLOW,
                colour,
            )
        )
    lines.append("")
    if view.ident is not None and view.verified_at is None:
        return "\n".join(lines)
    ctl = _dict(latest.get("control"))
    bounds = status.get("torque_bounds") or []
    # the feedback the drives measure, where the run records it (optional /joint_state fields)
    extra = [(k, h) for k, h in _FEEDBACK_COLUMNS if isinstance(st.get(k), list)]
    lines.append(
        f"{'joint':>5} {'q [deg]':>10} {'q_d [deg]':>10} {'err [deg]':>10} "
        f"{'u [N m]':>10} {'tau [N m]':>10} {'bound':>8}" + "".join(f" {h:>11}" for _, h in extra)
    )
    rows = st.get("q") if isinstance(st.get("q"), list) else ctl.get("u")
    for i in range(min(len(rows), MAX_ARRAY) if isinstance(rows, list) else 0):
        cells = [f"{i + 1:>5}"]
        for key in ("q", "q_d", "q_err"):
            v = _at(st.get(key), i)
            cells.append(f"{f'{math.degrees(v):+.3f}' if _is_num(v) else '-':>10}")
        u, tau, bound = _at(ctl.get("u"), i), _at(ctl.get("tau"), i), _at(bounds, i)
        clamped = _at(ctl.get("clamped"), i) is True
        torque = " ".join(f"{_num(v, '+.2f'):>10}" for v in (u, tau))
        if _is_num(u) and _is_num(bound):
            if clamped or abs(u) >= bound:
                torque = _paint(torque, _RED, colour)
            elif abs(u) >= 0.9 * bound:
                torque = _paint(torque, _YELLOW, colour)
        cells.append(torque)
        cells.append(f"{_num(bound, 'g'):>8}")
        for key, _ in extra:
            v = _at(st[key], i)
            cells.append(f"{_FEEDBACK_FORMAT[key](v) if _is_num(v) else '-':>11}")
        lines.append(" ".join(cells))
    est = _dict(latest.get("estimator"))
    lines += [
        "",
        f"theta_hat  {_vec(est.get('theta_hat'))}    phi_c  {_vec(est.get('phi_c'))}",
    ]
    timing = _dict(status.get("timing"))
    if tim:
        lines.append(
            f"last cycle  lateness {_num(tim.get('lateness_us'), '.0f')} us"
            f"  compute {_num(tim.get('compute_us'), '.0f')} us"
            f"  rx wait {_num(tim.get('rx_wait_us'), '.0f')} us"
        )
    lines.append(
        f"p50 / p99 / max over {_int(timing.get('window', 0))} cycles  "
        f"lateness {_stats(timing.get('lateness_us'))}  compute {_stats(timing.get('compute_us'))}"
    )
    c = _dict(status.get("counters"))
    if c:
        lines.append(
            f"cycles {_int(c.get('cycles'))}  missed {_int(c.get('missed'))}  "
            f"stale {_int(c.get('stale'))}  "
            f"dropped records {_int(c.get('dropped_records'))}"
        )
    faults = status.get("faults")
    faults = [_dict(f) for f in faults] if isinstance(faults, list) else []
    lines.append("")
    lines.append(_paint(f"faults: {len(faults)}", _RED, colour) if faults else "faults: none")
    for f in faults[-3:]:
        line = f"  t={_num(f.get('t'), '.3f')} {_text(f.get('code'))}: {_text(f.get('text'))}"
        lines.append(_paint(line, _RED, colour))
    if events:
        lines.append("recent events:")
        lines += [
            f"  t={_num(e.get('t'), '.3f')} [{_text(e.get('level'))}] {_text(e.get('code'))}: "
            f"{_text(e.get('text'))}"
            for e in events
        ]
    if status.get("log_path"):
        lines.append(f"log: {_text(status['log_path'])}")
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
        multicast_scouting=False,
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


def _dropped(view: MonitorView) -> str:
    """What the view dropped as malformed, for an error line ("" if nothing)."""
    with view.lock:
        samples, replies, last = view.malformed_samples, view.malformed_replies, view.malformed_last
    if not (samples or replies):
        return ""
    return (
        f"; dropped as malformed: {samples} samples, {replies} status replies (last: {_text(last)})"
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
            with view.lock:
                last_rx = view.last_rx
            # nothing genuine yet (only an impostor): silent since the monitor started
            silent = now - (started if last_rx is None else last_rx)
            text = render(view, colour)
            with view.lock:
                stopped = any(e.get("code") == "stop" for e in view.events)
            if stopped:  # the loop's last event: nothing more will come
                print(_HOME_CLEAR + text + "\n\n(the loop stopped)", file=out, flush=True)
                return 0
            print(_HOME_CLEAR + text, file=out, flush=True)
            if silent > timeout and last_rx is None:
                raise HilError(
                    f"no telemetry from the rig on hil/{view.rig}/* for {silent:.0f} s "
                    f"(--timeout {timeout:g}): an impostor answers from {connect}: "
                    f"{view.forged_replies} status replies and {view.forged_samples} samples "
                    "failed the identity check (or the rig runs with another "
                    f"telemetry.identity_secret, or none){_dropped(view)}"
                )
            if silent > timeout:
                raise HilError(
                    f"no telemetry on hil/{view.rig}/* for {silent:.0f} s (--timeout "
                    f"{timeout:g}): the loop ended without its stop event reaching the monitor,"
                    f" or the link is down{_dropped(view)}"
                )
        if not (view.received() or view.impostor()) and now - started > timeout:
            raise HilError(
                f"no telemetry on hil/{view.rig}/* from {connect} within {timeout:g} s "
                f"(is the loop running with telemetry enabled, and is --rig right?){_dropped(view)}"
            )
        time.sleep(REFRESH_S if not once else 0.05)
