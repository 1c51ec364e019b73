"""The run's fault hooks: the buses wrapped, the drives' and the loop's faults installed, the
second node put on the bus; and what cannot be injected, refused before anything starts."""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import threading
import time
import typing
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import can

from ..bus import open_bus
from ..canids import RoleMap
from ..errors import ConfigError
from ..protocols.default import Codec
from ..rogue import Attack, RogueNode, attacks_of
from ..sample_faults import SampleFaults
from .faulty_bus import FaultyBus
from .table import FaultConfig

if TYPE_CHECKING:
    from ..controllers.base import Controller
    from ..drives.base import JointIO
    from ..loop import ControlLoop
    from ..runconfig import RunConfig


# ---------------------------------------------------------------------- the run's hooks


class _Proxy:
    """Everything but the wrapped methods reaches the wrapped object (same lists, no copies)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self._inner = inner
        self._inj = injector

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


class FaultyIO(_Proxy):
    """A ``JointIO`` whose ``begin_cycle`` first fires the cycle-triggered loop faults."""

    def begin_cycle(self, cycle: int) -> None:
        inj, f = self._inj, self._inj.cfg
        inj.slot = cycle
        if f.telemetry_stall_at_cycle != -1 and cycle >= f.telemetry_stall_at_cycle:
            inj._stall_telemetry(cycle)
        if f.log_full_at_cycle != -1 and cycle >= f.log_full_at_cycle:
            inj._fill_disk(cycle)
        self._inner.begin_cycle(cycle)


class FaultyController(_Proxy):
    """A ``Controller`` whose step stalls or is poisoned at the configured cycle, or is
    skipped on a missed sample (its last ``u`` held, its states where they are)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        super().__init__(inner, injector)
        self._u: list[float] = [0.0] * inner.n

    def step(self, q: Sequence[float]) -> list[float]:
        inj, f = self._inj, self._inj.cfg
        slot = inj.slot
        if inj.samples.missed(slot):
            return self._u
        if (
            f.loop_stall_at_cycle != -1
            and slot >= f.loop_stall_at_cycle
            and inj._once("loop_stall", slot, f"loop stalls {f.loop_stall_s:g} s in a cycle")
        ):
            time.sleep(f.loop_stall_s)
        u: list[float] = self._inner.step(q)
        if (
            f.poison_at_cycle != -1
            and slot >= f.poison_at_cycle
            and inj._once("poison", slot, f"controller {f.poison}[0] set to {f.poison_value}")
        ):
            getattr(self._inner, f.poison)[0] = float(f.poison_value)
        self._u = u
        return u


