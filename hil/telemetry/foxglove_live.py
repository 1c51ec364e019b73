"""`hil monitor --foxglove`: the rig's Zenoh telemetry served to Foxglove, live.

A Foxglove WebSocket server (the ``foxglove-sdk`` package; its subprotocol is
``foxglove.sdk.v1`` from SDK 0.30 on, ``foxglove.websocket.v1`` before) on 127.0.0.1,
behind a gate that admits only the browser origins the user allows
(:mod:`hil.telemetry.origin_gate`), carries the log's channels: the contract topics
(``/joint_state``, ``/control``, ``/estimator``, ``/timing``, ``/events``, their JSON
payloads as published) and their
Foxglove views (``/foxglove/joint_states`` as ``foxglove.JointStates`` with the rig's
joint names, ``/foxglove/log`` as ``foxglove.Log``), so ``config/foxglove_layout.json``
opens on the live rig as on a log. Samples pass the same identity checks as in
`hil monitor` (:class:`~hil.telemetry.monitor.MonitorView`).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from ..errors import ConfigError
from . import foxglove as fox
from .config import TelemetryConfig, read_secret
from .messages import CONTROL, EVENTS, JOINT_STATE, LIVE_KEYS, dumps, schema
from .monitor import STATUS_EVERY_S, MonitorView, _query
from .origin_gate import gated_server
from .zenoh_io import open_session

_TOPIC_OF = {key: topic for topic, key in LIVE_KEYS.items()}


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise ConfigError(
            "--foxglove needs the foxglove-sdk package: pip install foxglove-sdk"
        ) from None
    return foxglove


class FoxgloveBridge(MonitorView):
    """A monitor view that also logs every sample it keeps on Foxglove channels."""

    def __init__(self, rig: str, secret: bytes | None, context: Any) -> None:
        super().__init__(rig, secret)
        foxglove = _sdk()

        def channel(topic: str, name: str, data: bytes) -> Any:
            sch = foxglove.Schema(name=name, encoding="jsonschema", data=data)
            return foxglove.Channel(topic, schema=sch, message_encoding="json", context=context)

        self.channels = {topic: channel(topic, *schema(topic)) for topic in LIVE_KEYS}
        for topic in fox.FOXGLOVE_TOPICS:
            self.channels[topic] = channel(topic, *fox.schema(topic))
        self.encoder = fox.FoxgloveEncoder([], f"hil/{rig}")
        self._state: dict[str, Any] | None = None  # the latest /joint_state, for JointStates
        self.forwarded = 0

    def keep(self, key: str, msg: dict[str, Any]) -> None:
        super().keep(key, msg)
        topic = _TOPIC_OF.get(key)
        if topic is None:
            return
        now = time.time_ns()  # when the bridge got it: the rig's clock is not this host's
        self.channels[topic].log(dumps(msg), log_time=now)
        self.forwarded += 1
        if topic == JOINT_STATE:
            self._state = msg
        elif topic == CONTROL and self._state is not None:
            state = self._state
            if state.get("cycle") == msg.get("cycle"):
                self._joint_states(now, state.get("q"), msg.get("tau"))
        elif topic == EVENTS:
            data = self.encoder.log(
                now, str(msg.get("level")), str(msg.get("code")), str(msg.get("text"))
            )
            self.channels[fox.LOG].log(data, log_time=now)

    def _joint_states(self, now: int, q: Any, tau: Any) -> None:
        if not (isinstance(q, list) and isinstance(tau, list) and len(q) == len(tau)):
            return
        with self.lock:
            if self.status is None:  # the names come with the rig's status: wait for it
                return
            names = self.status.get("joints")
        if not (isinstance(names, list) and len(names) == len(q)):
            names = fox.joint_names({}, len(q))
        self.encoder.joints = [str(n) for n in names]
        self.channels[fox.JOINT_STATES].log(self.encoder.joint_states(now, q, tau), log_time=now)


def serve(
    rig: str,
    connect: Sequence[str],
    port: int,
    tel: TelemetryConfig,
    out: IO[str] | None = None,
    allowed_origins: Sequence[str] = (),
) -> int:
    """Serve until Ctrl-C (exit 0); the loop's stop event does not end it (a next run may
    come on the same keys). Browsers are admitted from ``allowed_origins`` only
    (:mod:`hil.telemetry.origin_gate`)."""
    foxglove = _sdk()
    out = out or sys.stdout
    cfg = dataclasses.replace(
        tel, rig=rig, mode="peer", listen=(), connect=tuple(connect), multicast_scouting=False,
        usrpwd_dictionary=None, access_control=None,
    )  # fmt: skip
    secret = None if cfg.identity_secret is None else read_secret(Path(cfg.identity_secret))
    context = foxglove.Context()
    bridge = FoxgloveBridge(rig, secret, context)
    server, gate = gated_server(
        foxglove.start_server, port, allowed_origins, name=f"hil {rig}", context=context
    )
    session = None
    try:
        session = open_session(cfg)
        with session.declare_subscriber(f"hil/{rig}/*", bridge.on_sample):
            print(
                f"hil monitor: Foxglove WebSocket on ws://127.0.0.1:{gate.port}, "
                f"bridging hil/{rig}/* from {', '.join(connect)}; "
                "Ctrl-C ends it",
                file=out,
                flush=True,
            )
            while True:
                _query(session, bridge)  # status: joint names, and identity when keyed
                time.sleep(STATUS_EVERY_S)
    except KeyboardInterrupt:
        return 0
    finally:
        gate.stop()
        server.stop()  # type: ignore[attr-defined]
        if session is not None:
            session.close()
