"""Configuration: frozen dataclasses loaded from TOML and validated on load.

Every file is read by one generic loader driven by the dataclasses' type hints,
so unknown keys, missing keys and wrong types are reported the same way
everywhere: one :class:`ConfigError` naming the file and the dotted key.
Files reference each other by paths relative to the referring file. This is the
bottom layer: it imports nothing of the package but its errors; reading a whole robot,
controller or experiment file, whose parts the plug-ins validate, is :mod:`hil.loaders`.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import sys
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_args, get_origin, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

from .errors import ConfigError

if TYPE_CHECKING:
    from .controllers.base import Gains

T = TypeVar("T")
Vec = tuple[float, ...]
Mat = tuple[tuple[float, ...], ...]

_UNION_TYPES: tuple[Any, ...] = (typing.Union, types.UnionType)


#: A config is a few kB: what is larger (or endless, as /dev/zero) is no config.
MAX_CONFIG_BYTES = 1 << 20


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)
        if len(data) > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: more than {MAX_CONFIG_BYTES >> 20} MB: not a config file")
        return tomllib.loads(data.decode())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except PermissionError:
        raise ConfigError(f"{path}: permission denied reading the config file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(f"{path}: malformed TOML: arrays or tables nested too deep") from None


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is tuple:
        args = get_args(tp)
        return f"list of {_type_name(args[0])}"
    if origin in _UNION_TYPES:
        return " or ".join(_type_name(a) for a in get_args(tp) if a is not type(None))
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Check ``value`` against ``tp`` and convert it (lists become tuples)."""
    origin = get_origin(tp)
    if origin in _UNION_TYPES:
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        alternatives = [a for a in args if a is not type(None)]
        if len(alternatives) == 1:  # Optional[X]: X's own error names the problem
            return _convert(alternatives[0], value, where)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, where)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):  # a tuple: an override given in Python
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        _, vt = get_args(tp)
        return {str(k): _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        if isinstance(value, typing.cast(type, tp)):  # built and validated already
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return _build(typing.cast(type, tp), value, where)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}") from None
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise TypeError(f"unsupported config type {tp!r} at {where}")  # a bug in this package


def _build(cls: type[T], table: Mapping[str, Any], where: str) -> T:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    derived = {name for name, f in fields.items() if f.metadata.get("derived")}
    # derived fields are computed on load: a recorded copy (a log's config) is ignored
    table = {k: v for k, v in table.items() if k not in derived}
    fields = {name: f for name, f in fields.items() if name not in derived}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(fields))})"
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{where}.{name}" if where else name
        if name in table:
            kwargs[name] = _convert(hints[name], table[name], key)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{key}: missing required key")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}" if where else str(exc)) from None


