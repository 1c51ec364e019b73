"""The host's own cycle, timed apart from the simulated drives (``hil bench``'s host rows).

A bench-only synthetic rig of ``n`` joints on one or two ``hil_inproc`` buses: every
shipped drive profile's real joint I/O, a PD controller of width ``n`` and
:class:`ChainPlant` (``n`` decoupled damped inertias, one explicit step per frame), run by
the real :class:`~hil.loop.ControlLoop` with a record ring. The profile's simulated drives
answer for a warm-up, then a :class:`ReplayStub` replays their answers: on a real rig the
drives are other machines, and simulated ones in the loop's thread would also fill its
caches with their work. Per cycle the loop times SYNC or commands out, collect,
controller, clamp, encode, send and record, less the time spent inside the replay
(:func:`hil.inproc.handler_seconds`): what a real rig's host pays, but for the bus's own
cost per frame (``hil_inproc`` here; a system call each on SocketCAN). The paper's arm and
controller are 2-DOF; at 6 and 7 joints this rig stands in for a real arm's host path.

The same rig at the bench's full duration is the host-only run: its missed slots compare
with the bare loop's as a real rig's would.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import struct
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, cast

from .budget import cycle_time_s
from .bus import open_bus
from .canids import RoleMap
from .clock import MonotonicClock
from .controllers.base import Controller
from .drives.base import JointIO
from .drives.composite import CompositeIO
from .inproc import handler_seconds
from .loop import ControlLoop, LoopTiming, percentiles
from .plugins import DriveContext, drive_profiles
from .protocols.default import ACK_CYCLE_MASK, LAYOUTS, FrameKind
from .realtime import GcPause, apply_thread
from .record import RecordLayout, RecordRing
from .runconfig import RunConfig
from .safety import Safety, SafetyConfig
from .signals import join_or_stop

TAU_MAX = 10.0  # N m, every synthetic joint
WIRE_BITRATE = 1_000_000  # classic CAN at 1 Mbit/s for the wire-time column


class ChainPlant:
    """``n`` decoupled joints ``J q̈ = τ − b q̇``: a plant whose cost is next to nothing.

    Duck-typed as :class:`firmware_sim.plant.Plant` (the simulator is an optional part,
    so the host does not subclass it): what the drive nodes read and call.
    """

    J = 0.05  # kg m^2
    b = 0.5  # N m s / rad

    def __init__(self, n: int) -> None:
        self.n = n
        self.substeps = 1
        self.torque_bounds = [TAU_MAX] * n
        self.q = [0.0] * n
        self.dq = [0.0] * n
        self.tau = [0.0] * n
        self.time = 0.0

    def apply_joint(self, i: int, u: float) -> None:
        t = self.torque_bounds[i]
        self.tau[i] = t if u > t else (-t if u < -t else float(u))

    def apply(self, u: Sequence[float]) -> None:
        for i, v in enumerate(u):
            self.apply_joint(i, v)

    def advance(self, dt: float, steps: int = 0) -> None:
        q, dq, tau, J, b = self.q, self.dq, self.tau, self.J, self.b
        for i in range(self.n):  # semi-implicit Euler, stable for dt < 2 J / b
            dq[i] += dt * (tau[i] - b * dq[i]) / J
            q[i] += dt * dq[i]
        self.time += dt

    def positions(self) -> list[float]:
        return list(self.q)


class _Width:
    """What :class:`Controller` reads of a robot model: its width."""

    def __init__(self, n: int) -> None:
        self.n, self.p = n, 0


class BenchPd(Controller):
    """A PD law of width ``n`` in plain floats, costed like the paper's controllers."""

    name: ClassVar[str] = "bench-pd"
    kp = 20.0  # N m / rad
    kd = 1.0  # N m s / rad

    def __init__(self, n: int, period_s: float, q_d: Sequence[float]) -> None:
        super().__init__(cast(Any, _Width(n)), period_s, q_d)
        self._q_last: list[float] | None = None

    def step(self, q: Sequence[float]) -> list[float]:
        u, err, qd, kp, kd = self.u, self.q_err, self.q_d, self.kp, self.kd
        last = self._q_last if self._q_last is not None else q
        inv_t = 1.0 / self.period_s
        for i in range(self.n):
            e = qd[i] - q[i]
            err[i] = e
            u[i] = kp * e - kd * (q[i] - last[i]) * inv_t
        if self._q_last is None:
            self._q_last = list(q)
        else:
            self._q_last[:] = q
        return u


