"""The topics a run is recorded and published on, and how one record row becomes messages.

Topic names, field names and units are a contract with Foxglove layouts, `hil replay`
and `hil monitor`: the MCAP file and Zenoh carry the same JSON payloads.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from ..record import SCALAR_FIELDS, LoopState, RecordLayout

JOINT_STATE, CONTROL, ESTIMATOR, TIMING, EVENTS = (
    "/joint_state", "/control", "/estimator", "/timing", "/events",
)  # fmt: skip
ROW_TOPICS = (JOINT_STATE, CONTROL, ESTIMATOR, TIMING)
TOPICS = (*ROW_TOPICS, EVENTS)
#: Raw CAN frames (:mod:`hil.canlog`): recorded when ``[log] can_frames`` says so, not on Zenoh.
CAN = "/can"
# Zenoh key suffix under ``hil/<rig>/`` of each topic.
LIVE_KEYS = {
    JOINT_STATE: "state",
    CONTROL: "control",
    ESTIMATOR: "estimator",
    TIMING: "timing",
    EVENTS: "events",
}
FAULT_LEVELS = frozenset({"error", "fault"})
#: The recorder's ``library`` in the MCAP header starts with this.
LIBRARY = "hil-spsdc"
#: Metadata records besides ``run`` and ``config``: each part of a split log (``index``
#: 0, 1, ... and the ``first`` part's name), and what `hil replay --recover` lost.
PART, RECOVERY = "part", "recovery"
#: Metadata record of a log with ``/can``: ``dropped``, frames the full capture ring refused.
CAN_META = "can"

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_NUMS = {"type": "array", "items": _NUM}
# Field names and JSON types of each topic, in message order.
FIELDS: dict[str, dict[str, dict[str, Any]]] = {
    JOINT_STATE: {"t": _NUM, "cycle": _INT, "q": _NUMS, "q_d": _NUMS, "q_err": _NUMS},
    CONTROL: {
        "t": _NUM,
        "cycle": _INT,
        "u": _NUMS,
        "tau": _NUMS,
        "clamped": {"type": "array", "items": {"type": "boolean"}},
        "margin": _NUMS,
    },
    ESTIMATOR: {
        "t": _NUM,
        "cycle": _INT,
        "theta_hat": _NUMS,
        "phi_c": _NUMS,
        "q_c": _NUMS,
        "vartheta": _NUMS,
    },
    TIMING: {
        "t": _NUM,
        "cycle": _INT,
        "lateness_us": _NUM,
        "compute_us": _NUM,
        "rx_wait_us": _NUM,
        "missed": _INT,
        "dropped_records": _INT,
        "stale": _INT,
        "state": _STR,
    },
    EVENTS: {"t": _NUM, "level": _STR, "code": _STR, "text": _STR},
    CAN: {
        "t": _NUM,
        "bus": _INT,
        "dir": _STR,
        "id": _INT,
        "extended": _BOOL,
        "remote": _BOOL,
        "error": _BOOL,
        "fd": _BOOL,
        "brs": _BOOL,
        "esi": _BOOL,
        "dlc": _INT,
        "data": _STR,
    },
}
_SCHEMA_NAMES = {
    JOINT_STATE: "hil.JointState",
    CONTROL: "hil.Control",
    ESTIMATOR: "hil.Estimator",
    TIMING: "hil.Timing",
    EVENTS: "hil.Event",
    CAN: "hil.CanFrame",
}
_UNITS = "angles in rad, torques in N m, times in s (fields ending _us: microseconds)"
#: What instant each per-cycle topic's values are of (cycle k starts at t = k T_s).
_INSTANTS = {
    JOINT_STATE: "q: sampled at the SYNC of cycle k",
    CONTROL: "u_k computed from q_k and the controller state x_k; tau: u_k after the clamp",
    ESTIMATOR: "the controller state x_k that u_k was computed from (theta_hat_k, phi_c_k, "
    "q_c_k, vartheta_k for SP-SDc-ga), not x_(k+1)",
    TIMING: "cycle k's wake-up, receive wait and compute time",
    EVENTS: "when the loop noticed it, on the cycle clock",
    CAN: "one frame the host sent (dir tx, when its send returned) or received (dir rx, its "
    "reception on the host clock); bus: the run's bus index; data: hex",
}


def topic_fields(topic: str, layout: RecordLayout | None = None) -> dict[str, dict[str, Any]]:
    """Field names and JSON types of ``topic``; ``/estimator`` follows the controller's
    declared state (``layout.state``), SP-SDc-ga's by default; ``/joint_state`` adds the
    feedback the drives measure (``layout.feedback``: ``dq`` rad/s, ``tau_meas`` N m,
    ``temp_c`` °C; null for a joint whose drive does not measure it)."""
    if layout is None or topic not in (ESTIMATOR, JOINT_STATE):
        return FIELDS[topic]
    if topic == JOINT_STATE:
        return FIELDS[topic] | {name: _NUMS for name in layout.feedback}
    return {"t": _NUM, "cycle": _INT} | {name: _NUMS for name, _ in layout.state}


def schema(topic: str, layout: RecordLayout | None = None) -> tuple[str, bytes]:
    """Name and JSON Schema text of ``topic`` (encoding ``jsonschema``, for Foxglove)."""
    props = topic_fields(topic, layout)
    doc = {
        "title": _SCHEMA_NAMES[topic],
        "description": f"{_INSTANTS[topic]}; {_UNITS}",
        "type": "object",
        "properties": props,
        "required": list(props),
    }
    return _SCHEMA_NAMES[topic], json.dumps(doc).encode()


def dumps(msg: dict[str, Any]) -> bytes:
    """Compact strict JSON; a NaN or inf (a diverged controller) is written as null."""
    try:
        return json.dumps(msg, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(_finite(msg), separators=(",", ":")).encode()


def _finite(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list):
        return [_finite(x) for x in v]
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    return v


def check_message(topic: str, msg: Any) -> str | None:
    """What is wrong with a decoded message of ``topic`` (a log may be hostile), or None.

    Every field of :data:`FIELDS` must be there with its JSON type; a number may be null
    (NaN or inf as written by :func:`dumps`) except ``t``, which must be finite. Extra keys
    are allowed. (``json.loads`` makes exact types, so ``type(x) is`` checks suffice.)
    """
    if type(msg) is not dict:
        return f"not a JSON object but {type(msg).__name__}"
    for key, ok, what in _CHECKS[topic]:
        if key not in msg:
            return f"no {key!r}"
        if not ok(msg[key]):
            return f"{key!r} is not {what}"
    if topic == ESTIMATOR:  # the controller's declared state: any names, arrays of numbers
        array, what = _PREDICATES["array number"]
        for key, v in msg.items():
            if key not in ("t", "cycle") and not array(v):
                return f"{key!r} is not {what}"
    if topic == CAN:
        problem = can_frame_problem(msg)
        if problem is not None:
            return problem
    t = msg["t"]
    if t is None or not math.isfinite(t):
        return "'t' is not a finite number"
    return None


_HEX = re.compile(r"(?:[0-9a-fA-F]{2})*")


def can_frame_problem(msg: dict[str, Any]) -> str | None:
    """What makes a typed ``/can`` message no frame a CAN bus carries, or None: an id
    beyond its 11 or 29 bits, a DLC or data beyond 8 (classic) or 64 (FD) bytes, data
    that is not hex, a direction other than tx/rx. Such a frame is neither exported nor
    sent (python-can sends what it is given)."""
    bits = 29 if msg["extended"] else 11
    most = 64 if msg["fd"] else 8
    arb, dlc, data, bus = msg["id"], msg["dlc"], msg["data"], msg["bus"]
    if msg["dir"] not in ("tx", "rx"):
        return f"'dir' {msg['dir'][:20]!r} is neither 'tx' nor 'rx'"
    if not 0 <= arb < 1 << bits:
        return f"'id' {arb} is beyond a {bits}-bit id"
    if not 0 <= dlc <= most:
        return f"'dlc' {dlc} is outside 0..{most}"
    if len(data) > 2 * most or _HEX.fullmatch(data) is None:
        return f"'data' is not up to {most} bytes of hex"
    if bus < 0:
        return f"'bus' {bus} is negative"
    return None


_NUMBER, _BOOLS = frozenset({int, float, type(None)}), frozenset({bool})


def is_number(v: Any) -> bool:
    """A JSON number of a message, or null (NaN or inf as :func:`dumps` writes them)."""
    return type(v) in _NUMBER


def is_numbers(v: Any) -> bool:
    """An array of :func:`is_number` values."""
    return type(v) is list and all(map(_NUMBER.__contains__, map(type, v)))


_PREDICATES: dict[str, tuple[Any, str]] = {
    "number": (is_number, "a number"),
    "integer": (lambda v: type(v) is int, "an integer"),
    "string": (lambda v: type(v) is str, "a string"),
    "boolean": (lambda v: type(v) is bool, "a boolean"),
    "array number": (is_numbers, "an array of numbers"),
    "array boolean": (
        lambda v: type(v) is list and all(map(_BOOLS.__contains__, map(type, v))),
        "an array of booleans",
    ),
}
_CHECKS = {
    topic: [
        (
            key,
            *_PREDICATES[
                f"array {spec['items']['type']}" if spec["type"] == "array" else spec["type"]
            ],
        )
        for key, spec in fields.items()
        if topic != ESTIMATOR or key in ("t", "cycle")
    ]
    for topic, fields in FIELDS.items()
}


def state_name(value: float) -> str:
    try:
        return LoopState(int(value)).name
    except ValueError:
        return f"UNKNOWN({value:g})"


class RowEncoder:
    """Splits one record row into the four per-cycle messages (dicts, in ``ROW_TOPICS`` order)."""

    def __init__(self, layout: RecordLayout) -> None:
        offsets = layout.offsets
        self.scalar = {k: off for k, (off, _) in offsets.items() if k in SCALAR_FIELDS}
        self.vector = {
            k: slice(off, off + w) for k, (off, w) in offsets.items() if k not in SCALAR_FIELDS
        }
        self.state = tuple((name, self.vector[name]) for name, _ in layout.state)
        self.feedback = tuple((name, self.vector[name]) for name in layout.feedback)

    def messages(self, v: list[float], dropped: int) -> list[dict[str, Any]]:
        s, a = self.scalar, self.vector
        t = v[s["t"]]
        cycle = int(v[s["cycle"]])
        q, q_d = v[a["q"]], v[a["q_d"]]
        q_err = [x - y for x, y in zip(q, q_d)]
        joint = {"t": t, "cycle": cycle, "q": q, "q_d": q_d, "q_err": q_err}
        for name, sl in self.feedback:
            joint[name] = v[sl]
        return [
            joint,
            {
                "t": t,
                "cycle": cycle,
                "u": v[a["u"]],
                "tau": v[a["tau"]],
                "clamped": [c != 0.0 for c in v[a["clamped"]]],
                "margin": v[a["margin"]],
            },
            {"t": t, "cycle": cycle} | {name: v[sl] for name, sl in self.state},
            {
                "t": t,
                "cycle": cycle,
                "lateness_us": v[s["lateness_us"]],
                "compute_us": v[s["compute_us"]],
                "rx_wait_us": v[s["rx_wait_us"]],
                "missed": int(v[s["missed"]]),
                "dropped_records": dropped,
                "stale": int(v[s["stale"]]),
                "state": state_name(v[s["state"]]),
            },
        ]