def convert_fields(cls: type, fields: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Fields given in Python (:meth:`~hil.runconfig.RunConfig.with_overrides`), checked and
    converted as the same keys of a TOML table would be: ``"damping"`` becomes the enum the
    code compares against, a typo is refused instead of ignored."""
    hints = get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls) if f.init}
    out: dict[str, Any] = {}
    for name, value in fields.items():
        if name not in known:
            raise ConfigError(
                f"{where}: unknown key {name!r} (allowed: {', '.join(sorted(known))})"
            )
        out[name] = _convert(hints[name], value, f"{where}.{name}")
    return out


def load_section(cls: type[T], table: Mapping[str, Any], source: Path | str, key: str = "") -> T:
    """Build ``cls`` from a TOML table; errors name ``source`` and the key path."""
    try:
        return _build(cls, table, key)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def load_file(cls: type[T], path: Path, key: str, allow: frozenset[str] = frozenset()) -> T:
    """Load the ``[key]`` table of ``path`` as ``cls``; other top-level tables but ``allow``
    (read by their own loaders) are refused."""
    data = read_toml(path)
    extra = sorted(set(data) - {key} - allow)
    if extra:
        raise ConfigError(f"{path}: unknown top-level key {extra[0]!r} (expected only [{key}])")
    if key not in data:
        raise ConfigError(f"{path}: missing table [{key}]")
    return load_section(cls, data[key], path, key)


def require(cond: bool, msg: str) -> None:
    """Validation helper for ``__post_init__``: raise :class:`ConfigError` when false."""
    if not cond:
        raise ConfigError(msg)


def same_length(n: int, **vectors: tuple[Any, ...]) -> None:
    for name, vec in vectors.items():
        require(len(vec) == n, f"{name} must have {n} entries (one per joint), got {len(vec)}")


def all_positive(**vectors: tuple[float, ...]) -> None:
    for name, vec in vectors.items():
        require(all(v > 0 for v in vec), f"{name} must be all positive, got {list(vec)}")


# --------------------------------------------------------------------------- robot


@dataclass(frozen=True)
class Property1:
    """Bounds of the inertia, Coriolis and friction terms (paper Property 1)."""

    mu_m: float
    mu_M: float
    k_c: float
    f_m: float
    f_M: float

    def __post_init__(self) -> None:
        require(0 < self.mu_m <= self.mu_M, "need 0 < mu_m <= mu_M")
        require(self.k_c >= 0, "need k_c >= 0")
        require(0 < self.f_m <= self.f_M, "need 0 < f_m <= f_M")


@dataclass(frozen=True)
class RobotConfig:
    """What the controller may know of the robot; the simulator's plant rides along.

    ``theta`` is the nominal parameter vector (SK97's guess is built from it); the
    adaptive laws need only a known bound of it (paper Remark 1), stated as
    ``theta_max`` or as a relative box ``theta_uncertainty`` around ``|theta|``: one of
    the two is required. ``regressor_bounds`` (``B_Gij ≥ sup |G_ij(q)|``) default to
    the bounds computed over ``joint_ranges_deg`` (:mod:`hil.bounds`); stated ones are
    checked against them. ``joint_ranges_deg`` are the mechanically reachable ranges
    (default: every angle, all joints revolute), not the software soft limits.
    """

    model: str  # a ``hil.robot_models`` plug-in
    joints: tuple[str, ...]
    torque_bounds: Vec = ()  # required unless the model plug-in fills it (``complete``)
    q_star_deg: Vec = ()  # empty: every joint at 0
    theta: Vec = ()  # required unless the model plug-in fills it
    property1: Property1 | None = None  # required unless the model plug-in computes it
    regressor_bounds: Mat | None = None
    theta_max: Vec | None = None
    theta_uncertainty: float | None = None
    joint_ranges_deg: Mat | None = None
    params: Any = None  # the model plug-in's own ``[robot.params]``, validated by it
    plant: Any = None  # the simulator's ``[robot.plant]``, validated by it (None: no plant)
    #: How the model plug-in obtained what it filled in (printed by ``hil check``); not a
    #: config key: computed on load, a recorded copy is ignored.
    notes: tuple[str, ...] = field(default=(), metadata={"derived": True})

    def __post_init__(self) -> None:
        n = len(self.joints)
        for i, name in enumerate(self.joints):
            require(bool(name.strip()), f"joints[{i}] is empty: name each joint")
            require(
                name not in self.joints[:i],
                f"joints: {name!r} is named twice (each joint once, in chain order)",
            )
        if self.torque_bounds:
            same_length(n, torque_bounds=self.torque_bounds)
            all_positive(torque_bounds=self.torque_bounds)
        if self.q_star_deg:
            same_length(n, q_star_deg=self.q_star_deg)
        if self.joint_ranges_deg is not None:
            require(len(self.joint_ranges_deg) == n, f"joint_ranges_deg must have {n} rows")
            for i, r in enumerate(self.joint_ranges_deg):
                require(
                    len(r) == 2 and r[0] < r[1],
                    f"joint_ranges_deg[{i}] must be [low, high] with low < high, got {list(r)}",
                )
        p = len(self.theta)
        if not p:  # theta is the model plug-in's to fill (``complete``): checked then
            return
        if self.regressor_bounds is not None:
            rb = self.regressor_bounds
            require(len(rb) == n, f"regressor_bounds must have {n} rows")
            require(
                all(len(r) == p for r in rb),
                f"regressor_bounds rows must have {p} entries (one per parameter)",
            )
            for i, row in enumerate(rb):
                for j, v in enumerate(row):
                    require(v >= 0, f"regressor_bounds[{i}][{j}] must be >= 0, got {v:g}")
        require(
            (self.theta_max is None) != (self.theta_uncertainty is None),
            "a known bound of theta is required for (3a): give either theta_max (N m, "
            "|theta_j| <= theta_max_j) or theta_uncertainty (relative, |theta_j| <= "
            "(1 + u)|theta_j nominal|), not both",
        )
        if self.theta_max is not None:
            require(len(self.theta_max) == p, f"theta_max must have {p} entries")
            for j, (tm, th) in enumerate(zip(self.theta_max, self.theta)):
                require(
                    tm >= abs(th),
                    f"theta_max[{j}] = {tm:g} is below |theta[{j}]| = {abs(th):g}: "
                    "the nominal value must lie inside the known bound",
                )
        if self.theta_uncertainty is not None:
            require(self.theta_uncertainty >= 0, "theta_uncertainty must be >= 0")

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def p(self) -> int:
        return len(self.theta)

    @property
    def theta_bound(self) -> Vec:
        """The known bound ``θ_M`` of ``|θ|`` that (3a) is checked against."""
        if self.theta_max is not None:
            return self.theta_max
        u = self.theta_uncertainty or 0.0
        return tuple(abs(t) * (1.0 + u) for t in self.theta)

    @property
    def theta_bound_source(self) -> str:
        if self.theta_max is not None:
            return "robot.theta_max"
        return f"robot.theta_uncertainty = {self.theta_uncertainty:g}"


def check_dimensions(robot: RobotConfig, gains: Gains, source: Path | str) -> None:
    """A controller file must fit the robot it drives."""
    n, p = gains.joints(), gains.parameters()
    if n is not None and n != robot.n:
        raise ConfigError(f"{source}: controller has {n} joints, robot has {robot.n}")
    if p is not None and p != robot.p:
        raise ConfigError(f"{source}: controller has {p} parameters, robot has {robot.p}")


#: The fastest a joint is taken to move, 10 rev/s (600 rpm): the host's highest accepted
#: ``safety.max_speed_deg_s`` and the simulator's highest start speed. Above what the
#: paper's arm can reach: driven from rest at its torque bounds through its whole
#: soft-limit range, its simulated plant peaks at about 2300 deg/s (joint 2). Beyond, the
#: jump check is off in all but name (1e300 let a 45° jump through in one 2.5 ms cycle).
MAX_SPEED_DEG_S = 3600.0


# --------------------------------------------------------------------------- experiment

#: The longest run a duration may ask for (a year); 0 runs until stopped.
MAX_DURATION_S = 365 * 86400.0
#: The longest CAN-free experiment: its trajectories stay in memory (at 400 Hz, three
#: controllers of 600 s hold about 100 MB); the paper's runs are 20–60 s.
MAX_EXPERIMENT_S = 600.0


@dataclass(frozen=True)
class ExperimentSection:
    robot: str
    controllers: dict[str, str]
    q_d_deg: Vec
    q0_deg: Vec
    duration_s: float
    period_s: float = 0.0025
    settle_band_deg: float = 1.0

    def __post_init__(self) -> None:
        require(
            0 < self.duration_s <= MAX_EXPERIMENT_S,
            f"duration_s must be in (0, {MAX_EXPERIMENT_S:g}] s",
        )
        require(0 < self.period_s <= 0.1, "period_s must be in (0, 0.1] s")
        require(self.settle_band_deg > 0, "settle_band_deg must be positive")
        require(len(self.controllers) > 0, "controllers must name at least one controller file")


@dataclass(frozen=True)
class RigLimits:
    """A rig's ``[safety]`` limits that a campaign judges its runs by (joint side)."""

    tau_max: Vec
    soft_limits_deg: tuple[tuple[float, float], ...]
    max_speed_deg_s: float
    #: Each drive's own torque limit at the joint (None: its profile does not say).
    drive_limit: tuple[float | None, ...] = ()


@dataclass(frozen=True)
class Experiment:
    """An experiment with its referenced files resolved."""

    path: Path
    robot: RobotConfig
    controllers: dict[str, Gains]
    q_d: Vec
    q0: Vec
    duration_s: float
    period_s: float
    settle_band_deg: float
    files: tuple[Path, ...] = field(default=())
    limits: RigLimits | None = None  # a run config's [safety]; None: an experiment's none