#: Each profile's models and ids for the synthetic rig: motors whose torque field carries
#: :data:`TAU_MAX` (an AK80-9's ±18 N m, an RS01's ±17 N m), ids from 1 (ODrive's from 0).
_MODEL = {"mit": "AK80-9", "robstride": "RS01"}
#: Profiles whose twins need a CAN FD bus (moteus: 5 Mbit/s data phase for the wire time).
_FD_DATA_BITRATE = {"moteus": 5_000_000}


def synthetic_contexts(
    cfg: RunConfig, profile: str, n: int, buses: int
) -> list[tuple[DriveContext, list[int]]]:
    """The drive groups of ``n`` joints split over ``buses`` buses, node ids 1.. on each."""
    prof = drive_profiles.get(profile)
    per = [list(range(k, n, buses)) for k in range(buses)]
    out = []
    for joints in per:
        k = len(joints)
        first = 0 if profile == "odrive" else 1
        fields: dict[str, Any] = {"node_ids": tuple(range(first, first + k))}
        if profile == "cia402":
            fields["rated_torque_nm"] = ()
        if profile in _MODEL:
            fields["models"] = (_MODEL[profile],) * k
        base = cfg.sections.get(prof.section) or prof.config()
        section = dataclasses.replace(base, **fields)
        ctx = DriveContext(cfg, section, tuple(joints), (TAU_MAX,) * k, (TAU_MAX,) * k)
        out.append((ctx, joints))
    return out


def wire_us(cfg: RunConfig, profile: str, n: int, buses: int) -> float:
    """The busiest bus's worst-case wire time per cycle at :data:`WIRE_BITRATE` (µs)."""
    prof = drive_profiles.get(profile)
    assert prof.frames is not None
    data = _FD_DATA_BITRATE.get(profile)
    return 1e6 * max(
        cycle_time_s(prof.frames(ctx), WIRE_BITRATE, data)
        for ctx, _ in synthetic_contexts(cfg, profile, n, buses)
    )


def _per_cycle(out: array) -> Any:
    """:func:`handler_seconds` for the loop, which reads it at a cycle's start and end,
    also writing each cycle's drives' time (µs) into ``out``."""
    cycle = [0]
    start: list[float | None] = [None]  # the reading at the cycle's start, until its end

    def clock() -> float:
        v = handler_seconds()
        t0 = start[0]
        if t0 is None:
            start[0] = v
        else:
            out[cycle[0]] = (v - t0) * 1e6
            cycle[0] += 1
            start[0] = None
        return v

    return clock


#: How long the simulated drives answer before a stub replays them, in their heartbeat
#: periods ([sim] heartbeat_period_s): every periodic frame is seen at least once.
WARMUP_PERIODS = 1.5


