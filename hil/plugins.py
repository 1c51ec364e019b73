"""Extension points: drive profiles, controllers, robot models and simulators as plug-ins.

Each kind is an entry-point group, the way python-can finds its interfaces
(``can.interface``): a package adds a drive profile, a controller or a robot
model by naming one object in its ``pyproject.toml``, and ``hil`` finds it
without being edited. The built-ins register through the same groups:

=========================  =====================  ==========================================
group                      object                 what it brings
=========================  =====================  ==========================================
``hil.drive_profiles``     :class:`DriveProfile`  its ``[section]`` schema, a ``JointIO``
                                                  factory, its simulated twin's factory
``hil.controllers``        :class:`ControllerPlugin`  gains schema, controller, tuning check
``hil.robot_models``       :class:`RobotModelPlugin`  model class, its ``[robot.params]`` schema
``hil.simulators``         :class:`SimulatorPlugin`  plants, ``[sim]`` and ``[robot.plant]``
=========================  =====================  ==========================================

An unknown name is a :class:`ConfigError` that lists what is installed.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

from .errors import ConfigError, HilError

#: The plug-in API's version, ``(major, minor)`` (:mod:`hil.extend`, :mod:`firmware_sim.extend`).
API_VERSION = (1, 0)

if TYPE_CHECKING:
    import can

    from .budget import FrameSpec
    from .canids import CanId
    from .catalogue import FrameLayout
    from .config import RobotConfig
    from .controllers.base import Controller
    from .drives.base import JointIO
    from .model import RobotModel
    from .regulation import LinearForm
    from .runconfig import RunConfig
    from .tuning import TuningReport

T = TypeVar("T")


@dataclass(frozen=True)
class DriveContext:
    """What a profile's factories are given for one drive group of a run.

    ``joints`` are the rig's joint indices (0-based) this group serves, in the order of
    the section's ``node_ids``; ``tau_max`` and ``torque_bounds`` are those joints' values.
    """

    cfg: RunConfig
    section: Any
    joints: tuple[int, ...]
    tau_max: tuple[float, ...]
    torque_bounds: tuple[float, ...]


@dataclass(frozen=True)
class LoopTiming:
    """How a drive group's loop is timed, in whole control periods: from a sample to its
    torque acting on the arm (``actuation_delay``), and from the position's measurement to
    the cycle that uses it (``measurement_age``). ``hil check``, ``hil tune``, ``hil
    certify`` and the CAN-free simulations model exactly this (:mod:`hil.regulation`)."""

    actuation_delay: int
    measurement_age: int = 0
    why: str = ""  # the protocol's cycle in a few words, printed by ``hil check``


@dataclass(frozen=True)
class DriveProfile:
    """A drive protocol as the host speaks it, and the simulated firmware that answers it.

    ``config`` is the frozen dataclass of the run config's ``[section]`` table; it must
    have ``node_ids`` (one drive per joint of the group). ``sim_node`` builds the twin
    (``(ctx, bus, plant, lockstep, owner) -> node``); it may be given as ``"module:attr"``
    so that the host never imports the simulator until a simulated rig is asked for.
    """

    name: str
    section: str
    config: type
    make_io: Callable[[DriveContext, can.BusABC], JointIO]
    sim_node: Callable[..., Any] | str | None = None
    doc: str = ""
    #: The frames one cycle puts on the bus (for the bus budget of ``hil check``).
    frames: Callable[[DriveContext], Sequence[FrameSpec]] | None = None
    #: Cross-checks of the group's table against the run (e.g. its torque range covers
    #: ``tau_max``); raises :class:`ConfigError`. Run at load, so by ``hil check`` too.
    check: Callable[[DriveContext], None] | None = None
    #: The feedback beyond position the group's ``JointIO`` fills (of ``dq``,
    #: ``tau_meas``, ``temp_c``): recorded as optional ``/joint_state`` fields.
    measures: Callable[[DriveContext], Sequence[str]] | None = None
    #: The group's loop timing (:class:`LoopTiming`), fixed or from its context (a mode of
    #: the protocol); None: not declared, and one period of actuation delay is assumed.
    timing: LoopTiming | Callable[[DriveContext], LoopTiming] | None = None
    #: Each drive's own torque limit in force for the run, in its units (those of
    #: ``ctx.tau_max``: torque or current); None where the host does not set or know it
    #: (``hil certify`` reports its runs' margins to it). None: not declared.
    torque_limit: Callable[[DriveContext], Sequence[float | None]] | None = None
    #: Every CAN id the group's frames use, host's and drives' (:mod:`hil.canids`): two
    #: groups on one bus may not share one. None: not declared, not checked.
    can_ids: Callable[[DriveContext], Sequence[CanId]] | None = None
    #: The layouts of the frames the group and its host exchange, per configured node and
    #: in the config's scales (:mod:`hil.catalogue`): ``hil dbc --config`` writes them as
    #: one DBC. None: not declared, and ``hil dbc`` says so.
    layouts: Callable[[DriveContext], Sequence[FrameLayout]] | None = None

    def open_io(self, ctx: DriveContext, bus: can.BusABC) -> JointIO:
        """The group's ``JointIO`` from :attr:`make_io`, told what the run's loop tolerates."""
        io = self.make_io(ctx, bus)
        io.expect_lag(ctx.cfg.safety.stale_limit)
        return io

    def loop_timing(self, ctx: DriveContext) -> LoopTiming:
        t = self.timing
        if t is None:
            return LoopTiming(1, 0, f"profile {self.name!r} declares none: one period assumed")
        return t(ctx) if callable(t) else t

    def sim_factory(self) -> Callable[..., Any]:
        if self.sim_node is None:
            raise HilError(f"drive profile {self.name!r} has no simulated twin")
        if callable(self.sim_node):
            return self.sim_node
        module, _, attr = self.sim_node.partition(":")
        try:
            fn: Callable[..., Any] = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise HilError(
                f"drive profile {self.name!r}: its simulated twin {self.sim_node} is not "
                f"installed ({exc})"
            ) from None
        return fn


@dataclass(frozen=True)
class ControllerPlugin:
    """A controller: its ``[controller]`` schema (with ``kind``), its class, its check.

    ``check(robot, gains, period_s, q_d)`` refuses (:class:`TuningError`) gains that break
    a guarantee and reports bounds and warnings otherwise; ``hil check`` and every run call
    it. ``period_s`` (the discrete-time conditions) and ``q_d`` (target-dependent ones)
    may be None: a controller file checked on a robot alone.
    """

    name: str
    gains: type
    controller: Callable[[RobotModel, Any, float, Sequence[float]], Controller]
    check: Callable[[RobotConfig, Any, float | None, Sequence[float] | None], TuningReport]
    doc: str = ""
    #: The controller linearised at its equilibrium (``(model, gains, period_s, q_d) ->``
    #: :class:`hil.regulation.LinearForm`), for the sampled-data conditions that
    #: :func:`hil.tuning.check` adds; None: those are not checked, and check says so.
    linear: Callable[..., LinearForm] | None = None


@dataclass(frozen=True)
class RobotModelPlugin:
    """What a controller may know of a robot: ``G(q)``, ``ϒ(q)``; ``params`` its own table."""

    name: str
    model: Callable[[RobotConfig], RobotModel]
    params: type | None = None
    doc: str = ""
    #: Fills what the model can compute and the robot file left out (``theta``, ``T_i``,
    #: ranges, Property 1), with ``RobotConfig.notes`` saying how; raises ConfigError.
    complete: Callable[[RobotConfig, Any], RobotConfig] | None = None


class PlantLike(Protocol):
    """The part of a simulated plant the host-side experiment drives."""

    q: list[float]
    dq: list[float]
    tau: list[float]

    def reset(self, q0: Sequence[float], dq0: Sequence[float] | None = None) -> None: ...
    def apply(self, u: Sequence[float]) -> None: ...
    def advance(self, dt: float) -> None: ...
    def positions(self) -> list[float]: ...


class SimNodeLike(Protocol):
    """A simulated drive node serving a bus (``firmware_sim.node.SimNode``)."""

    plant: Any
    drives: Any

    def run(self) -> None: ...
    def stop(self) -> None: ...
    def attach_inline(self) -> None: ...


class SimulatorPlugin(Protocol):
    """The simulated rig: validates its own tables, builds plants and drive nodes."""

    def sim_config(self, robot: RobotConfig, table: dict[str, Any], source: str) -> Any: ...
    def plant_config(self, robot: RobotConfig, table: dict[str, Any], source: str) -> Any: ...
    def make_plant(self, robot: RobotConfig) -> PlantLike: ...
    def make_nodes(
        self, cfg: RunConfig, buses: Sequence[Any], lockstep: bool | None = None
    ) -> list[SimNodeLike]: ...


class Registry(Generic[T]):
    """One entry-point group, loaded once per process."""

    def __init__(self, group: str, what: str) -> None:
        self.group = group
        self.what = what
        self._loaded: dict[str, T] = {}

    def names(self) -> tuple[str, ...]:
        return tuple(sorted({ep.name for ep in entry_points(group=self.group)}))

    def get(self, name: str, where: str = "") -> T:
        hit = self._loaded.get(name)
        if hit is not None:
            return hit
        eps = [ep for ep in entry_points(group=self.group) if ep.name == name]
        if not eps:
            installed = ", ".join(repr(n) for n in self.names()) or "none"
            prefix = f"{where}: " if where else ""
            raise ConfigError(f"{prefix}unknown {self.what} {name!r} (installed: {installed})")
        try:
            obj: T = eps[0].load()
        except Exception as exc:  # a broken third-party package: name it, do not crash
            raise ConfigError(
                f"{self.what} {name!r} ({eps[0].value}) failed to load: {type(exc).__name__}: {exc}"
            ) from None
        self._loaded[name] = obj
        return obj


drive_profiles: Registry[DriveProfile] = Registry("hil.drive_profiles", "drive profile")
controllers: Registry[ControllerPlugin] = Registry("hil.controllers", "controller")
robot_models: Registry[RobotModelPlugin] = Registry("hil.robot_models", "robot model")
simulators: Registry[SimulatorPlugin] = Registry("hil.simulators", "simulator")


def load_simulator(name: str = "default") -> SimulatorPlugin:
    try:
        return simulators.get(name)
    except ConfigError:
        raise HilError(
            f"no simulator {name!r} is installed (install this project with its firmware_sim "
            "package: pip install -e .)"
        ) from None


def simulator_installed(name: str = "default") -> bool:
    return name in simulators.names()
