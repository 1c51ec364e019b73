"""Shared by the telemetry tests and their helper scripts: synthetic rows and a paced feeder."""

from __future__ import annotations

import dataclasses
import math
import socket
import time
from array import array
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from hil.controllers import make_controller
from hil.controllers.base import adaptive_state
from hil.loaders import load_controller, load_robot
from hil.model import make_model
from hil.record import LoopState, RecordLayout, RecordRing
from hil.telemetry.config import LogConfig, TelemetryConfig
from hil.telemetry.process import TelemetryProcess

LAYOUT = RecordLayout(2, 2, adaptive_state(2, 2))
PERIOD = 0.0025
RIG = "testrig"


def free_port() -> int:
    """A loopback TCP port nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def run_meta(**extra: Any) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "controller": "spsdc-ga",
        "period_s": PERIOD,
        "start_time_ns": time.time_ns(),
        "torque_bounds": [150.0, 15.0],
        "config": {"robot": {"joints": ["shoulder", "elbow"]}, "period_s": PERIOD},
    }
    meta.update(extra)
    return meta


def row(fields: dict[str, float | Sequence[float]], layout: RecordLayout = LAYOUT) -> list[float]:
    """A row from named fields (missing ones are 0)."""
    out = [0.0] * layout.width
    for name, (off, width) in layout.offsets.items():
        v = fields.get(name, 0.0)
        out[off : off + width] = [float(x) for x in (v if isinstance(v, Sequence) else [v])]
    return out


def synthetic(k: int) -> list[float]:
    """Cycle ``k`` of a made-up run, with values distinct per cycle and field."""
    return row(
        {
            "t": k * PERIOD,
            "cycle": k,
            "q": [math.sin(k / 50), math.cos(k / 70)],
            "q_d": [0.7, -0.3],
            "u": [40 * math.sin(k / 30), 16 * math.cos(k / 40)],
            "tau": [40 * math.sin(k / 30), min(15.0, 16 * math.cos(k / 40))],
            "clamped": [0.0, 1.0 if 16 * math.cos(k / 40) > 15 else 0.0],
            "margin": [110.0, 1.0],
            "theta_hat": [1e-3 * k, -2e-3 * k + 0.5],
            "phi_c": [math.exp(-k / 1000), k / 7],
            "q_c": [0.1, 0.2],
            "vartheta": [0.3, 0.4],
            "lateness_us": 10 + k % 17,
            "compute_us": 30 + k % 5,
            "rx_wait_us": 100.0,
            "missed": 1.0 if k % 500 == 499 else 0.0,
            "state": float(LoopState.RUNNING),
        }
    )


def write(ring: RecordRing, values: list[float]) -> bool:
    """What the loop does each cycle: claim, fill, publish."""
    base = ring.claim()
    if base < 0:
        return False
    ring.data[base : base + len(values)] = array("d", values)
    ring.publish()
    return True


def feed(ring: RecordRing, rows: Iterable[list[float]]) -> None:
    """Write rows, waiting when the ring is nearly full so that none is dropped."""
    for values in rows:
        while ring.available() >= ring.capacity - 1:
            time.sleep(0.002)
        assert write(ring, values)


def record_controller_run(
    root: Path, path: Path, cycles: int, skip_at: int = -1, **log: Any
) -> dict[str, Any]:
    """Record SP-SDc-ga driven by a made-up q sequence, as the loop would; return the stats.

    From ``skip_at`` on, three slots are skipped, as after a real-time overrun. ``log``
    overrides :class:`LogConfig` fields (chunk size, splitting).
    """
    robot_file = root / "config/robot_arm2dof.toml"
    gains_file = root / "config/spsdc_ga.toml"
    robot, gains = load_robot(robot_file), load_controller(gains_file)
    q_d = [math.radians(45.0), math.radians(-30.0)]
    ctrl = make_controller(make_model(robot), gains, PERIOD, q_d)
    bounds = robot.torque_bounds
    rows = []
    for k in range(cycles):
        slot = k if skip_at < 0 or k < skip_at else k + 3
        decay = 0.4 * math.exp(-k / 250)
        q = [q_d[0] + decay * math.cos(k / 40), q_d[1] + decay * math.sin(k / 60)]
        u = list(ctrl.step(q))
        tau = [max(-b, min(b, v)) for v, b in zip(u, bounds)]
        rows.append(
            row(
                {
                    "t": slot * PERIOD,
                    "cycle": slot,
                    "q": q,
                    "q_d": ctrl.q_d,
                    "u": u,
                    "tau": tau,
                    "clamped": [float(abs(v) > b) for v, b in zip(u, bounds)],
                    "margin": [b - abs(v) for v, b in zip(u, bounds)],
                    "theta_hat": ctrl.theta_hat,
                    "phi_c": ctrl.phi_c,
                    "q_c": ctrl.q_c,
                    "vartheta": ctrl.vartheta,
                    "state": float(LoopState.RUNNING),
                }
            )
        )
    config = {
        "robot": dataclasses.asdict(robot),
        "controller": dataclasses.asdict(gains),
        "q_d": q_d,
        "period_s": PERIOD,
    }
    tp = TelemetryProcess(
        LAYOUT,
        LogConfig(path=str(path), **log),
        TelemetryConfig(enabled=False, rig=RIG),
        run_meta(config=config, torque_bounds=list(bounds)),
        {f.name: f.read_bytes() for f in (robot_file, gains_file)},
    )
    tp.start()
    feed(tp.ring, rows)
    tp.event(1.0, "info", "MARK", "half way")
    stats = tp.stop()
    assert stats["complete"]
    return stats