class ReplayStub:
    """Drives whose answers are prepared ahead: what the simulated ones sent, replayed.

    While the host runs cycles against the simulated drives for a while, the stub records what
    they send in answer to each frame id (the fewest frames seen: the answers proper) and
    what else they send (heartbeats). Installed, it answers each frame with the recorded
    frames, ``patch`` bringing them up to date (the default protocol's cycle echo), and
    sends the heartbeats at their period: per frame a dict look-up and the sends, with no
    protocol logic and no plant. Its time is inside the bus handler, so the loop's host
    path still excludes it, and the bench reports it as the drives' share.
    """

    def __init__(self, bus: Any, patch: Any, key: Callable[[Any], int]) -> None:
        self.bus = bus
        self.patch = patch
        #: The bits of a frame's id that say which answer it draws (the profile's declared
        #: ids, :meth:`hil.canids.RoleMap.key`: a Robstride torque rides in its id).
        self.key = key
        self.seen: dict[int, list[list[Any]]] = {}  # per frame id: what each one drew
        self._send = bus.send
        inner = bus.handler
        key = self.key

        def recording(msg: Any) -> None:
            sent: list[Any] = []

            def send(m: Any, timeout: float | None = None) -> None:
                sent.append(copy.deepcopy(m))  # its own data: the patch rewrites it
                self._send(m)

            bus.send = send
            try:
                inner(msg)
            finally:
                bus.send = self._send
            self.seen.setdefault(key(msg), []).append(sent)
            patch(msg, [])  # the patch follows the frames' sequence from the start

        bus.handler = recording

    def install(self, heartbeat_period_s: float) -> None:
        # The latest of the shortest answers: the drives' state as the host left it.
        answers = {i: min(reversed(runs), key=len) for i, runs in self.seen.items()}
        answer_ids = {m.arbitration_id for v in answers.values() for m in v}
        periodic = {
            m.arbitration_id: m
            for runs in self.seen.values()
            for sent in runs
            for m in sent
            if m.arbitration_id not in answer_ids
        }
        others = list(periodic.values())
        patch, send = self.patch, self._send
        due = [time.monotonic()]
        none: list[Any] = []

        key = self.key

        def on_frame(msg: Any) -> None:
            replies = answers.get(key(msg), none)
            if replies:
                patch(msg, replies)
                for m in replies:
                    send(m)
            now = time.monotonic()
            if now >= due[0]:
                due[0] = now + heartbeat_period_s
                for m in others:
                    send(m)

        self.bus.handler = on_frame


def _answer_key(prof: Any, ctx: DriveContext) -> Callable[[Any], int]:
    """What a frame asks, from the profile's declared ids: its whole id where every id
    with a role is exact (the look-up is the replay's own cost, counted with the host's
    by bench/bench_host_instructions.py: kept to an attribute read there)."""
    ids = [] if prof.can_ids is None else [c for c in prof.can_ids(ctx) if c.role]
    if all(c.exact for c in ids):
        return _whole_id
    return RoleMap(ids).key


def _whole_id(msg: Any) -> int:
    return int(msg.arbitration_id)


def cycle_patch(profile: str, ctx: DriveContext) -> Any:
    """What a stub must update in its recorded answers: the default protocol's STATE frames
    echo the low 16 bits of the SYNC's cycle and acknowledge the previous SYNC's low 6 bits
    (with what was done with the set-points, kept as recorded: applied); CiA 402's TPDO1
    carries nothing of the SYNC."""
    if profile != "hil":
        return lambda msg, replies: None
    wc = ctx.section
    off = 0
    for f in LAYOUTS[FrameKind.STATE].fields:
        if f.name == "cycle":
            break
        off += struct.calcsize("<" + f.code)
    state_ids = {wc.state_base + node for node in wc.node_ids}
    flags = off + 3  # after the cycle (H) and the state (B)
    prev = [-1]

    def patch(msg: Any, replies: list[Any]) -> None:
        if msg.arbitration_id == wc.sync_id and len(msg.data) == 4:
            d = msg.data
            for m in replies:
                if m.arbitration_id in state_ids:
                    m.data[off] = d[0]
                    m.data[off + 1] = d[1]
                    if prev[0] >= 0:
                        m.data[flags] = (m.data[flags] & 0xC0) | (prev[0] & ACK_CYCLE_MASK)
            prev[0] = d[0]

    return patch


@dataclasses.dataclass
class HostRun:
    host_us: Any  # per cycle: the host path alone
    drive_us: Any  # per cycle: inside the inline drives
    latency_us: Any  # per cycle: SYNC sent -> last torque frame sent
    lateness_us: Any
    missed: int
    late_wakes: int
    overruns: int
    stale: int
    cpu_s: float
    busy_s: float
    seconds: float
    fault: str