class FaultInjector:
    """The faults of one run: built by :func:`hil.rig.run` from ``cfg.faults``.

    ``wrap`` puts a :class:`FaultyBus` around the host's and/or the drives' bus,
    ``on_sim`` installs the drives' faults, ``attackers`` puts a second node on the bus
    (:class:`hil.rogue.RogueNode`), ``on_loop`` installs the loop's and links every
    injection's announcement to the loop's event stream. Inactive, they do nothing.
    Refuses (ConfigError, before anything starts) what cannot be injected here.
    """

    def __init__(self, cfg: RunConfig, with_sim: bool) -> None:
        f = cfg.faults
        self.cfg = f
        self.period_s = cfg.run.period_s
        self.buses: list[FaultyBus] = []
        self.sim: Any = None
        self.rogue: RogueNode | None = None
        self._attacks: list[Attack] = []
        self._event: Callable[..., None] | None = None
        self._pending: list[tuple[int, str, str]] = []
        single_hil = len(cfg.groups) == 1 and cfg.groups[0].profile == "hil"
        self._codec = Codec(cfg.protocol) if f.active and single_hil else None
        self._roles = _roles(cfg) if f.active and not single_hil else None
        #: Frame faults on a profile without SYNC follow the loop's cycle (FaultyIO).
        self._loop_cycle = f.frame_faults and not single_hil
        self._fired: set[str] = set()
        self._telemetry: Any = None
        self.slot = 0  # the cycle the loop is in (FaultyIO sets it, FaultyController reads it)
        self.samples = SampleFaults(f.seed, f.sample_stream, f.sample_jitter_s, f.missed_sample_p)
        if not f.active:
            return
        where = f"{cfg.path}: faults"
        if not with_sim:
            raise ConfigError(
                f"{where}: fault injection is for the simulated rig only (hil demo); "
                "remove [faults] to run against drives"
            )
        if len(cfg.groups) != 1:
            raise ConfigError(f"{where}: fault injection needs one drive group (run.profile)")
        if not single_hil:
            _refuse_beyond_frames(f, where, cfg.groups[0].profile, self._roles)
        if f.drive_joint > cfg.robot.n:
            raise ConfigError(f"{where}.drive_joint: the rig has {cfg.robot.n} joints")
        host = f.frame_faults and f.side in ("host", "both")
        if cfg.run.inline_sim and host and (f.delay_s or f.babble_at_cycle != -1):
            raise ConfigError(
                f"{where}: delay_s and babble on the host side send from a thread of their "
                "own; drives served inline need run.inline_sim = false"
            )
        if host and f.duplicate_rate and cfg.run.lockstep and not single_hil:
            raise ConfigError(
                f"{where}.duplicate_rate: in lockstep the {cfg.groups[0].profile} twin counts "
                "time in the host's frames (a SYNC or a command starts a period), so a copy of "
                "one would advance the simulated arm a period; copy the host's frames in real "
                'time (run.lockstep = false), or the drives\' (side = "sim")'
            )
        if f.sample_jitter_s and not (cfg.run.lockstep and f.sample_jitter_s < cfg.run.period_s):
            raise ConfigError(
                f"{where}.sample_jitter_s: late samples are simulated in lockstep only "
                f"(run.lockstep = true), and below the period {cfg.run.period_s:g} s"
            )
        if f.log_full_at_cycle != -1 and not cfg.log.enabled:
            raise ConfigError(f"{where}.log_full_at_cycle needs a log (log.enabled = true)")
        n = cfg.robot.n
        if f.foreign_torque_nm and len(f.foreign_torque_nm) != n:
            raise ConfigError(f"{where}.foreign_torque_nm needs {n} entries, one per joint")
        if single_hil:
            self._attacks = attacks_of(f, cfg.protocol.node_ids, cfg.robot.torque_bounds)

    # ------------------------------------------------------------------ events
    def _announce(self, cycle: int, code: str, text: str) -> None:
        if self._event is None:
            self._pending.append((cycle, code, text))
        else:
            self._event(max(cycle, 0) * self.period_s, "warning", code, text)

    def _once(self, code: str, cycle: int, text: str) -> bool:
        if code in self._fired:
            return False
        self._fired.add(code)
        self._announce(cycle, f"inject_{code}", text)
        return True

    # ------------------------------------------------------------------ hooks
    def wrap(self, side: Literal["host", "sim"], bus: can.BusABC) -> can.BusABC:
        f = self.cfg
        if not f.frame_faults or f.side not in (side, "both"):
            return bus
        cycle_of = (lambda: self.slot) if self._loop_cycle else None
        fb = FaultyBus(
            bus, f, self._codec, self.period_s, side, self._announce, cycle_of, self._roles
        )
        self.buses.append(fb)
        return fb

    def attackers(self, bus_cfg: Any) -> list[Any]:
        """A second node on the rig's bus for the bus attacks (its handle, to shut down)."""
        if not self.cfg.rogue_faults:
            return []
        assert self._codec is not None
        self.rogue = RogueNode(
            open_bus(bus_cfg), self._codec, self.period_s, self._attacks, self._announce
        )
        self.rogue.start()
        return [self.rogue]

    def on_sim(self, node: Any) -> None:
        if not self.cfg.sim_faults:
            return
        if self.cfg.sample_jitter_s > 0:
            if not hasattr(node, "late"):
                raise ConfigError(
                    f"faults.sample_jitter_s: the simulated drives ({type(node).__name__}) "
                    "take no late samples"
                )
            node.late = self.samples.late
        if not self.cfg.drive_faults:
            return
        install = getattr(node, "install_faults", None)  # the simulator plugs its faults in
        if install is None:
            raise ConfigError(f"faults: the simulated drives ({type(node).__name__}) inject none")
        self.sim = install(self.cfg, self._announce)

    def on_loop(self, loop: ControlLoop, telemetry: Any = None) -> None:
        """Link every injection's announcement to the loop's events; telemetry to stall."""
        if not self.cfg.active:
            return
        self._event = loop.event
        pending, self._pending = self._pending, []
        for ev in pending:
            self._announce(*ev)
        self._telemetry = telemetry

    def wrap_io(self, io: JointIO) -> JointIO:
        """The loop's faults that start with a cycle (a stalled telemetry, a full disk);
        the cycle that frame faults without SYNC follow."""
        if not (self.cfg.loop_faults or self._loop_cycle):
            return io
        return typing.cast("JointIO", FaultyIO(io, self))

    def wrap_controller(self, ctrl: Controller) -> Controller:
        """The loop's faults inside a step (a stall, a poisoned controller state)."""
        if not self.cfg.loop_faults:
            return ctrl
        return typing.cast("Controller", FaultyController(ctrl, self))

    def _stall_telemetry(self, cycle: int) -> None:
        tel = self._telemetry
        if "telemetry_stall" in self._fired:
            return
        pid = None if tel is None else tel.pid
        if pid is None or not tel.alive():
            self._once("telemetry_stall", cycle, "no telemetry process to stall; not injected")
            return
        s = self.cfg.telemetry_stall_s
        self._once("telemetry_stall", cycle, f"telemetry process stopped (SIGSTOP) for {s:g} s")
        os.kill(pid, signal.SIGSTOP)
        timer = threading.Timer(s, _resume, args=(pid,))
        timer.daemon = True
        timer.start()

    def _fill_disk(self, cycle: int) -> None:
        tel = self._telemetry
        if "log_full" in self._fired:
            return
        pid = None if tel is None else tel.pid
        path = None if tel is None else tel.path
        if pid is None or path is None or not tel.alive():
            self._once("log_full", cycle, "no log being written; not injected")
            return
        try:
            size = os.path.getsize(path)
            _, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (size, hard))
        except (OSError, ValueError) as exc:
            self._once("log_full", cycle, f"cannot limit the log's size here: {exc}")
            return
        self._once(
            "log_full", cycle, f"log disk full: the recorder may not grow {path} past {size} B"
        )

    def summary(self) -> list[str]:
        return [f"{b.side} bus: {b.counters.summary()}" for b in self.buses]


