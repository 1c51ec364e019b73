"""Putting a run together: bus, drive profile, controller, safety, loop, telemetry, UI.

``hil demo`` (loop and simulated drives in one process), ``hil run`` (the loop
alone, against ``hil sim`` or real drives) and the benchmarks all go through
:func:`run`, so there is one start-up and one shutdown sequence to trust.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from . import __version__
from .bus import open_bus
from .canlog import CaptureBus, capture_on
from .clock import Clock, ManualClock, MonotonicClock
from .controllers import make_controller
from .controllers.base import PaperController
from .drives.base import JointIO
from .drives.composite import CompositeIO
from .errors import ConfigError, FaultError, LogError, StartupError
from .faults import FaultInjector
from .loop import ControlLoop, LoopStats, LoopTiming, percentiles
from .model import RobotModel, make_model
from .realtime import GcPause, apply_process, apply_thread
from .record import LoopState
from .runconfig import RunConfig
from .safety import EnergyCheck, Safety, sign_proof_limits
from .settling import settling_lines
from .signals import on_stop_signals
from .tuning import check, clamp_warnings


def make_io(cfg: RunConfig, buses: Sequence[Any]) -> JointIO:
    """The rig's joint I/O: one profile's, or several groups' (or one through a transmission)
    behind a :class:`CompositeIO`, in joint space."""
    members = [
        (prof.open_io(ctx, bus), ctx.joints) for (prof, ctx), bus in zip(cfg.contexts(), buses)
    ]
    if len(members) == 1 and cfg.transmission.identity:
        return members[0][0]
    return CompositeIO(members, cfg.robot.n, cfg.transmissions())


def feedback_fields(cfg: RunConfig) -> tuple[str, ...]:
    """The feedback fields some drive group of the run measures (the record's optional ones)."""
    from .record import FEEDBACK_FIELDS

    got: set[str] = set()
    for prof, ctx in cfg.contexts():
        if prof.measures is not None:
            got.update(prof.measures(ctx))
    return tuple(f for f in FEEDBACK_FIELDS if f in got)


def run_meta(cfg: RunConfig, start_ns: int, inline: bool = False) -> dict[str, Any]:
    """What the log records of the run; ``inline``: the drives are served on ``hil_inproc``
    (:func:`run`), which the recorded config then says instead of the configured bus."""
    resolved = cfg.resolved()
    if inline:
        for bus in [resolved["bus"], *resolved["buses"].values()]:
            bus["interface"] = "hil_inproc"
    return {
        "controller": cfg.gains.kind,
        "profiles": [g.profile for g in cfg.groups],
        "rig": cfg.telemetry.rig,
        "rate_hz": 1.0 / cfg.run.period_s,
        "period_s": cfg.run.period_s,
        "package_version": __version__,  # the recorder adds git revision, host, start time
        "python": platform.python_version(),
        "start_time_ns": start_ns,
        "torque_bounds": list(cfg.robot.torque_bounds),
        "lockstep": cfg.run.lockstep,
        "dry_run": cfg.run.dry_run,
        "config": resolved,
    }


@dataclass
class RunReport:
    stats: LoopStats
    log_path: Path | None = None
    telemetry: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    io_counters: Any = None  # the joint I/O's frame counters (IOCounters)
    interrupted: str = ""  # the signal (SIGINT, SIGTERM, SIGHUP) that ended the run, if one did
    faults: Any = None  # the run's FaultInjector (what was injected, for tests)
    energy_peak: float | None = None  # the energy balance's largest gain (J), where checked

    @property
    def faulted(self) -> bool:
        return bool(self.stats.fault)


#: The status line's lateness p99 covers the last second, at most this many cycles: the
#: sort runs in the main thread holding the GIL, so it must stay short (2048: ~0.2 ms).
STATUS_WINDOW = 2048


class StatusPrinter:
    """The live status line and the event lines, printed from the main thread only."""

    def __init__(
        self,
        loop: ControlLoop,
        out: TextIO,
        quiet: bool,
        telemetry_down: str | None = None,
        recorder_alive: Callable[[], bool] | None = None,
        io_counters: Callable[[dict[str, int]], None] | None = None,
    ) -> None:
        self.loop = loop
        self.io_counters = io_counters  # where the frame counters go (the live status)
        self._io_sent: dict[str, int] = {}
        self.out = out
        self.quiet = quiet
        # Shown on every line: a start-up warning scrolls away, a dead telemetry must not.
        self.telemetry_down = telemetry_down
        self.recorder_alive = recorder_alive  # the telemetry process (log, live view)
        self.tty = out.isatty()
        self._last_event: tuple[float, str, str, str] | None = None
        self._last_line = 0.0
        self._window = min(STATUS_WINDOW, loop.history, max(1, round(1.0 / loop.timing.period_s)))

    def _publish_io(self) -> None:
        """The joint I/O's counters to the live status, when they changed."""
        if self.io_counters is None:
            return
        now = self.loop.io.counters.as_dict()
        if now != self._io_sent:
            self.io_counters(now)
            self._io_sent = now

    def _events(self) -> None:
        """Print the events queued since the last call (the loop's deque keeps the last 1024)."""
        evs = list(self.loop.events)  # a snapshot; the loop thread appends meanwhile
        start = 0
        if self._last_event is not None:
            for i in range(len(evs) - 1, -1, -1):
                if evs[i] is self._last_event:
                    start = i + 1
                    break
            else:
                self.out.write("(earlier events dropped: more than the event buffer holds)\n")
        for t, level, code, text in evs[start:]:
            if self.tty:
                self.out.write("\r\x1b[2K")
            self.out.write(f"[{t:8.3f} s] {level.upper():7} {code}: {text}\n")
        if evs:
            self._last_event = evs[-1]

    def _late_p99(self) -> float:
        lp = self.loop
        n = min(lp.stats.cycles, self._window)
        ring, end = lp.stats.lateness_us, lp.stats.cycles % lp.history
        recent = ring[end - n : end] if end >= n else ring[end - n :] + ring[:end]
        return percentiles(recent, n)["p99"]

    def line(self) -> str:
        lp = self.loop
        c = lp.controller
        s = lp.stats
        err = " ".join(f"{math.degrees(e):+7.2f}" for e in c.q_err)
        tau = " ".join(f"{v:+7.2f}" for v in lp.tau)
        th = " ".join(f"{v:7.3f}" for v in getattr(c, "theta_hat", ()))
        th = f"theta_hat={th}  " if th else ""
        p99 = self._late_p99()
        down = "" if self.telemetry_down is None else f"  TELEMETRY DOWN: {self.telemetry_down}"
        return (
            f"t={s.t:7.2f} s  err[deg]={err}  tau[Nm]={tau}  {th}"
            f"missed={s.missed} stale={s.stale_cycles} clamps={s.clamp_events} "
            f"late p99={p99:6.0f} us  {s.state.name}{down}"
        )

    def tick(self, final: bool = False) -> None:
        alive = self.recorder_alive
        if alive is not None and not alive():
            self.recorder_alive = None  # said once; the run goes on, its log ends here
            self.telemetry_down = "the telemetry process exited: no log or live view from here"
            self.loop.event(
                self.loop.stats.t, "error", "recorder_died", f"{self.telemetry_down} on"
            )
        self._events()
        self._publish_io()
        if self.quiet:
            return
        now = time.monotonic()
        if self.tty:
            self.out.write("\r\x1b[2K" + self.line() + ("\n" if final else ""))
        elif final or now - self._last_line >= 1.0:
            self.out.write(self.line() + "\n")
            self._last_line = now
        self.out.flush()


#: How long a run waits for its loop thread to end after asking it to stop: a cycle's
#: longest wait (lockstep's receive or record timeouts) is well inside it.
_STOP_JOIN_S = 5.0


def _limits(cfg: RunConfig) -> list[tuple[float, float]]:
    """The soft limits the run keeps to: for both signs until the directions are verified."""
    try:
        return sign_proof_limits(cfg.safety.soft_limits_deg, cfg.transmission.directions_verified)
    except ConfigError as exc:
        raise ConfigError(f"{cfg.path}: {exc}") from None


def _unverified(cfg: RunConfig, i: int) -> str:
    own = cfg.safety.soft_limits_deg[i]
    if _limits(cfg)[i] == tuple(own):
        return ""
    return (
        f" (its soft limits [{own[0]:g}, {own[1]:g}] for either sign of its transmission "
        "direction, unverified: run hil calibrate, which records transmission."
        "directions_verified)"
    )


def check_start_position(cfg: RunConfig, q: list[float]) -> None:
    """Enabling is refused unless every joint is inside its soft limits."""
    for i, (v, (lo, hi)) in enumerate(zip(q, _limits(cfg))):
        deg = math.degrees(v)
        if not lo <= deg <= hi:
            why = _unverified(cfg, i)
            where = f"[{lo:g}, {hi:g}] deg{why}" if why else f"its soft limits [{lo:g}, {hi:g}] deg"
            raise StartupError(
                f"joint {i + 1} is at {deg:.2f} deg, outside {where}: move it inside by hand "
                "(drives stay disabled) or widen safety.soft_limits_deg"
            )


def check_target(cfg: RunConfig) -> None:
    """A target whose mirror image is outside the soft limits is refused while the
    directions are unverified: were a sign wrong, the arm would be sent there."""
    for i, (qd, (lo, hi)) in enumerate(zip(cfg.run.q_d_deg, _limits(cfg))):
        if not lo <= qd <= hi:
            raise ConfigError(
                f"{cfg.path}: run.q_d_deg[{i}] = {qd:g} deg is outside [{lo:g}, {hi:g}] deg"
                + _unverified(cfg, i)
            )


def _sim_body(node: Any, cfg: RunConfig, warnings: list[str]) -> None:
    warnings += apply_thread(cfg.realtime.sim_priority, cfg.realtime.sim_cpu, "drive node thread")
    node.run()


def energy_check(cfg: RunConfig, model: RobotModel) -> EnergyCheck | None:
    """The energy balance of the arm, where the model has its inertia ``H(q)`` (not in a
    dry run, where a hand may move the arm)."""
    sc, dyn = cfg.safety, model.dynamics()
    if not sc.energy_margin_j or dyn is None or cfg.run.dry_run:
        return None
    window = max(2, round(sc.energy_window_s / cfg.run.period_s))
    delay = cfg.loop_timing().actuation_delay
    return EnergyCheck(model, dyn.inertia, delay, window, sc.energy_margin_j)


def preflight(cfg: RunConfig) -> list[str]:
    """Refuse what must not start; return warnings for what may (e.g. ε > ε_M)."""
    check_target(cfg)
    report = check(cfg.robot, cfg.gains, cfg.run.period_s, cfg.q_d, cfg.loop_timing())
    return list(report.warnings) + clamp_warnings(report, cfg.safety.tau_max)


def run(
    cfg: RunConfig,
    *,
    with_sim: bool = False,
    out: TextIO | None = None,
    quiet: bool = False,
    record: bool = True,
    on_loop: Callable[[ControlLoop], None] | None = None,
    sim_hook: Callable[[Any], None] | None = None,
    ring: Any = None,
) -> RunReport:
    """Start everything, run the loop in its own thread, shut down cleanly whatever happens."""
    stops = _StopSignals()
    with on_stop_signals(stops):
        return _run(cfg, stops, with_sim, out, quiet, record, on_loop, sim_hook, ring)


class _StopSignals:
    """Ctrl-C, SIGTERM and SIGHUP for the whole of a run, none of them lost.

    Before the loop runs a stop signal raises :class:`KeyboardInterrupt`, so start-up ends
    at once, and is latched too: raised inside a finalizer (Python prints "Exception
    ignored in" and drops it), a Ctrl-C during ENABLE once let the run go on with the
    drives enabled, so the latch is checked before the loop starts. While the loop runs a
    signal stops it; during the shutdown it is only recorded, so a second Ctrl-C cannot
    cut the disabling short.
    """

    def __init__(self) -> None:
        self.signal = ""  # the first stop signal's name
        self.loop: ControlLoop | None = None
        self.raising = True

    def __call__(self, signum: int) -> None:
        self.signal = self.signal or signal.Signals(signum).name
        if self.loop is not None:
            self.loop.stop()
        elif self.raising:
            raise KeyboardInterrupt(self.signal)

    def start(self, loop: ControlLoop) -> None:
        """``loop`` is about to run: a signal latched during start-up ends the run first."""
        if self.signal:
            raise KeyboardInterrupt(self.signal)
        self.loop = loop

    def shutting_down(self) -> None:
        self.raising = False


def _run(
    cfg: RunConfig,
    stops: _StopSignals,
    with_sim: bool,
    out: TextIO | None,
    quiet: bool,
    record: bool,
    on_loop: Callable[[ControlLoop], None] | None,
    sim_hook: Callable[[Any], None] | None,
    ring: Any,
) -> RunReport:
    out = out or sys.stdout
    warnings = preflight(cfg) + apply_process(cfg.realtime)
    lockstep = cfg.run.lockstep
    model = make_model(cfg.robot)
    controller = make_controller(model, cfg.gains, cfg.run.period_s, cfg.q_d)
    if cfg.run.q_c0 or cfg.run.phi_c0:
        if not isinstance(controller, PaperController):
            raise ConfigError(
                f"{cfg.path}: run.q_c0/phi_c0: controller {controller.name!r} has no q_c, phi_c"
            )
        controller.reset(cfg.run.q_c0 or None, cfg.run.phi_c0 or None)
    safety = Safety(cfg.safety, cfg.run.period_s, cfg.transmission.directions_verified)
    safety.energy = energy_check(cfg, model)
    clock: Clock = ManualClock() if lockstep else MonotonicClock(cfg.run.spin_s)
    timing = LoopTiming(
        period_s=cfg.run.period_s,
        rx_deadline_fraction=cfg.run.rx_deadline_fraction,
        lockstep=lockstep,
        lockstep_rx_timeout_s=cfg.run.lockstep_rx_timeout_s,
        shutdown_timeout_s=cfg.run.shutdown_timeout_s,
        exit_on_fault=cfg.run.exit_on_fault,
        dry_run=cfg.run.dry_run,
        record_wait_s=cfg.log.lockstep_wait_s,
    )
    faults = FaultInjector(cfg, with_sim)  # refuses what cannot be injected, first
    inline = with_sim and cfg.run.inline_sim
    capture = capture_on(
        cfg.log.can_frames,
        ["hil_inproc" if inline else cfg.bus_of(g).interface for g in cfg.groups],
    )
    telemetry = None
    if record and (cfg.log.enabled or cfg.telemetry.enabled):
        from .record import RecordLayout
        from .telemetry.process import TelemetryProcess

        attachments = {}
        for f in cfg.files:
            try:
                attachments[f.name] = f.read_bytes()
            except OSError as exc:
                raise ConfigError(f"{f}: cannot read for the log: {exc.strerror}") from None
        start_ns = time.time_ns()
        telemetry = TelemetryProcess(
            RecordLayout(model.n, model.p, controller.state_layout(), feedback_fields(cfg)),
            cfg.log,
            cfg.telemetry,
            run_meta(cfg, start_ns, inline=inline),
            attachments,
            capacity=cfg.log.ring_rows,
            can_capacity=cfg.log.can_ring if capture and cfg.log.enabled else 0,
        )
        warnings += telemetry.start(timeout=cfg.telemetry.start_timeout_s)
    buses: list[Any] = []
    nodes: list[Any] = []
    sim_threads: list[threading.Thread] = []
    loop: ControlLoop | None = None
    io: JointIO | None = None
    enabling = False  # ENABLE went out (or may have): the drives are disabled on every exit
    report = RunReport(stats=LoopStats(), warnings=warnings, faults=faults)
    t_wall = time.perf_counter()
    gc_pause = contextlib.ExitStack()
    try:
        # In-process drives are served inline, in the loop's thread, on hil_inproc: no
        # thread hand-off, no GIL contention. Real time stays real time: the plant still
        # integrates over wall-clock time with each torque held from its arrival.
        bus_cfgs = [
            dataclasses.replace(cfg.bus_of(g), interface="hil_inproc") if inline else cfg.bus_of(g)
            for g in cfg.groups
        ]
        frames = telemetry.can_ring if telemetry is not None else None
        host_buses = [
            faults.wrap(
                "host",
                open_bus(b) if frames is None else CaptureBus(open_bus(b), frames, i),
            )
            for i, b in enumerate(bus_cfgs)
        ]
        buses += host_buses
        if with_sim:
            from .plugins import load_simulator

            sim_buses = [faults.wrap("sim", open_bus(b)) for b in bus_cfgs]
            buses += sim_buses
            nodes = load_simulator().make_nodes(cfg, sim_buses, lockstep=lockstep)
            for node in nodes:
                if sim_hook is not None:
                    sim_hook(node)
                faults.on_sim(node)
                if inline:
                    node.attach_inline()
                else:
                    t = threading.Thread(
                        target=_sim_body,
                        args=(node, cfg, warnings),
                        name="firmware-sim",
                        daemon=True,
                    )
                    t.start()
                    sim_threads.append(t)
        buses += faults.attackers(bus_cfgs[0])  # a second node on the bus ([faults] attacks)
        for w in list(warnings):  # once the buses are open: a bus error is then one line
            print(f"warning: {w}", file=out)
        io = faults.wrap_io(make_io(cfg, host_buses))
        io.startup(cfg.run.startup_timeout_s, enable=False)
        check_start_position(cfg, io.q)
        # The one full collection before the drives are enabled: after ENABLE their
        # watchdogs run, and a long-lived process's heap takes longer to collect than
        # their grace for the first set-point.
        gc_pause.enter_context(GcPause(cfg.realtime.gc_freeze))
        if not cfg.run.dry_run:
            enabling = True
            io.enable(cfg.run.startup_timeout_s)
        loop = ControlLoop(
            faults.wrap_controller(controller),
            io,
            safety,
            clock,
            timing,
            cfg.robot.torque_bounds,
            ring=telemetry.ring if telemetry else ring,
            on_event=telemetry.event if telemetry else None,
        )
        stops.start(loop)
        if on_loop is not None:
            on_loop(loop)
        faults.on_loop(loop, telemetry)
        printer = StatusPrinter(
            loop,
            out,
            quiet,
            telemetry.telemetry_down if telemetry else None,
            telemetry.alive if telemetry else None,
            telemetry.io_counters if telemetry else None,
        )
        result: dict[str, BaseException] = {}

        rt = cfg.realtime

        def body() -> None:
            assert loop is not None
            try:
                for w in apply_thread(rt.priority, rt.cpu, "loop thread"):
                    loop.event(0.0, "warning", "realtime", w)
                loop.run(cfg.run.duration_s or None)
            except BaseException as exc:  # surfaced to the main thread below
                result["error"] = exc

        worker = threading.Thread(target=body, name="control-loop")
        worker.start()
        try:
            while worker.is_alive():
                worker.join(cfg.run.status_period_s)
                printer.tick()
        finally:  # whatever ends the wait (a status line that cannot be written): the
            # loop stops before it is shut down, never sending beside the shutdown
            stops.shutting_down()
            loop.stop()
            worker.join(_STOP_JOIN_S)
        loop.shutdown()
        printer.tick(final=True)
        report.stats = loop.stats
        report.io_counters = io.counters
        if safety.energy is not None and math.isfinite(safety.energy.peak):
            report.energy_peak = safety.energy.peak
        if "error" in result:
            raise result["error"]
    finally:
        stops.shutting_down()
        report.interrupted = stops.signal
        gc_pause.close()  # the collector back, whatever ended the run
        report.wall_s = time.perf_counter() - t_wall
        if loop is not None and loop.stats.state is not LoopState.STOPPED:
            with contextlib.suppress(Exception):  # bus gone: the drives' watchdogs take over
                loop.shutdown()
        elif loop is None and enabling and io is not None:
            # Start-up failed or was interrupted during or after ENABLE (a drive that did
            # not enable, Ctrl-C): the drives that did enable are disabled, not left on.
            with contextlib.suppress(Exception):
                io.disable(cfg.run.shutdown_timeout_s)
        for node in nodes:
            node.stop()
        for t in sim_threads:
            t.join(2.0)
        for b in buses:
            b.shutdown()
        if telemetry is not None:
            report.telemetry = telemetry.stop()
            report.log_path = telemetry.path
    return report


def summary_lines(cfg: RunConfig, report: RunReport) -> list[str]:
    s = report.stats
    bound = ", ".join(f"{b:g}" for b in cfg.robot.torque_bounds)
    lines = [
        f"cycles {s.cycles} ({s.cycles * cfg.run.period_s:.2f} s at {1 / cfg.run.period_s:g} Hz"
        f", wall {report.wall_s:.2f} s)",
        f"missed deadlines {s.missed} ({s.late_wakes} late wake-ups, {s.overruns} overruns),"
        f" stale cycles {s.stale_cycles}, clamp events {s.clamp_events}",
        "max |u| [N m] " + ", ".join(f"{v:.2f}" for v in s.max_abs_u) + f" (bounds T {bound});"
        " min margin " + ", ".join(f"{v:.2f}" for v in s.min_margin),
    ]
    # The settling and final error as `hil replay` words them for the run's log: one
    # definition (hil.settling), fed the cycles the log records.
    lines += settling_lines(
        s.settle,
        fault_reason=s.fault_reason.name if s.fault else "",
        last_cycle=round(s.t / cfg.run.period_s) if s.cycles else -1,
        period_s=cfg.run.period_s,
        duration_s=cfg.run.duration_s,
    )
    c = report.io_counters
    if c is not None:
        lines.append(
            f"frames rx {c.rx_frames}: foreign {c.foreign_frames}, bad {c.bad_frames}, "
            f"stale {c.stale_frames}, duplicate {c.duplicate_frames}, error {c.error_frames}; "
            f"send errors {c.send_errors}"
        )
        lines.append(
            f"others on the bus: another master's frames {c.master_frames}, conflicting "
            f"positions {c.conflicting_frames}; set-points unacknowledged {c.unacked_setpoints}"
        )
        if c.extra:  # the profile's own: a polled drive's lost and late replies, ...
            lines.append("drive counters: " + ", ".join(f"{k} {v}" for k, v in c.extra.items()))
    if report.energy_peak is not None:
        lines.append(
            f"energy balance: the arm gained at most {report.energy_peak:.3f} J beyond the "
            f"slack (safety.energy_margin_j = {cfg.safety.energy_margin_j:g} J)"
        )
    if s.fault:
        lines.append(f"FAULT latched ({s.fault_reason.name}) at cycle {s.fault_cycle}: {s.fault}")
    if report.interrupted:
        lines.append(
            f"interrupted by {report.interrupted} after {s.cycles} cycles: torque zeroed, "
            f"drives disabled{', log closed' if report.log_path is not None else ''}"
        )
    if report.log_path is not None:
        parts = report.telemetry.get("parts") or [report.log_path]
        more = f", split into {len(parts)} parts: up to {parts[-1]}" if len(parts) > 1 else ""
        lines.append(f"log {report.log_path}{more}")
    if report.telemetry.get("dropped"):
        lines.append(f"dropped records {report.telemetry['dropped']} (log has gaps)")
    if report.telemetry.get("can_dropped"):
        lines.append(
            f"dropped CAN frames {report.telemetry['can_dropped']} (/can has gaps; "
            "raise log.can_ring)"
        )
    if report.telemetry.get("telemetry_down"):
        lines.append(
            f"TELEMETRY DOWN: {report.telemetry['telemetry_down']}: nothing was published on "
            "Zenoh this run (see the warning)"
        )
    lines += [f"warning: {w}" for w in report.telemetry.get("warnings", ())]
    return lines


def exit_status(report: RunReport) -> int:
    """0, or 130 when a signal ended the run; a latched fault (exit 4) comes first, then a
    log left incomplete (exit 6: the telemetry process died or did not finish it)."""
    if report.faulted:
        raise FaultError(f"run ended in a latched fault: {report.stats.fault}")
    if report.log_path is not None and report.telemetry.get("complete") is False:
        raise LogError(
            f"{report.log_path}: the log is incomplete: the telemetry process did not finish "
            "it (`hil replay FILE --recover` writes a complete copy of what it holds)"
        )
    return 130 if report.interrupted else 0