def run_host(
    cfg: RunConfig,
    profile: str,
    n: int,
    buses: int,
    rate_hz: float,
    duration_s: float,
) -> HostRun:
    """One timed run of the synthetic rig (the loop in its own thread, the bench's options).

    After a few cycles with the simulated drives, each bus's drives are replaced by a
    :class:`ReplayStub` of what they answered.
    """
    from .plugins import load_simulator

    load_simulator()  # the simulated drives are the optional part: refused here if absent

    period = 1.0 / rate_hz
    cfg = cfg.with_overrides(run={"period_s": period, "lockstep": False})
    prof = drive_profiles.get(profile)
    tag = f"hil-host-{time.monotonic_ns()}"
    host_buses: list[Any] = []
    sim_buses: list[Any] = []
    ring: RecordRing | None = None
    nodes: list[Any] = []
    contexts = synthetic_contexts(cfg, profile, n, buses)
    try:
        members: list[tuple[JointIO, tuple[int, ...]]] = []
        for k, (ctx, joints) in enumerate(contexts):
            bc = dataclasses.replace(
                cfg.bus,
                interface="hil_inproc",
                channel=f"{tag}-{k}",
                fd=profile in _FD_DATA_BITRATE,
            )
            hb, sb = open_bus(bc), open_bus(bc)
            host_buses.append(hb)
            sim_buses.append(sb)
            # The joints are decoupled: each bus's drives may have a plant of their own.
            node = prof.sim_factory()(ctx, sb, ChainPlant(len(joints)), False)
            if nodes:
                node.share_time(nodes[0])
            nodes.append(node)
            node.attach_inline()
            members.append((prof.open_io(ctx, hb), ctx.joints))
        rt = cfg.realtime
        io: JointIO = members[0][0] if buses == 1 else CompositeIO(members, n)
        io.startup(cfg.run.startup_timeout_s, enable=False)
        io.enable(cfg.run.startup_timeout_s)
        stubs = [
            ReplayStub(sb, cycle_patch(profile, ctx), _answer_key(prof, ctx))
            for sb, (ctx, _) in zip(sim_buses, contexts)
        ]
        # Long enough for every periodic frame (heartbeats) to be seen at least once.
        k, end = 0, time.monotonic() + WARMUP_PERIODS * cfg.sim.heartbeat_period_s
        while time.monotonic() < end:
            io.begin_cycle(k)
            io.collect(k, 0.1)
            io.send_torques([0.0] * n, k)
            time.sleep(period)
            k += 1
        for st in stubs:
            st.install(cfg.sim.heartbeat_period_s)
        q_d = [0.2] * n
        ctrl = BenchPd(n, period, q_d)
        safety = Safety(
            SafetyConfig(tau_max=(TAU_MAX,) * n, soft_limits_deg=((-170.0, 170.0),) * n),
            period,
        )
        slots = round(duration_s * rate_hz)
        history = slots + 16
        ring = RecordRing(RecordLayout(n, ctrl.p, ctrl.state_layout()), capacity=history)
        # A replay answers no disable, and the bench needs none confirmed: a short wait.
        timing = LoopTiming(
            period_s=period,
            rx_deadline_fraction=cfg.run.rx_deadline_fraction,
            shutdown_timeout_s=0.02,
        )
        loop = ControlLoop(
            ctrl,
            io,
            safety,
            MonotonicClock(cfg.run.spin_s),
            timing,
            (TAU_MAX,) * n,
            ring=ring,
            history=history,
        )
        loop.stats.host_us = array("d", bytes(8 * history))
        drive = array("d", bytes(8 * history))
        loop.drive_seconds = _per_cycle(drive)
        latency = loop.stats.latency_us
        err: list[BaseException] = []

        def body() -> None:
            try:
                apply_thread(rt.priority, rt.cpu, "loop thread")
                loop.run(duration_s)
            except BaseException as exc:  # surfaced below
                err.append(exc)

        th = threading.Thread(target=body, name="control-loop")
        with GcPause(rt.gc_freeze):
            th.start()
            try:
                join_or_stop(th, loop.stop)
            finally:
                loop.shutdown()
        if err:
            raise err[0]
        s = loop.stats
        c = s.cycles
        host = s.host_us[:c]
        return HostRun(
            host,
            drive[:c],
            latency[:c],
            s.lateness_us[:c],
            s.missed,
            s.late_wakes,
            s.overruns,
            s.stale_cycles,
            s.cpu_s,
            s.busy_s,
            slots * period,
            s.fault,
        )
    finally:
        for b in host_buses + sim_buses:
            b.shutdown()
        if ring is not None:
            ring.close()


#: About how long a host-path run takes beyond its measured seconds (start-up, warm-up,
#: shutdown), for the bench's estimate of its own length.
HOST_SETUP_S = 0.5
#: The profiles of the host-path table: every shipped one.
PROFILES = ("hil", "cia402", "mit", "odrive", "moteus", "robstride")
#: (profile, joints, buses) of the host-path table.
MATRIX = tuple((p, n, b) for p in PROFILES for n in (2, 6, 7) for b in (1, 2))