def _roles(cfg: RunConfig) -> RoleMap | None:
    """The roles of the drive group's declared CAN ids; None where it declares none."""
    contexts = cfg.contexts()
    if len(contexts) != 1 or contexts[0][0].can_ids is None:
        return None
    prof, ctx = contexts[0]
    assert prof.can_ids is not None
    roles = RoleMap(prof.can_ids(ctx))
    return roles if roles.roles else None


def _refuse_beyond_frames(f: FaultConfig, where: str, profile: str, roles: RoleMap | None) -> None:
    """On a profile other than the default protocol's, the frame faults act on the roles
    its declared ids carry (every frame where it declares none: ``frames = ["all"]``), by
    the loop's cycle; the rest need the default protocol."""
    need = "needs the default protocol's frames (run.profile = 'hil')"
    if f.rogue_faults:
        raise ConfigError(f"{where}: the second node on the bus (impersonate, foreign_*, rtr, "
                          f"conflict) {need}")  # fmt: skip
    named = set(f.frames) - {"all", "foreign"}
    if f.frame_faults and roles is None and tuple(f.frames) != ("all",):
        raise ConfigError(
            f"{where}.frames: the {profile} profile declares no frame roles (DriveProfile."
            "can_ids): frames = ['all'] (the frame faults then act on every frame of that side)"
        )
    if f.frame_faults and roles is not None and named and not named & roles.roles:
        raise ConfigError(
            f"{where}.frames: the {profile} profile has no {', '.join(sorted(named))} frames "
            f"(its frames: {', '.join(sorted(roles.roles))}, or 'all')"
        )
    if f.corrupt_rate and f.corrupt != "length":
        raise ConfigError(f"{where}.corrupt = {f.corrupt!r} acts on STATE frames: it {need}")


def _resume(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)
