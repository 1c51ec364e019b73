"""Opening a Zenoh session from a :class:`TelemetryConfig`, with one-line errors."""

from __future__ import annotations

import json
import re
from typing import Any

from ..errors import LogError
from .config import TelemetryConfig

# Zenoh's errors end with the Rust source location of the builder; it helps nobody here.
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def session_config(cfg: TelemetryConfig) -> Any:
    """The Zenoh config: fixed endpoints only, scouting off unless asked for."""
    import zenoh

    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.mode))
    zc.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
    zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    zc.insert_json5("scouting/gossip/enabled", json.dumps(cfg.multicast_scouting))
    return zc


def open_session(cfg: TelemetryConfig) -> Any:
    """A Zenoh session, or :class:`LogError` naming the endpoints and the cause."""
    import zenoh

    try:
        return zenoh.open(session_config(cfg))
    except zenoh.ZError as exc:
        where = ", ".join((*cfg.listen, *cfg.connect)) or "no endpoint"
        raise LogError(f"Zenoh session on {where} failed: {clean_error(exc)}") from None


def clean_error(exc: BaseException) -> str:
    return _RUST_LOCATION.sub("", str(exc)).strip()