#: The work floor's cycle: about as much plain Python as the default protocol's host path
#: at 7 joints on two buses.
FLOOR_WORK_US = 50.0


def _work(k: int) -> float:
    """Plain Python arithmetic, the same every call: a cycle's worth of CPU and no I/O."""
    x = 0.0
    for i in range(k):
        x += i * 0.5
    return x


def work_floor(rate_hz: float, duration_s: float, rt: Any, spin_s: float) -> array:
    """The same :data:`FLOOR_WORK_US` of work every slot, timed (µs), on the loop's
    deadlines and options: how far this machine alone (preemption, interrupts, a busy
    sibling CPU, caches other processes took) stretches a cycle of fixed work. Its p99 over
    its p50 is the tail a host path of that length cannot beat here."""
    k, runs = 1000, []
    for _ in range(51):  # calibrated flat out: the median of 51 runs
        t = time.perf_counter()
        _work(k)
        runs.append(time.perf_counter() - t)
    iters = max(1, round(k * FLOOR_WORK_US * 1e-6 / sorted(runs)[25]))
    period, n = 1.0 / rate_hz, round(duration_s * rate_hz)
    out = array("d", bytes(8 * n))
    perf = time.perf_counter
    stop = threading.Event()

    def body() -> None:
        apply_thread(rt.priority, rt.cpu, "work floor")
        clock = MonotonicClock(spin_s)
        t0 = clock.now()
        for slot in range(n):
            if stop.is_set():
                return
            clock.sleep_until(t0 + slot * period)
            t = perf()
            _work(iters)
            out[slot] = (perf() - t) * 1e6

    th = threading.Thread(target=body, name="work-floor")
    with GcPause(rt.gc_freeze):
        th.start()
        join_or_stop(th, stop.set)
    return out


def cat(runs: Sequence[HostRun], name: str) -> array:
    out = array("d")
    for r in runs:
        out.extend(getattr(r, name))
    return out


#: A stretch of :data:`SLOWED_WINDOW_S` whose median host path took :data:`SLOWED` times the
#: configuration's p50 or more: the machine, not a cycle's work, was slow for all of it.
SLOWED = 1.5
SLOWED_WINDOW_S = 0.1


