"""Shared helpers of the CAN-stack tests: configs, a wire tap, ring-to-array conversion,
a host and its twin by hand, runs against the CAN-free closed loop."""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.protocols.default import Codec, FrameKind
from hil.record import RecordLayout, RecordRing
from hil.runconfig import RunConfig, load_run_config

ROOT = Path(__file__).resolve().parent.parent
_CHANNELS = iter(range(1_000_000))


def demo_config(**overrides: dict[str, Any]) -> RunConfig:
    """The demo rig on a private virtual channel, lockstep, no telemetry, unless overridden."""
    return rig_config("config/demo.toml", **overrides)


#: Real time at 10 ms, the drives in a process of their own: gains that regulate there
#: behind a period of delay (tests/vcan), with margins for a shared 2-core machine.
REALTIME: dict[str, dict[str, Any]] = {
    "run": {"lockstep": False, "period_s": 0.01, "rx_deadline_fraction": 0.9,
            "inline_sim": False},
    "gains": {"K_P": [525.0, 56.25], "epsilon": 1.5},
    "sim": {"watchdog_timeout_s": 0.25},
    "safety": {"stale_limit": 6},
}  # fmt: skip


#: Each drive profile's shipped simulated rig, and the mixed one (CiA 402 beside the
#: default protocol on one bus).
SIM_CONFIGS = {
    "hil": "config/demo.toml",
    "mit": "config/sim_mit.toml",
    "moteus": "config/sim_moteus.toml",
    "odrive": "config/sim_odrive.toml",
    "robstride": "config/sim_robstride.toml",
    "cia402": "config/sim_cia402.toml",
    "mixed": "config/sim_mixed.toml",
}


def tapped_run(path: str) -> tuple[RunConfig, Any, list[can.Message]]:
    """A short lockstep run of a shipped rig, the twins in this process on a virtual bus,
    every frame either side sent tapped: the config, the run's report, the frames."""
    from hil.rig import run

    cfg = rig_config(path, run={"duration_s": 0.2, "inline_sim": False})
    tap = can.Bus(interface="virtual", channel=cfg.bus.channel, fd=True)
    try:
        rep = run(cfg, with_sim=True, quiet=True, record=False)
        frames = []
        while (m := tap.recv(timeout=0.2)) is not None:
            frames.append(m)
    finally:
        tap.shutdown()
    return cfg, rep, frames


def rig_config(path: str, **overrides: dict[str, Any]) -> RunConfig:
    """A config of ``config/`` on a private virtual channel, lockstep, no telemetry."""
    cfg = load_run_config(ROOT / path)
    base: dict[str, dict[str, Any]] = {
        "run": {"lockstep": True, "duration_s": 1.0, "status_period_s": 0.05},
        "bus": {"channel": f"test-{next(_CHANNELS)}-{threading.get_ident()}"},
        "log": {"enabled": False},
        "telemetry": {"enabled": False},
    }
    for k, v in overrides.items():
        base.setdefault(k, {}).update(v)
    return cfg.with_overrides(**base)


def reset_at(loop: Any, cycle: int) -> None:
    """The operator's reset, pressed as cycle ``cycle`` starts (handled by the next one).

    Triggered from the loop's own thread so a fast lockstep run cannot outrun it.
    """
    begin = loop.io.begin_cycle

    def hooked(k: int) -> None:
        if k == cycle:
            loop.request_reset()
        begin(k)

    loop.io.begin_cycle = hooked


#: For tests that drop frames on purpose: in lockstep a lost frame costs one rx timeout.
DROPPY = {"lockstep_rx_timeout_s": 0.03}


def rows(ring: RecordRing) -> dict[str, np.ndarray]:
    """Every row in the ring as arrays keyed by field (scalars 1-D, vectors 2-D)."""
    layout: RecordLayout = ring.layout
    data = np.array([list(r) for r in ring.drain()])
    out: dict[str, np.ndarray] = {}
    for name, (off, w) in layout.offsets.items():
        col = data[:, off : off + w] if len(data) else np.zeros((0, w))
        out[name] = col[:, 0] if w == 1 else col
    return out


