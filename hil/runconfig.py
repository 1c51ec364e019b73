"""A rig's run configuration: one TOML file for both halves (``hil run``, ``hil sim``).

It names the robot and controller files, and holds the bus, safety, telemetry
and log tables, one table per drive profile in use (``[protocol]`` for the
default one, ``[cia402]``, or a plug-in's) and the simulator's ``[sim]``.
Everything is validated on load, each table by whoever uses it (a profile's by
its plug-in, ``[sim]`` by the simulator), with cross-checks: ``τ_max,i ≤ T_i``,
one drive per joint, tuning.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .budget import check_budget
from .bus import BusConfig
from .canids import check_ids
from .config import (
    MAX_DURATION_S,
    RobotConfig,
    Vec,
    check_dimensions,
    convert_fields,
    load_section,
    read_toml,
    require,
)
from .errors import ConfigError
from .faults import FaultConfig
from .loaders import load_controller, load_robot
from .plugins import DriveContext, DriveProfile, drive_profiles, load_simulator, simulator_installed
from .realtime import RealtimeConfig
from .regulation import Timing
from .safety import SafetyConfig
from .telemetry.config import LogConfig, TelemetryConfig
from .transmission import Transmission, TransmissionConfig

if TYPE_CHECKING:
    from .controllers.base import Gains


@dataclass(frozen=True)
class DriveGroup:
    """Joints (1-based, in the order of the profile table's ``node_ids``) and their profile."""

    profile: str
    joints: tuple[int, ...]
    bus: str = ""  # a [buses.NAME] table; "" is [bus]

    def __post_init__(self) -> None:
        require(len(self.joints) > 0, "a drive group needs at least one joint")


@dataclass(frozen=True)
class RunSection:
    robot: str
    controller: str
    q_d_deg: Vec
    profile: str = "hil"  # a ``hil.drive_profiles`` plug-in, serving every joint
    # Or several profiles on one bus: [{ profile = "cia402", joints = [1] }, ...]
    drives: tuple[DriveGroup, ...] = ()
    period_s: float = 0.0025
    duration_s: float = 0.0  # 0: until stopped
    lockstep: bool = False
    inline_sim: bool = True  # in-process drives served in the loop's thread (hil_inproc)
    rx_deadline_fraction: float = 0.6
    lockstep_rx_timeout_s: float = 0.25
    startup_timeout_s: float = 2.0
    shutdown_timeout_s: float = 0.5
    spin_s: float = 0.0002
    exit_on_fault: bool = True
    dry_run: bool = False
    status_period_s: float = 0.2
    # The controller's auxiliary states at the start (empty: zero, as the paper starts
    # them); `hil certify` draws them, and its worst cases replay them.
    q_c0: Vec = ()
    phi_c0: Vec = ()

    def __post_init__(self) -> None:
        require(1e-4 <= self.period_s <= 0.1, "period_s must be in [0.0001, 0.1] s")
        require(
            0 <= self.duration_s <= MAX_DURATION_S,
            f"duration_s must be in [0, {MAX_DURATION_S:g}] s (0 = until stopped)",
        )
        require(
            0.05 <= self.rx_deadline_fraction <= 0.95,
            "rx_deadline_fraction must be in [0.05, 0.95]",
        )
        require(self.startup_timeout_s > 0, "startup_timeout_s must be positive")
        require(self.lockstep_rx_timeout_s > 0, "lockstep_rx_timeout_s must be positive")
        require(0 <= self.spin_s < self.period_s, "spin_s must be in [0, period_s)")


#: ``[run]`` keys that decide which files and tables are read: not overridable.
_SHAPE_KEYS = frozenset({"robot", "controller", "profile", "drives"})


@dataclass(frozen=True)
class RunConfig:
    path: Path
    run: RunSection
    robot: RobotConfig
    gains: Gains
    bus: BusConfig
    safety: SafetyConfig
    telemetry: TelemetryConfig
    log: LogConfig
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    files: tuple[Path, ...] = field(default=())
    faults: FaultConfig = field(default_factory=FaultConfig)
    #: The simulator's ``[sim]`` (validated by it; the raw table when none is installed).
    sim: Any = None
    #: The drive groups, every joint in exactly one (``run.drives`` or ``run.profile``).
    groups: tuple[DriveGroup, ...] = ()
    #: Each profile table in use, by its name (``protocol``, ``cia402``, ...).
    sections: dict[str, Any] = field(default_factory=dict)
    #: Further buses (``[buses.NAME]``) that drive groups name; ``[bus]`` is ``bus``.
    buses: dict[str, BusConfig] = field(default_factory=dict)
    transmission: TransmissionConfig = field(default_factory=TransmissionConfig)

    def __getattr__(self, name: str) -> Any:
        """A profile's table as an attribute, e.g. ``cfg.protocol`` (only when in use)."""
        sections = self.__dict__.get("sections", {})
        if name in sections:
            return sections[name]
        raise AttributeError(f"run config has no table {name!r} in use")

    @property
    def q_d(self) -> tuple[float, ...]:
        return tuple(math.radians(v) for v in self.run.q_d_deg)

    @property
    def q0(self) -> tuple[float, ...]:
        """The simulated arm's start pose [rad] (``sim.q0_deg``; zeros when not given)."""
        q0 = tuple(getattr(self.sim, "q0_deg", ()) or ())
        return tuple(math.radians(v) for v in q0) or (0.0,) * self.robot.n

    def bus_of(self, group: DriveGroup) -> BusConfig:
        return self.buses[group.bus] if group.bus else self.bus

    def profile(self, group: DriveGroup) -> DriveProfile:
        return drive_profiles.get(group.profile)

    def transmissions(self) -> Transmission:
        return Transmission(self.transmission, self.robot.n)

    def contexts(self) -> list[tuple[DriveProfile, DriveContext]]:
        """Each drive group with what its profile's factories need (limits in motor units)."""
        out = []
        tr = self.transmissions()
        for g in self.groups:
            prof = self.profile(g)
            idx = tuple(j - 1 for j in g.joints)
            out.append(
                (
                    prof,
                    DriveContext(
                        self,
                        self.sections[prof.section],
                        idx,
                        tuple(tr.motor_limit(i, self.safety.tau_max[i]) for i in idx),
                        tuple(tr.motor_limit(i, self.robot.torque_bounds[i]) for i in idx),
                    ),
                )
            )
        return out

    def loop_timing(self) -> Timing:
        """Per joint, its drive group's loop timing (``DriveProfile.timing``): what ``hil
        check``, ``hil tune`` and ``hil certify`` model, never less than the rig has."""
        n = self.robot.n
        delay, age, why = [0] * n, [0] * n, []
        for prof, ctx in self.contexts():
            t = prof.loop_timing(ctx)
            for j in ctx.joints:
                delay[j], age[j] = t.actuation_delay, t.measurement_age
            why.append(f"{prof.name}: {t.why}" if t.why else prof.name)
        return Timing(tuple(delay), tuple(age), "; ".join(dict.fromkeys(why)))

    def drive_torque_limits(self) -> tuple[float | None, ...]:
        """Per joint, its drive's own torque limit at the joint (``DriveProfile.
        torque_limit`` through the transmission); None where the profile does not say."""
        out: list[float | None] = [None] * self.robot.n
        tr = self.transmissions()
        for prof, ctx in self.contexts():
            if prof.torque_limit is None:
                continue
            for j, lim in zip(ctx.joints, prof.torque_limit(ctx)):
                out[j] = None if lim is None else abs(tr.joint_torque(j, lim))
        return tuple(out)

    def with_overrides(self, **tables: Any) -> RunConfig:
        """A copy with some tables' fields replaced, e.g. ``run={"lockstep": True}``, each
        value checked and converted as in a TOML file (tuples for lists, enums by value), the
        whole then checked across tables as on load (:func:`validate`)."""
        try:
            fixed = sorted(set(tables.get("run", ())) & _SHAPE_KEYS)
            if fixed:
                raise ConfigError(
                    f"run.{fixed[0]}: the robot, controller and drives are read on load; "
                    "load a config that names them instead"
                )
            changes: dict[str, Any] = {}
            sections = dict(self.sections)
            for name, fields in tables.items():
                table = sections[name] if name in sections else getattr(self, name)
                try:
                    new = dataclasses.replace(table, **convert_fields(type(table), fields, name))
                except ConfigError as exc:  # the table's own checks: say which table
                    text = str(exc) if str(exc).startswith(name) else f"{name}: {exc}"
                    raise ConfigError(text) from None
                if name in sections:
                    sections[name] = new
                else:
                    changes[name] = new
            cfg = dataclasses.replace(self, sections=sections, **changes)
            validate(cfg)
        except ConfigError as exc:
            detail = str(exc).removeprefix(f"{self.path}: ")
            raise ConfigError(f"{self.path}: cannot override {detail}") from None
        return cfg

    def resolved(self) -> dict[str, Any]:
        """The whole config as JSON-able data (recorded in every log)."""
        fixed = ("run", "robot", "gains", "bus", "safety", "sim", "telemetry", "log")
        return (
            {name: _jsonable(getattr(self, name)) for name in fixed}
            | {name: _jsonable(v) for name, v in self.sections.items()}
            | {
                "buses": _jsonable(self.buses),
                "transmission": _jsonable(self.transmission),
                "faults": _jsonable(self.faults),
                "realtime": _jsonable(self.realtime),
                "q_d": list(self.q_d),
                "period_s": self.run.period_s,
                "controller": _jsonable(self.gains),
            }
        )


def _jsonable(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {
            f.name: _jsonable(getattr(v, f.name))
            for f in dataclasses.fields(v)
            if not f.metadata.get("derived")  # computed on load, not a config key
        }
    if isinstance(v, enum.Enum):
        return v.value
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, Path):
        return str(v)
    return v


_SECTIONS: dict[str, type] = {
    "bus": BusConfig,
    "buses": dict[str, BusConfig],
    "safety": SafetyConfig,
    "telemetry": TelemetryConfig,
    "log": LogConfig,
    "faults": FaultConfig,
    "realtime": RealtimeConfig,
    "transmission": TransmissionConfig,
}


def _load_table(cls: Any, table: Any, path: Path, name: str) -> Any:
    if name == "buses":  # named bus tables: [buses.arm], [buses.wrist], ...
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: buses: expected tables [buses.NAME]")
        return {k: load_section(BusConfig, v, path, f"buses.{k}") for k, v in table.items()}
    return load_section(cls, table, path, name)


def _groups(run: RunSection, n: int, path: Path) -> tuple[DriveGroup, ...]:
    if not run.drives:
        return (DriveGroup(run.profile, tuple(range(1, n + 1))),)
    seen: dict[int, str] = {}
    for g in run.drives:
        for j in g.joints:
            if not 1 <= j <= n:
                raise ConfigError(f"{path}: run.drives: joint {j} does not exist (1..{n})")
            if j in seen:
                raise ConfigError(
                    f"{path}: run.drives: joint {j} is in two groups ({seen[j]}, {g.profile})"
                )
            seen[j] = g.profile
    missing = [j for j in range(1, n + 1) if j not in seen]
    if missing:
        raise ConfigError(f"{path}: run.drives: joint {missing[0]} has no drive")
    profiles = [g.profile for g in run.drives]
    dup = next((p for p in profiles if profiles.count(p) > 1), None)
    if dup is not None:
        raise ConfigError(f"{path}: run.drives: profile {dup!r} in two groups (give it one)")
    return run.drives


def validate(cfg: RunConfig) -> None:
    """The checks across tables (sizes, limits against the robot's bounds, the drives'
    torque fields, the bus budget): on load, and again on every :meth:`RunConfig.with_overrides`,
    so a limit given in Python is held to what the same key in the file would be."""
    path, run, robot, safety = cfg.path, cfg.run, cfg.robot, cfg.safety
    n = robot.n
    if len(run.q_d_deg) != n:
        raise ConfigError(f"{path}: run.q_d_deg must have {n} entries")
    for name, vec, size in (("q_c0", run.q_c0, n), ("phi_c0", run.phi_c0, robot.p)):
        if vec and len(vec) != size:
            raise ConfigError(f"{path}: run.{name} must have {size} entries (or none: zero)")
    for g in cfg.groups:
        section = drive_profiles.get(g.profile).section
        ids = list(getattr(cfg.sections[section], "node_ids", ()))
        if len(ids) != len(g.joints):
            raise ConfigError(
                f"{path}: {section}.node_ids must name one drive per joint of profile "
                f"{g.profile!r} ({len(g.joints)}), got {ids}"
            )
    bad = cfg.transmission.check(n)
    if bad:
        raise ConfigError(f"{path}: {bad}")
    for g in cfg.groups:
        if g.bus and g.bus not in cfg.buses:
            known = ", ".join(cfg.buses) or "none"
            raise ConfigError(f"{path}: run.drives: no table [buses.{g.bus}] (have: {known})")
    channels: dict[tuple[str, str], str] = {}
    for g in cfg.groups:
        b, name = cfg.bus_of(g), f"[buses.{g.bus}]" if g.bus else "[bus]"
        other = channels.setdefault((b.interface, str(b.channel)), name)
        if other != name:  # two tables, one bus: each would take the other's frames as a peer's
            raise ConfigError(
                f"{path}: {name} and {other} are both {b.interface} channel {b.channel!r}: "
                "one bus, one table (put the groups on one bus table, or give each its channel)"
            )
    nodes: dict[tuple[str, int], str] = {}
    for g in cfg.groups:
        name = drive_profiles.get(g.profile).section
        for node in cfg.sections[name].node_ids:
            key = (g.bus, node)
            if key in nodes:
                raise ConfigError(
                    f"{path}: node {node} is in both {nodes[key]}.node_ids and "
                    f"{name}.node_ids: one bus, one node per id"
                )
            nodes[key] = name
    if len(safety.tau_max) != n:
        raise ConfigError(f"{path}: safety.tau_max must have {n} entries")
    for i, (tm, T) in enumerate(zip(safety.tau_max, robot.torque_bounds)):
        if tm > T:
            raise ConfigError(
                f"{path}: safety.tau_max[{i}] = {tm:g} N m exceeds the actuator bound T = {T:g} N m"
            )
    try:
        safety.check_period(run.period_s)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    for i, (qd, (lo, hi)) in enumerate(zip(run.q_d_deg, safety.soft_limits_deg)):
        if not lo <= qd <= hi:
            raise ConfigError(
                f"{path}: run.q_d_deg[{i}] = {qd:g} deg is outside the soft limits [{lo:g}, {hi:g}]"
            )
    # The regressor bounds the certificate rests on hold over the reachable ranges only: the
    # soft limits (and so the target) must lie in them, so that the controller is never
    # stepped at a position beyond them (the trip comes first). Soft limits wider than the
    # ranges once let an arm started fast run out of them, |u| past the bound and past T.
    for i, ((lo, hi), (s_lo, s_hi)) in enumerate(
        zip(robot.joint_ranges_deg or (), safety.soft_limits_deg)
    ):
        if s_lo < lo or s_hi > hi:
            raise ConfigError(
                f"{path}: safety.soft_limits_deg[{i}] = [{s_lo:g}, {s_hi:g}] deg reaches beyond "
                f"joint {i + 1}'s reachable range [{lo:g}, {hi:g}] deg (robot.joint_ranges_deg "
                "or the URDF's limits), over which the torque bound is certified: narrow the "
                "soft limits, or widen the range if the arm can go there"
            )
    for prof, ctx in cfg.contexts():
        if prof.check is not None:
            prof.check(ctx)
    check_ids(
        str(path),
        (
            (f"[buses.{g.bus}]" if g.bus else "[bus]", prof.name, prof.can_ids(ctx))
            for g, (prof, ctx) in zip(cfg.groups, cfg.contexts())
            if prof.can_ids is not None
        ),
    )
    check_budget(cfg)


def load_run_config(
    path: Path, gains_for: Callable[[RobotConfig], Gains] | None = None
) -> RunConfig:
    """The run config at ``path``, validated whole. ``gains_for`` gives the controller's
    gains for the robot instead of reading ``run.controller`` (``hil tune``, which writes
    that file, reads everything else of the rig from here)."""
    data = read_toml(path)
    installed = {drive_profiles.get(name).section: name for name in drive_profiles.names()}
    run_table = data.get("run")
    if isinstance(run_table, dict):  # a profile that is not installed: say so, not "unknown key"
        named = [run_table.get("profile", "hil")]
        named += [g.get("profile") for g in run_table.get("drives", ()) if isinstance(g, dict)]
        for name in named:
            if isinstance(name, str):
                drive_profiles.get(name, f"{path}: run.profile")
    # [certify]: the ranges of a `hil certify` campaign on this rig (hil.certify reads it)
    allowed = {"run", "sim", "certify", *_SECTIONS, *installed}
    extra = sorted(set(data) - allowed)
    if extra:
        raise ConfigError(
            f"{path}: unknown top-level key {extra[0]!r} (allowed: {', '.join(sorted(allowed))})"
        )
    if "run" not in data:
        raise ConfigError(f"{path}: missing table [run]")
    if "safety" not in data:
        raise ConfigError(f"{path}: missing table [safety] (tau_max and soft limits are required)")
    run = load_section(RunSection, data["run"], path, "run")
    tables: dict[str, Any] = {
        name: _load_table(cls, data.get(name, {}), path, name) for name, cls in _SECTIONS.items()
    }
    base = path.parent
    tables["telemetry"] = tables["telemetry"].resolve(base, path)
    robot_path = (base / run.robot) if not Path(run.robot).is_absolute() else Path(run.robot)
    ctrl_path = (
        (base / run.controller) if not Path(run.controller).is_absolute() else Path(run.controller)
    )
    robot = load_robot(robot_path)
    gains = load_controller(ctrl_path) if gains_for is None else gains_for(robot)
    check_dimensions(robot, gains, ctrl_path)
    n = robot.n
    groups = _groups(run, n, path)
    used = {drive_profiles.get(g.profile, f"{path}: run.profile").section: g for g in groups}
    sections: dict[str, Any] = {}
    for section, name in installed.items():
        if section not in data and section not in used:
            continue
        prof = drive_profiles.get(name)
        sec: Any = load_section(prof.config, data.get(section, {}), path, section)
        if section in used:  # a table for a profile not in use: checked, not kept
            sections[section] = sec
    sim: Any = data.get("sim")
    if simulator_installed():
        sim = load_simulator().sim_config(robot, sim or {}, str(path))
    cfg = RunConfig(
        path=path,
        run=run,
        robot=robot,
        gains=gains,
        files=(path, robot_path, ctrl_path),
        sim=sim,
        groups=groups,
        sections=sections,
        **tables,
    )
    validate(cfg)
    return cfg


def dumps(cfg: RunConfig) -> str:
    return json.dumps(cfg.resolved(), indent=2)
