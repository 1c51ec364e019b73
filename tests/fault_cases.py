"""The injected-fault matrix: its cases, one runner, what each run showed.

Shared by ``tests/test_fault_matrix.py`` (asserts) and ``bench/fault_matrix.py``
(prints the table of docs/faults.md). A case is a ``[faults]`` table plus the designed
outcome: the fault reason latched (or none) and within how many cycles of the
injection's onset. Each run is the whole stack of ``hil demo``: loop, default protocol
(or the case's drive profile), simulated drives, telemetry process with an MCAP log and
Zenoh on loopback. A wire tap decodes every torque frame with its protocol's codec; a
Zenoh session of our own (one per matrix, listening on a free loopback port that the
runs' recorders connect to) queries ``hil/<rig>/status`` while the run goes on.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can_helpers import DROPPY, rig_config

from hil.faults import FaultyBus
from hil.inproc import InProcBus
from hil.protocols.default import Codec
from hil.rig import RunReport, run
from hil.runconfig import RunConfig
from hil.safety import FaultReason
from hil.telemetry.mcap_io import LogData, read_log

#: Faults a loaded machine produces on its own in real time (a retry then is fair).
TIMING = {FaultReason.FEEDBACK_LOST, FaultReason.DRIVE_TIMEOUT, FaultReason.OVERRUN}
#: The matrix's own rig settings, whatever config/demo.toml says (docs/faults.md).
BASE = {
    "safety": {"stale_limit": 3, "fault_reaction": "zero", "reaction_time_s": 0.1,
               "overrun_limit": 0, "max_speed_deg_s": 1000.0},
    "sim": {"watchdog_timeout_s": 0.02},
}  # fmt: skip
#: Real-time cases run slower, with margins for a shared 2-core machine; at 10 ms the
#: paper's ε = 3 limit-cycles (hil check refuses it there), ε = 1.5 settles.
REALTIME = {
    "run": {"lockstep": False, "period_s": 0.01, "rx_deadline_fraction": 0.9, "inline_sim": False},
    "gains": {"epsilon": 1.5},
    "sim": {"watchdog_timeout_s": 0.25},
    "safety": {"stale_limit": 6},
}


@dataclass(frozen=True)
class Case:
    name: str
    faults: dict[str, Any]
    expect: FaultReason | None  # None: designed not to latch a fault
    also: tuple[FaultReason, ...] = ()  # other reasons the design accepts (a race it names)
    within: int = 0  # detection, in cycles from the onset (inclusive), at most
    anomaly: str = ""  # for no-fault cases: a counter that must show it ("where.name")
    realtime: bool = False
    feedback_loss: bool = False  # torque on the wire is zero from the stale_limit-th cycle
    overrides: dict[str, dict[str, Any]] = field(default_factory=dict)
    lossy_log: bool = False  # the log itself is the victim: records may be lost
    bug: str = ""  # designed behaviour not met by the current code (xfail, strict)
    drive_code: str = ""  # a simulated drive must end latched with this FaultCode (name)
    duration_s: float = 1.5
    config: str = "config/demo.toml"  # the rig: the demo, or one of its drive profiles'
    #: An attack in the rig's config, there from start-up (no injection announces it):
    #: its onset cycle.
    onset: int | None = None


S, H = {"side": "sim", "frames": ["state"]}, {"side": "host", "frames": ["torque"]}
#: Every reply of the drives sent twice from cycle 200 on (a CAN bridge looping frames, a
#: second interface on the wire): on a profile without sequence numbers, ``frames`` is all.
COPY = {"side": "sim", "frames": ["all"], "duplicate_rate": 1.0, "from_cycle": 200}
#: The profiles whose replies carry no cycle: MIT, ODrive, moteus, Robstride.
POLLED = ("mit", "odrive", "moteus", "robstride")
#: Bus attacks run with tau_max below the actuators' T = 150/15 N m: the drives must keep to it.
LOW = {"safety": {"tau_max": [60.0, 8.0]}}


def wrong_sign(joint: int) -> dict[str, dict[str, Any]]:
    """The arm's transmission sign wrong on ``joint`` (1-based), the directions unverified,
    limits that allow −20° only: the target (10°, 10°) is taken since its mirror is inside."""
    return {
        "sim": {"direction": [-1 if j == joint else 1 for j in (1, 2)]},
        "safety": {"soft_limits_deg": [[-20.0, 170.0], [-20.0, 160.0]]},
        "run": {"q_d_deg": [10.0, 10.0]},
    }


CASES: list[Case] = [
    # ---- feedback frames lost
    Case("drop-1-state", {**S, "drop_at_cycle": 200, "drop_count": 1}, None,
         anomaly="stats.stale_cycles"),
    Case("drop-2-cycles", {**S, "drop_at_cycle": 200, "drop_count": 4}, None,
         anomaly="stats.stale_cycles"),
    Case("drop-3-cycles", {**S, "drop_at_cycle": 200, "drop_count": 6},
         FaultReason.FEEDBACK_LOST, within=3, feedback_loss=True),
    Case("drop-random-1pc", {**S, "drop_rate": 0.01, "seed": 1}, None, anomaly="sim.dropped"),
    Case("node-dies", {"node_dies_at_cycle": 300}, FaultReason.FEEDBACK_LOST, within=3,
         feedback_loss=True),
    Case("drive-reboot", {"drive_reboot_at_cycle": 300, "drive_joint": 2},
         FaultReason.FEEDBACK_LOST, within=3, feedback_loss=True,
         also=(FaultReason.DRIVE_STATE,)),  # once the BOOT state is checked (see below)
    Case("drive-reboot-fast", {"drive_reboot_at_cycle": 300, "drive_reboot_cycles": 0,
                               "drive_joint": 2}, FaultReason.DRIVE_STATE, within=1),
    # ---- set-points lost or replayed
    Case("drop-torque-5pc", {**H, "drop_rate": 0.05, "seed": 2}, None, anomaly="host.dropped"),
    Case("drop-torque-burst", {**H, "drop_at_cycle": 200, "drop_count": 40},
         FaultReason.DRIVE_TIMEOUT, within=10),
    Case("duplicate-torque", {**H, "duplicate_rate": 1.0}, None,
         anomaly="node.duplicate_setpoints"),
    Case("duplicate-state", {**S, "duplicate_rate": 1.0}, None, anomaly="io.stale_frames"),
    Case("reorder-torque", {**H, "reorder_rate": 0.05, "seed": 3}, None,
         anomaly="node.rejected_setpoints"),
    Case("reorder-state", {**S, "reorder_rate": 0.02, "seed": 4}, None,
         anomaly="io.stale_frames"),
    # ---- bad payloads and strangers
    Case("corrupt-length-1pc", {**S, "corrupt_rate": 0.01, "seed": 5}, None,
         anomaly="io.bad_frames"),
    Case("corrupt-state-byte", {**S, "corrupt": "state", "corrupt_rate": 1.0,
                                "from_cycle": 300, "until_cycle": 300}, None,
         anomaly="io.bad_frames"),
    Case("corrupt-jump", {**S, "corrupt": "jump", "corrupt_rate": 1.0, "from_cycle": 300,
                          "until_cycle": 300}, FaultReason.POSITION_JUMP, within=1),
    Case("corrupt-range", {**S, "corrupt": "range", "corrupt_rate": 1.0, "from_cycle": 300,
                           "until_cycle": 300}, FaultReason.POSITION_JUMP, within=1),
    Case("unknown-id-to-host", {**S, "unknown_id_rate": 1.0}, None,
         anomaly="io.foreign_frames"),
    Case("unknown-id-to-drives", {**H, "unknown_id_rate": 1.0}, None,
         anomaly="node.foreign_frames"),
    # ---- the bus itself
    Case("bus-off", {"side": "host", "error_frame_at_cycle": 200}, FaultReason.BUS_ERROR,
         within=1),
    Case("error-frame-no-bus-off", {"side": "host", "error_frame_at_cycle": 200,
                                    "error_frame_class": 0x04}, None,
         anomaly="io.error_frames"),
    Case("send-failures", {"side": "host", "tx_fail_at_cycle": 200, "tx_fail_count": 9},
         FaultReason.BUS_ERROR, within=2),
    # ---- drives and controller
    Case("drive-fault", {"drive_fault_at_cycle": 300, "drive_joint": 2},
         FaultReason.DRIVE_FAULT, within=1),
    Case("phi_c-inf", {"poison_at_cycle": 300, "poison": "phi_c", "poison_value": "inf"},
         FaultReason.CONTROLLER_STATE, within=1),
    Case("q_c-nan", {"poison_at_cycle": 300, "poison": "q_c"}, FaultReason.CONTROLLER_STATE,
         within=1),
    # ---- telemetry and log
    Case("telemetry-stall-1s", {"telemetry_stall_at_cycle": 100, "telemetry_stall_s": 1.0},
         None),
    Case("log-disk-full", {"log_full_at_cycle": 200}, None, lossy_log=True),
    # ---- real time: faults about time
    Case("delay-within-deadline", {**S, "delay_s": 0.002, "from_cycle": 20}, None,
         anomaly="sim.delayed", realtime=True),
    Case("delay-beyond-deadline", {**S, "delay_s": 0.015, "from_cycle": 50},
         FaultReason.FEEDBACK_LOST, within=6, feedback_loss=True, realtime=True),
    Case("loop-stall-30ms", {"loop_stall_at_cycle": 50, "loop_stall_s": 0.03}, None,
         anomaly="stats.missed", realtime=True),
    Case("loop-stall-500ms", {"loop_stall_at_cycle": 50, "loop_stall_s": 0.5},
         FaultReason.DRIVE_TIMEOUT, within=3, realtime=True,
         also=(FaultReason.SOFT_LIMIT, FaultReason.POSITION_JUMP),
         overrides={"sim": {"watchdog_timeout_s": 0.1}}),
    Case("babble-high-priority", {"side": "sim", "babble_at_cycle": 50},
         FaultReason.FEEDBACK_LOST, within=6, feedback_loss=True, realtime=True),
    Case("babble-low-priority", {"side": "sim", "babble_at_cycle": 50, "babble_id": 0x7F0},
         None, anomaly="io.foreign_frames", realtime=True),
    # ---- a second node on the bus (hil.rogue)
    Case("impersonate-node", {"impersonate_at_cycle": 200, "drive_joint": 1},
         FaultReason.SPOOFED_FEEDBACK, within=1, overrides=LOW, duration_s=2.0),
    Case("second-master-torque", {"foreign_torque_at_cycle": 200}, FaultReason.FOREIGN_MASTER,
         within=2, also=(FaultReason.DRIVE_FAULT,), overrides=LOW,
         drive_code="SETPOINT_CONFLICT"),
    Case("second-master-zero", {"foreign_torque_at_cycle": 200, "foreign_torque_nm": [0.0, 0.0]},
         FaultReason.FOREIGN_MASTER, within=2, also=(FaultReason.DRIVE_FAULT,), overrides=LOW,
         drive_code="SETPOINT_CONFLICT"),
    Case("second-master-sync", {"foreign_sync_at_cycle": 200}, FaultReason.FOREIGN_MASTER,
         within=2, also=(FaultReason.SETPOINT_MISMATCH,), overrides=LOW),
    Case("rtr-on-state", {"rtr_at_cycle": 200, "drive_joint": 1}, FaultReason.FOREIGN_MASTER,
         within=2, overrides=LOW),
    Case("sync-backwards", {"foreign_sync_at_cycle": 200, "foreign_sync_offset": -100},
         FaultReason.FOREIGN_MASTER, within=2, also=(FaultReason.SETPOINT_MISMATCH,),
         overrides=LOW),
    Case("conflicting-setpoints", {"conflict_at_cycle": 200, "drive_joint": 2},
         FaultReason.FOREIGN_MASTER, within=2, also=(FaultReason.DRIVE_FAULT,), overrides=LOW,
         drive_code="SETPOINT_CONFLICT"),
    # ---- every reply sent twice, on the profiles whose replies carry no cycle: copies of
    # 3 requests in a row (DUPLICATE_LIMIT), the last read before the 4th, latched in the
    # 5th cycle; one cycle's copies: counted only
    *(Case(f"copy-replies-{p}", COPY, FaultReason.DUPLICATE_FEEDBACK, within=5,
           config=f"config/sim_{p}.toml") for p in POLLED),
    *(Case(f"copy-1-cycle-{p}", {**COPY, "until_cycle": 200}, None,
           anomaly="io.duplicate_frames", config=f"config/sim_{p}.toml") for p in POLLED),
    # ---- a wrong transmission sign (the arm's, not the host's): the host cannot see it
    Case("wrong-sign-joint-1", {}, None, overrides=wrong_sign(1), onset=1),
    Case("wrong-sign-joint-2", {}, None, overrides=wrong_sign(2), onset=1),
    # ---- a drive whose torque is reversed against its encoder: the loop pushes the arm away
    Case("reversed-torque-joint-1", {}, FaultReason.TORQUE_SIGN, within=25,
         overrides={"sim": {"torque_direction": [-1, 1]}}, onset=1),
    Case("reversed-torque-joint-2", {}, FaultReason.TORQUE_SIGN, within=50,
         overrides={"sim": {"torque_direction": [1, -1]}}, onset=1),
]  # fmt: skip


@dataclass
class Outcome:
    case: Case
    report: RunReport
    stdout: str
    onset: int | None  # cycle of the first inject_* event
    detect: int | None  # cycles the loop ran from the onset to the latching one, inclusive
    max_tau: list[float]  # per joint, on the wire
    over_bound: int  # torque frames beyond tau_max on the wire
    torque_frames: int
    malformed_torque: int
    nonzero_after_reaction: int  # feedback-loss cases: non-zero torque after the deadline
    nonzero_after_fault: int  # non-zero torque frames answering the latching cycle or later
    log: LogData | None
    log_error: str
    records_lost: int
    status: dict[str, Any] | None  # the status reply that was checked
    counters: dict[str, int]
    max_applied: list[float]  # per joint, the largest |torque| that acted on the arm
    arm_deg: list[tuple[float, float]]  # per joint, the arm's true (min, max) position
    drive_codes: list[str]  # each simulated drive's latched FaultCode at the end
    tau_max: tuple[float, ...]
    soft_limits: tuple[tuple[float, float], ...]  # degrees
    attempts: int = 1
    period_s: float = 0.0

    @property
    def detect_s(self) -> float | None:
        """Seconds from the onset to the latching cycle."""
        s = self.report.stats
        if not s.fault or self.onset is None:
            return None
        return (s.fault_cycle - self.onset) * self.period_s

    @property
    def reason(self) -> FaultReason:
        return self.report.stats.fault_reason

    def reaction(self) -> str:
        s = self.report.stats
        if not s.fault:
            what = self.case.anomaly
            return f"none; {what} = {self.counters.get(what, 0)}" if what else "none"
        disabled = any(e[2] == "drives_disabled" for e in self.report_events())
        return f"{s.fault_reason.name}, torque 0" + (", disabled" if disabled else "")

    def report_events(self) -> list[tuple[float, str, str, str]]:
        return list(self._events)

    _events: list[tuple[float, str, str, str]] = field(default_factory=list)


class StatusProbe:
    """A Zenoh peer on loopback that the runs' recorders connect to; queries their status."""

    def __init__(self, port: int) -> None:
        import zenoh

        self.endpoint = f"tcp/127.0.0.1:{port}"
        zc = zenoh.Config()
        zc.insert_json5("mode", '"peer"')
        zc.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        zc.insert_json5("connect/endpoints", "[]")
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("scouting/gossip/enabled", "false")
        self.session = zenoh.open(zc)

    def query(self, rig: str, timeout: float = 0.5) -> dict[str, Any] | None:
        for reply in self.session.get(f"hil/{rig}/status", timeout=timeout):
            if reply.ok is not None:
                out: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                return out
        return None

    def close(self) -> None:
        self.session.close()