def slowed_share(runs: Sequence[HostRun], p50: float) -> float:
    """The share of cycles in slowed windows (:data:`SLOWED`).

    A cycle's own work varies cycle by cycle; a neighbour on a shared host (a sibling
    hyperthread, the memory bus) slows every cycle of a stretch, which is what a window's
    median shows. Where this share reaches 1 %, the p99 is the neighbour's.
    """
    slow = total = 0
    for r in runs:
        h, n = r.host_us, len(r.host_us)
        w = max(1, round(n * SLOWED_WINDOW_S / r.seconds)) if r.seconds > 0 else max(n, 1)
        for k in range(0, n, w):
            chunk = sorted(h[k : k + w])
            total += len(chunk)
            if chunk[len(chunk) // 2] >= SLOWED * p50:
                slow += len(chunk)
    return slow / total if total else 0.0


def summarize_host(runs: Sequence[HostRun]) -> dict[str, Any]:
    """One configuration's rounds merged: its host path, the drives' share, its misses."""
    host, drive, late = cat(runs, "host_us"), cat(runs, "drive_us"), cat(runs, "lateness_us")
    lat_all = cat(runs, "latency_us")
    lat = percentiles(lat_all, len(lat_all))
    seconds = sum(r.seconds for r in runs)
    hp = percentiles(host, len(host))
    return {
        "cycles": len(host),
        "p50": hp["p50"],
        "p99": hp["p99"],
        "p999": hp["p999"],
        "slowed_share": slowed_share(runs, hp["p50"]),
        "drive_us": {
            k: v for k, v in percentiles(drive, len(drive)).items() if k in ("p50", "p99")
        },
        "jitter_us": percentiles(late, len(late)),
        "latency_us": {"p50": lat["p50"], "p99": lat["p99"]},
        "missed": sum(r.missed for r in runs),
        "late_wakes": sum(r.late_wakes for r in runs),
        "overruns": sum(r.overruns for r in runs),
        "stale": sum(r.stale for r in runs),
        "cpu_share": sum(r.cpu_s for r in runs) / max(seconds, 1e-9),
        "busy_share": sum(r.busy_s for r in runs) / max(seconds, 1e-9),
        "fault": next((r.fault for r in runs if r.fault), ""),
    }


def limits_rows(
    cfg: RunConfig, rate_hz: float, table: dict[tuple[str, int, int], dict[str, Any]]
) -> list[dict[str, Any]]:
    """CPU time per cycle (host path p99) beside wire time per cycle: which one binds.

    The CPU limit is one core doing nothing but the host path (``1 / p99``); the wire
    limit is the busiest bus at :data:`WIRE_BITRATE` within its budget share.
    """
    share = cfg.bus.budget_share
    rows = []
    for (profile, n, buses), h in table.items():
        wire = wire_us(cfg, profile, n, buses)
        cpu_hz = 1e6 / h["p99"] if h["p99"] > 0 else math.inf
        wire_hz = share * 1e6 / wire
        rows.append(
            {
                "profile": profile,
                "joints": n,
                "buses": buses,
                "cpu_us": h["p99"],
                "wire_us": wire,
                "cpu_max_hz": cpu_hz,
                "wire_max_hz": wire_hz,
                "binds": "CPU" if cpu_hz < wire_hz else "wire",
                "fits": min(cpu_hz, wire_hz) >= rate_hz,
            }
        )
    return rows


def host_cycle_json(table: dict[tuple[str, int, int], dict[str, Any]]) -> dict[str, Any]:
    """``{profile: {joints: {p50, p99 (one bus), buses: {"1": .., "2": ..}}}}`` in µs."""
    out: dict[str, Any] = {}
    for (profile, n, buses), h in table.items():
        entry = out.setdefault(profile, {}).setdefault(str(n), {"buses": {}})
        figures = {"p50": h["p50"], "p99": h["p99"], "replay_p50": h["drive_us"]["p50"],
                   "slowed_share": h["slowed_share"]}  # fmt: skip
        entry["buses"][str(buses)] = figures
        if buses == 1:
            entry.update(p50=h["p50"], p99=h["p99"])
    return out


def print_host(result: dict[str, Any], rate_hz: float) -> None:
    """The host-path table with both limits side by side, after the work floor."""
    wf = result["work_floor_us"]
    print(
        f"  work floor: {wf['work_us']:g} us (flat out) of plain Python every cycle: "
        f"p50 {wf['p50']:.1f} p99 {wf['p99']:.1f} p99.9 {wf['p999']:.1f} us (this machine's "
        "tail for a cycle's work)"
    )
    print(
        f"  host path per cycle (SYNC or commands out .. record; the drives' answers replayed, "
        f"less the replay), {result['host_s']:g} s each; slowed: the share of cycles in "
        f"{SLOWED_WINDOW_S:g} s windows whose median took {SLOWED:g}x the p50 or more (the "
        f"machine slow for all of them); wire time at {WIRE_BITRATE / 1e6:g} Mbit/s, worst case"
    )
    print(
        f"  {'profile':9} {'joints':>6} {'buses':>5} {'p50':>7} {'p99':>7} {'slowed':>6}"
        f" {'replay p50':>10} {'wire/cycle':>10} {'CPU fits':>9} {'wire fits':>9}  binds"
    )
    hc = result["host_cycle_us"]
    for row in result["limits"]:
        h = hc[row["profile"]][str(row["joints"])]["buses"][str(row["buses"])]
        ok = "" if row["fits"] else f"  (not at {rate_hz:g} Hz)"
        print(
            f"  {row['profile']:9} {row['joints']:6d} {row['buses']:5d} {h['p50']:7.1f} "
            f"{h['p99']:7.1f} {100 * h['slowed_share']:5.1f}% {h['replay_p50']:10.1f} "
            f"{row['wire_us']:10.0f} "
            f"{row['cpu_max_hz']:7.0f}Hz {row['wire_max_hz']:7.0f}Hz  {row['binds']}{ok}"
        )