def run_recorded(cfg: RunConfig, **kw: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """Run the rig in-process, every cycle's record kept in a ring big enough for all."""
    from hil.controllers import make_controller
    from hil.model import make_model
    from hil.rig import run

    cycles = round(cfg.run.duration_s / cfg.run.period_s)
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    state = ctrl.state_layout()
    ring = RecordRing(RecordLayout(cfg.robot.n, cfg.robot.p, state), capacity=cycles + 16)
    try:
        rep = run(cfg, with_sim=True, quiet=True, record=False, ring=ring, **kw)
        return rep, rows(ring)
    finally:
        ring.close()


class WireTap:
    """A listener on the bus that decodes every torque frame (what went on the wire)."""

    def __init__(self, cfg: RunConfig) -> None:
        self.codec = Codec(cfg.protocol)
        inline = cfg.run.inline_sim  # what hil.rig.run then uses with the simulator in-process
        iface = "hil_inproc" if inline else cfg.bus.interface
        self.bus = can.Bus(interface=iface, channel=cfg.bus.channel)
        self.frames: list[can.Message] = []

    def drain(self) -> None:
        """Take every frame the bus queued for us (call after the run)."""
        while (m := self.bus.recv(timeout=0.2)) is not None:
            self.frames.append(m)

    def torques(self) -> list[tuple[int, int, float]]:
        """(node, cycle16, torque N m) of every TORQUE frame seen."""
        self.drain()
        out = []
        for m in self.frames:
            try:
                kind, node = self.codec.node_of(m.arbitration_id)
            except Exception:
                continue
            if kind is FrameKind.TORQUE:
                msg = self.codec.decode(m.arbitration_id, m.data)
                out.append((node, msg.cycle, self.codec.raw_to_torque(msg.raw)))  # type: ignore[union-attr]
        return out

    def close(self) -> None:
        self.drain()
        self.bus.shutdown()


def until(pred: Any, timeout_s: float = 10.0) -> bool:
    """Poll ``pred()`` until it holds (a simulated node in its own thread catching up).

    The deadline only bounds a failing test: a loaded machine may deschedule that thread
    for a long while, and a passing test returns as soon as ``pred()`` holds."""
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            return False
        time.sleep(0.002)
    return True


def inject_at(box: dict[str, Any], arb: int, count: int, inject: Any) -> Any:
    """A ``sim_hook`` that keeps the node in ``box`` and calls ``inject(node)`` before the
    node handles its ``count``-th frame (0-based) with id ``arb``."""

    def hook(node: Any) -> None:
        box["node"] = node
        handle = node.handle
        seen = iter(range(1 << 62))

        def wrapped(msg: can.Message) -> None:
            if msg.arbitration_id == arb and next(seen) == count:
                inject(node)
            handle(msg)

        node.handle = wrapped

    return hook


def wire_reference(cfg: RunConfig, steps: int, pos: Any, torque: Any, delay: int = 1) -> Any:
    """The CAN-free closed loop of ``cfg``'s controller and arm with a wire's quantizers
    (``closed_loop`` calls them joint 0, 1, 0, 1, ...) and ``delay`` periods of delay."""
    from hil.controllers import make_controller
    from hil.experiment import closed_loop
    from hil.model import make_model
    from hil.plugins import load_simulator

    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    return closed_loop(
        ctrl,
        load_simulator().make_plant(cfg.robot),
        [math.radians(v) for v in cfg.sim.q0_deg],
        steps,
        cfg.robot.torque_bounds,
        position_quantizer=pos,
        torque_quantizer=torque,
        actuation_delay=delay,
    )


def by_joint(f: Callable[[int, float], float], n: int = 2) -> Callable[[float], float]:
    """A quantizer ``f(joint, value)`` as :func:`wire_reference` calls one: joint 0, 1, ...,
    n - 1, 0, ... in turn."""
    joints = itertools.cycle(range(n))
    return lambda v: f(next(joints), v)


def toward_zero(table: Any, t: float, mid: int) -> float:
    """The value of ``table`` (every code's value, ascending) nearest ``t`` toward zero; the
    smallest magnitude of ``t``'s sign (code ``mid``, or ``mid - 1`` below zero) when none
    is within ``t``: what a field with no zero code sends for ``t``."""
    ok = table[(table > 0) & (table <= t)] if t >= 0 else table[(table < 0) & (table >= t)]
    v = (ok.max() if t >= 0 else ok.min()) if ok.size else table[mid if t >= 0 else mid - 1]
    return float(v)


def reference_run(cfg: RunConfig, reference: Any, cycles: int) -> dict[str, np.ndarray]:
    """Run ``cfg`` (lockstep) and check it against ``reference(cfg, cycles)``, the CAN-free
    closed loop with its wire: every cycle fresh, no fault, the same positions and torques
    (to rounding); the records."""
    rep, rec = run_recorded(cfg)
    s = rep.stats
    assert s.cycles == cycles and s.stale_cycles == 0 and not s.fault
    ref = reference(cfg, cycles)
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-9
    assert np.max(np.abs(rec["u"] - ref.u)) < 1e-6
    return rec


def run_figures(capsys: Any, name: str, cfg: RunConfig, rec: dict[str, np.ndarray]) -> Any:
    """Print and return the regulation's figures of a recorded lockstep run: its settle
    time into a 1° band (None: never) and the largest |u| per joint."""
    from hil.trajectory import settle_time

    t = rec["cycle"] * cfg.run.period_s
    settle = settle_time(t, rec["q_d"] - rec["q"], math.radians(1.0))
    umax = np.max(np.abs(rec["u"]), axis=0)
    seconds = cfg.run.duration_s
    with capsys.disabled():
        print(f"\n  {name} profile, lockstep {seconds:g} s: settle {settle} s, max |u| {umax} N m")
    return settle, umax


@contextmanager
def host_and_twin(
    cfg: RunConfig, twin: Callable[[can.BusABC, Any], Any], host: Callable[[can.BusABC], Any]
) -> Iterator[tuple[Any, Any, can.BusABC]]:
    """``(io, node, other)``: a host's ``io = host(bus)`` and its twin ``node = twin(bus,
    plant=plant)`` (as :meth:`BusNode.from_sim` builds one) serving from its own thread, on
    ``cfg``'s private virtual channel, with a third bus ``other`` for someone else's
    frames; the plant is ``cfg``'s arm at rest at zero."""
    from hil.plugins import load_simulator

    ch = cfg.bus.channel
    buses = [can.Bus(interface="virtual", channel=ch) for _ in range(3)]
    plant = load_simulator().make_plant(cfg.robot)
    plant.reset([0.0, 0.0])
    node = twin(buses[1], plant=plant)
    thread = node.start_thread()
    try:
        yield host(buses[0]), node, buses[2]
    finally:
        node.stop()
        thread.join(2)
        for b in buses:
            b.shutdown()


def hand_cycle(io: Any, tau: Sequence[float], k: int) -> None:
    """One host cycle by hand: cycle ``k``'s positions collected, then its torques sent."""
    io.begin_cycle(k)
    assert io.collect(k, 0.5)
    io.send_torques(tau, k)


def check_set_zero(io: Any, node: Any, enabled_mode: str) -> None:
    """A request/response host's ``set_zero``: answered by every motor at rest, refused
    (nothing sent) once they are enabled, in ``enabled_mode``."""
    import pytest

    from hil.errors import StartupError

    io.startup(1.0, enable=False)
    assert io.set_zero(1.0)
    io.enable(1.0)
    frames = node.counters.frames
    with pytest.raises(StartupError, match=f"set zero refused: motors are in {enabled_mode}"):
        io.set_zero(1.0)
    time.sleep(0.05)
    assert node.counters.frames == frames


def init_demo(tmp_path: Path) -> Path:
    """``hil init``'s demo config in ``tmp_path/cfg``, editable; a lockstep cycle waits
    20 ms (not 0.25 s) for positions that do not come (a dead node's)."""
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "init", str(tmp_path / "cfg")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    cfg = tmp_path / "cfg" / "demo.toml"
    cfg.write_text(cfg.read_text().replace("[run]\n", "[run]\nlockstep_rx_timeout_s = 0.02\n", 1))
    return cfg