class _Watcher:
    """Queries the status while a run goes on; the loop waits for it where that is harmless."""

    def __init__(self, probe: StatusProbe | None, rig: str) -> None:
        self.probe = probe
        self.rig = rig
        self.replies: list[dict[str, Any]] = []
        self.fault_reply: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name="status-probe", daemon=True)

    def start(self) -> None:
        if self.probe is not None:
            self._thread.start()

    def _poll(self) -> None:
        assert self.probe is not None
        while not self._stop.is_set():
            try:
                st = self.probe.query(self.rig)
            except Exception:  # zenoh errors while the recorder comes and goes
                st = None
            if st is not None:
                self.replies.append(st)
                if self.fault_reply is None and any(
                    f["code"].startswith("fault_") for f in st["faults"]
                ):
                    self.fault_reply = st
            self._stop.wait(0.05)

    def wait(self, cond: Any, timeout: float = 15.0) -> None:
        end = time.monotonic() + timeout
        while self.probe is not None and not cond() and time.monotonic() < end:
            time.sleep(0.01)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)


class _Tap:
    """Every frame on the rig's channel, as the wire carried it (opened from ``sim_hook``,
    on the interface the run really uses)."""

    def __init__(self) -> None:
        self.bus: can.BusABC | None = None
        self.frames: list[can.Message] = []

    def open_like(self, bus: can.BusABC, channel: str) -> None:
        inner = bus.inner if isinstance(bus, FaultyBus) else bus
        iface = "hil_inproc" if isinstance(inner, InProcBus) else "virtual"
        self.bus = can.Bus(interface=iface, channel=channel)

    def close(self) -> None:
        if self.bus is None:
            return
        while (m := self.bus.recv(timeout=0.05)) is not None:
            self.frames.append(m)
        self.bus.shutdown()


def case_config(case: Case, tmp: Path, probe: StatusProbe | None, tag: str) -> RunConfig:
    ov: dict[str, dict[str, Any]] = {
        "run": {"duration_s": case.duration_s, "exit_on_fault": True, **DROPPY},
        "log": {"enabled": True, "path": str(tmp / f"{tag}.mcap"), "flush_period_s": 0.2},
        "telemetry": {
            "enabled": probe is not None,
            "rig": tag,
            "listen": (),
            "connect": (probe.endpoint,) if probe is not None else (),
        },
    }
    for k, v in BASE.items():
        ov.setdefault(k, {}).update(v)
    if case.realtime:
        for k, v in REALTIME.items():
            ov.setdefault(k, {}).update(v)
    for k, v in case.overrides.items():
        ov.setdefault(k, {}).update(v)
    cfg = rig_config(case.config, **ov)
    faults = {k: tuple(v) if isinstance(v, list) else v for k, v in case.faults.items()}
    return cfg.with_overrides(faults=faults)


def _counters(loop: Any, node: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    if loop is not None:
        s = loop.stats
        out |= {"stats.stale_cycles": s.stale_cycles, "stats.missed": s.missed}
        c = loop.io.counters
        for k in ("stale_frames", "foreign_frames", "bad_frames", "error_frames", "send_errors",
                  "master_frames", "conflicting_frames", "unacked_setpoints",
                  "duplicate_frames"):  # fmt: skip
            out[f"io.{k}"] = getattr(c, k)
        if isinstance(loop.io.bus, FaultyBus):
            out |= {f"host.{k}": v for k, v in vars(loop.io.bus.counters).items()}
    if node is not None:
        out |= {f"node.{k}": v for k, v in vars(node.counters).items()}
        if isinstance(node.bus, FaultyBus):
            out |= {f"sim.{k}": v for k, v in vars(node.bus.counters).items()}
    return out


def _spurious(o: Outcome) -> bool:
    """A real-time run whose machine, not the injection, latched the fault."""
    s = o.report.stats
    if not o.case.realtime or not s.fault:
        return False
    if o.onset is None or s.fault_cycle < o.onset:
        return True
    return o.case.expect is None and s.fault_reason in TIMING


def run_case(case: Case, tmp: Path, probe: StatusProbe | None, attempts: int = 3) -> Outcome:
    """Run ``case``; a real-time run spoiled by the machine is retried (``attempts`` in all)."""
    for k in range(1, attempts + 1):
        o = _run_once(case, tmp, probe, f"fm-{case.name}-{k}")
        o.attempts = k
        if not _spurious(o):
            break
    return o


def _run_once(case: Case, tmp: Path, probe: StatusProbe | None, tag: str) -> Outcome:
    cfg = case_config(case, tmp, probe, tag)
    box: dict[str, Any] = {}
    watcher = _Watcher(probe, tag)
    tap = _Tap()
    end_cycle = round(case.duration_s / cfg.run.period_s) - 5

    arm: dict[str, list[float]] = {}

    def sim_hook(node: Any) -> None:
        box["node"] = node
        tap.open_like(node.bus, cfg.bus.channel)
        watch_arm(getattr(node.plant, "plant", node.plant), arm)  # the arm behind a JointView

    def on_loop(loop: Any) -> None:
        box["loop"] = loop
        begin = loop.io.begin_cycle

        def begin_cycle(cycle: int) -> None:
            # Harmless pauses: after a latched fault, or in lockstep (no wall-clock deadline).
            if loop.stats.fault and "waited" not in box:
                box["waited"] = True
                watcher.wait(lambda: watcher.fault_reply is not None)
            elif cfg.run.lockstep and cycle == end_cycle and "waited" not in box:
                box["waited"] = True
                watcher.wait(lambda: bool(watcher.replies))
            begin(cycle)

        loop.io.begin_cycle = begin_cycle
        watcher.start()

    out = io.StringIO()
    try:
        report = run(cfg, with_sim=True, out=out, quiet=True, sim_hook=sim_hook, on_loop=on_loop)
    finally:
        watcher.stop()
        tap.close()
    loop = box.get("loop")
    events = list(loop.events) if loop is not None else []
    onsets = [round(t / cfg.run.period_s) for t, _, code, _ in events
              if code.startswith("inject_") and code != "inject_summary"]  # fmt: skip
    onset = min(onsets) if onsets else case.onset
    s = report.stats
    # the log (read first: detection counts the cycles the loop executed, not skipped slots)
    log: LogData | None = None
    log_error = ""
    try:
        assert report.log_path is not None
        log = read_log(report.log_path)
    except Exception as exc:
        log_error = f"{type(exc).__name__}: {exc}"
    rows = log.messages("/timing") if log is not None else []
    executed = sorted(m["cycle"] for m in rows if onset is not None and m["cycle"] >= onset)
    detect = None
    if s.fault and onset is not None:
        ran = [c for c in executed if c <= s.fault_cycle]
        detect = len(ran) if ran and ran[-1] == s.fault_cycle else s.fault_cycle - onset + 1
    # the wire
    rogue = report.faults.rogue if report.faults is not None else None
    theirs = Counter((a, d) for a, d, _ in rogue.sent) if rogue is not None else Counter()
    frames = []
    for m in tap.frames:
        key = (m.arbitration_id, bytes(m.data))
        if theirs[key]:  # the rogue's, not the host's
            theirs[key] -= 1
            continue
        frames.append(m)
    torques, malformed, tol = wire_torques(cfg, frames)
    max_tau = [0.0] * cfg.robot.n
    over = nonzero_after = nonzero_fault = 0
    react_from = None  # the stale_limit-th cycle the loop ran from the onset
    if case.feedback_loss and onset is not None:
        k = cfg.safety.stale_limit - 1
        react_from = executed[k] if len(executed) > k else onset + k
    for j, c16, tau in torques:
        max_tau[j] = max(max_tau[j], abs(tau))
        if not (math.isfinite(tau) and abs(tau) <= cfg.safety.tau_max[j] + tol):
            over += 1
        if react_from is not None and c16 >= react_from and tau != 0.0:
            nonzero_after += 1
        if s.fault and c16 >= s.fault_cycle and tau != 0.0:
            nonzero_fault += 1
    st = watcher.fault_reply if s.fault else (watcher.replies[-1] if watcher.replies else None)
    o = Outcome(
        case=case,
        report=report,
        stdout=out.getvalue(),
        onset=onset,
        detect=detect,
        max_tau=max_tau,
        over_bound=over,
        torque_frames=len(torques),
        malformed_torque=malformed,
        nonzero_after_reaction=nonzero_after,
        nonzero_after_fault=nonzero_fault,
        log=log,
        log_error=log_error,
        records_lost=s.cycles - len(rows),
        status=st,
        counters=_counters(loop, box.get("node")),
        max_applied=arm.get("tau", []),
        arm_deg=list(zip(arm.get("lo", []), arm.get("hi", []))),
        drive_codes=_drive_codes(box.get("node")),
        tau_max=cfg.safety.tau_max,
        soft_limits=cfg.safety.soft_limits_deg,
        period_s=cfg.run.period_s,
    )
    o._events = events
    return o


def _drive_codes(node: Any) -> list[str]:
    """Each simulated drive's latched fault code where its twin keeps one (by name)."""
    drives = getattr(node, "drives", ())
    return [getattr(d.fault, "name", str(d.fault)) for d in drives if hasattr(d, "fault")]


def wire_torques(
    cfg: RunConfig, frames: list[can.Message]
) -> tuple[list[tuple[int, int, float]], int, float]:
    """``(joint, cycle, joint torque N m)`` of every torque frame of the host's among
    ``frames``, decoded by the protocol's own codec and turned to joint space through the
    transmission; how many did not decode; the tolerance of the wire's rounding. The
    default protocol's frames carry their cycle; on the others a drive's k-th torque frame
    is cycle k's (one per cycle from cycle 0, start-up's mode frames not counted)."""
    profile = cfg.groups[0].profile
    if profile == "hil":
        codec = Codec(cfg.protocol)
        ids = {codec.torque_id(n): j for j, n in enumerate(cfg.protocol.node_ids)}
        out, bad = [], 0
        for m in frames:
            j = ids.get(m.arbitration_id)
            if j is None or m.is_error_frame:
                continue
            try:
                raw, c16 = codec.decode_torque_fast(m.data)
            except Exception:
                bad += 1
                continue
            out.append((j, c16, codec.raw_to_torque(raw)))
        return out, bad, codec.cfg.torque_lsb / 2
    decode = _MOTOR_TORQUE[profile](getattr(cfg, profile))
    tr = cfg.transmissions()
    out, bad, seen = [], 0, [0] * cfg.robot.n
    for m in frames:
        try:
            got = decode(m)
        except Exception:
            bad += 1
            continue
        if got is not None:
            j, tau = got
            out.append((j, seen[j], tr.joint_torque(j, tau)))
            seen[j] += 1
    return out, bad, 1e-6  # float32 fields, or fixed-point ones rounded toward zero


def _mit_torque(section: Any) -> Any:
    from hil.protocols.mit import MODELS, SPECIAL
    from hil.protocols.mit import Codec as MitCodec

    codecs = {n: (j, MitCodec(MODELS[m])) for j, (n, m) in
              enumerate(zip(section.node_ids, section.models))}  # fmt: skip

    def decode(m: can.Message) -> tuple[int, float] | None:
        jc = None if m.is_extended_id else codecs.get(m.arbitration_id)
        if jc is None or bytes(m.data) in SPECIAL:
            return None
        return jc[0], _zeroed(jc[1].field, jc[1].decode_command(m.data).t_ff)

    return decode


def _odrive_torque(section: Any) -> Any:
    from hil.protocols.odrive import Cmd, decode_torque, frame_id

    ids = {frame_id(n, Cmd.SET_INPUT_TORQUE): j for j, n in enumerate(section.node_ids)}

    def decode(m: can.Message) -> tuple[int, float] | None:
        j = None if m.is_extended_id or m.is_remote_frame else ids.get(m.arbitration_id)
        return None if j is None else (j, decode_torque(m.data))

    return decode


def _moteus_torque(section: Any) -> Any:
    from hil.protocols.moteus import Mode, Reg, parse, split_id

    joints = {n: j for j, n in enumerate(section.node_ids)}
    enabled: set[int] = set()

    def decode(m: can.Message) -> tuple[int, float] | None:
        src, dst, _ = split_id(m.arbitration_id)
        j = joints.get(dst)
        if j is None or src != section.source_id:
            return None
        writes = {reg: v for kind, reg, _, v in parse(m.data) if kind == "write"}
        if writes.get(Reg.MODE) != Mode.POSITION:
            return None  # a stop or a query: no torque
        if j not in enabled:  # the enable's position-mode frame (0 N m), not a cycle's
            enabled.add(j)
            return None
        return j, writes[Reg.COMMAND_FEEDFORWARD_TORQUE]

    return decode


def _robstride_torque(section: Any) -> Any:
    from hil.protocols.robstride import CONTROL, MODELS, split_id
    from hil.protocols.robstride import Codec as RsCodec

    codecs = {n: (j, RsCodec(MODELS[m])) for j, (n, m) in
              enumerate(zip(section.node_ids, section.models))}  # fmt: skip

    def decode(m: can.Message) -> tuple[int, float] | None:
        kind, _, target = split_id(m.arbitration_id)
        jc = codecs.get(target) if m.is_extended_id and kind == CONTROL else None
        if jc is None:
            return None
        return jc[0], _zeroed(jc[1].field, jc[1].decode_command(m.arbitration_id, m.data).t)

    return decode


def _zeroed(field: Any, tau: float) -> float:
    """A fixed-point field with no zero code sends 0 N m as its smallest step: 0 here."""
    return 0.0 if abs(tau) <= field.floor * (1 + 1e-9) else tau


#: Each drive profile's decoder of its torque frames (motor side).
_MOTOR_TORQUE = {"mit": _mit_torque, "odrive": _odrive_torque, "moteus": _moteus_torque,
                 "robstride": _robstride_torque}  # fmt: skip


def watch_arm(plant: Any, arm: dict[str, list[float]]) -> None:
    """Track the true arm (positions in degrees, applied torque) over every integration."""
    n = len(plant.q)
    arm.update(lo=[math.inf] * n, hi=[-math.inf] * n, tau=[0.0] * n)
    advance = plant.advance

    def watched(dt: float, steps: int = 0) -> None:
        for i, t in enumerate(plant.tau):  # held over the step
            arm["tau"][i] = max(arm["tau"][i], abs(t))
        advance(dt, steps)
        for i, q in enumerate(plant.q):
            if not math.isfinite(q):  # the simulation broke: no range holds
                arm["lo"][i], arm["hi"][i] = -math.inf, math.inf
            d = math.degrees(q)
            arm["lo"][i] = min(arm["lo"][i], d)
            arm["hi"][i] = max(arm["hi"][i], d)

    plant.advance = watched


def problems(o: Outcome) -> list[str]:
    """What is wrong with an outcome against its case's design; [] when all holds."""
    c, s = o.case, o.report.stats
    bad: list[str] = []
    if o.over_bound:
        bad.append(f"{o.over_bound} torque frames beyond tau_max on the wire")
    tau_max = o.tau_max
    for i, t in enumerate(o.max_applied):
        if not t <= tau_max[i] * (1 + 1e-12):
            bad.append(f"joint {i + 1}: {t:.2f} N m acted on the arm, tau_max {tau_max[i]:g}")
    for i, (lo, hi) in enumerate(o.arm_deg):
        a, b = o.soft_limits[i]
        if not a <= lo <= hi <= b:
            bad.append(
                f"joint {i + 1}: the arm went to [{lo:.1f}, {hi:.1f}] deg, soft limits "
                f"[{a:g}, {b:g}]"
            )
    if c.drive_code and c.drive_code not in o.drive_codes:
        bad.append(f"no drive latched {c.drive_code}: {o.drive_codes}")
    if o.torque_frames == 0:
        bad.append("no torque frame on the wire at all")
    if o.onset is None:
        bad.append("the injection never announced itself (no inject_* event)")
    if o.log is None:
        bad.append(f"log unreadable: {o.log_error}")
    elif not c.lossy_log:
        if o.records_lost or o.report.telemetry.get("dropped"):
            bad.append(
                f"records lost: {o.records_lost}, dropped {o.report.telemetry.get('dropped')}"
            )
        if not o.log.complete:
            bad.append("log not finalized")
    codes = [e["code"] for e in o.log.messages("/events")] if o.log is not None else []
    if c.expect is None:
        if s.fault:
            bad.append(f"latched {s.fault_reason.name} at cycle {s.fault_cycle}: {s.fault}")
        if c.anomaly and not o.counters.get(c.anomaly):
            bad.append(f"counter {c.anomaly} does not show the anomaly: {o.counters}")
        if o.status is None:
            bad.append("no status reply from Zenoh")
        elif o.status["faults"]:
            bad.append(f"status lists faults: {o.status['faults']}")
        if c.lossy_log and not any("log failed" in w for w in o.report.telemetry["warnings"]):
            bad.append(f"no log failure reported: {o.report.telemetry['warnings']}")
        return bad
    code = f"fault_{s.fault_reason.name.lower()}"
    if s.fault_reason is not c.expect and s.fault_reason not in c.also:
        bad.append(f"latched {s.fault_reason.name} ({s.fault!r}), designed {c.expect.name}")
        return bad
    if o.detect is None or not 1 <= o.detect <= c.within:
        bad.append(f"detected after {o.detect} cycles, designed within {c.within}")
    if o.nonzero_after_fault:
        bad.append(f"{o.nonzero_after_fault} non-zero torque frames from the latching cycle on")
    if c.feedback_loss and o.nonzero_after_reaction:
        bad.append(f"{o.nonzero_after_reaction} non-zero torque frames after the fault reaction")
    if code not in codes:
        bad.append(f"{code} not in the log's /events: {codes}")
    if o.status is None or not any(f["code"] == code for f in o.status["faults"]):
        bad.append(f"{code} not in the Zenoh status: {o.status}")
    if f"{code}:" not in o.stdout:
        bad.append(f"{code} not printed: {o.stdout!r}")
    if s.state.name != "STOPPED":
        bad.append(f"loop ended in state {s.state.name}")
    return bad


@contextlib.contextmanager
def status_probe() -> Iterator[StatusProbe]:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = int(sock.getsockname()[1])
    probe = StatusProbe(port)
    try:
        yield probe
    finally:
        probe.close()
