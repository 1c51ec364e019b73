"""Config files read whole: the robot, controller and experiment files, each part
validated by the plug-in that owns it (the robot model's ``params``, the simulator's
``plant``, the controller's gains). :mod:`hil.config` holds the data and the generic
loading; this module sits above the plug-in registry, so the configuration layer
imports nothing above it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .config import (
    Experiment,
    ExperimentSection,
    RobotConfig,
    check_dimensions,
    load_file,
    load_section,
    read_toml,
)
from .errors import ConfigError
from .model import make_model
from .plugins import controllers, load_simulator, robot_models, simulator_installed

if TYPE_CHECKING:
    from .controllers.base import Gains


def load_robot_table(table: Mapping[str, Any], source: Path | str) -> RobotConfig:
    """A ``[robot]`` table: the common part here, ``params`` by the model's plug-in and
    ``plant`` by the simulator (when one is installed: a real rig needs none)."""
    raw = dict(table)
    params, plant = raw.pop("params", None), raw.pop("plant", None)
    robot = load_section(RobotConfig, raw, source, "robot")
    plugin = robot_models.get(robot.model, f"{source}: robot.model")
    if plugin.params is not None:
        robot = dataclasses.replace(
            robot, params=load_section(plugin.params, params or {}, source, "robot.params")
        )
    elif params is not None:
        raise ConfigError(f"{source}: robot.params: robot model {robot.model!r} takes none")
    if plugin.complete is not None:
        try:
            robot = plugin.complete(robot, source)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
    for key in ("torque_bounds", "theta", "property1"):
        if not getattr(robot, key):
            raise ConfigError(f"{source}: robot.{key}: missing required key")
    if plant is not None:
        if not isinstance(plant, dict):
            raise ConfigError(f"{source}: robot.plant: expected a table, got {plant!r}")
        if simulator_installed():
            plant = load_simulator().plant_config(robot, plant, str(source))
        robot = dataclasses.replace(robot, plant=plant)
    return robot


def load_robot(path: Path) -> RobotConfig:
    """Load and validate a robot file, its regressor bounds against the computed ones too."""
    robot = load_robot_table(_only_table(path, "robot"), path)
    try:
        make_model(robot)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return robot


def _only_table(path: Path, key: str) -> dict[str, Any]:
    data = read_toml(path)
    extra = sorted(set(data) - {key})
    if extra:
        raise ConfigError(f"{path}: unknown top-level key {extra[0]!r} (expected only [{key}])")
    table = data.get(key)
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: missing table [{key}]")
    return table


def load_controller(path: Path) -> Gains:
    return load_controller_table(_only_table(path, "controller"), path)


def load_controller_table(table: Mapping[str, Any], path: Path | str) -> Gains:
    """A ``[controller]`` table (from a file, or from a log's recorded config)."""
    kind = table.get("kind")
    if not isinstance(kind, str):
        raise ConfigError(
            f"{path}: controller.kind: expected a controller name (installed: "
            f"{', '.join(map(repr, controllers.names()))}), got {kind!r}"
        )
    plugin = controllers.get(kind, f"{path}: controller.kind")
    gains: Gains = load_section(plugin.gains, table, path, "controller")
    return gains


def _resolve(base: Path, ref: str) -> Path:
    p = Path(ref)
    return p if p.is_absolute() else (base.parent / p)


def load_experiment(path: Path, allow: frozenset[str] = frozenset()) -> Experiment:
    """An experiment file; ``allow``: other top-level tables a caller reads (``[certify]``)."""
    sec = load_file(ExperimentSection, path, "experiment", allow)
    robot_path = _resolve(path, sec.robot)
    robot = load_robot(robot_path)
    for key, vec in (("q_d_deg", sec.q_d_deg), ("q0_deg", sec.q0_deg)):
        if len(vec) != robot.n:
            raise ConfigError(f"{path}: experiment.{key} must have {robot.n} entries")
    controllers: dict[str, Gains] = {}
    files = [path, robot_path]
    for name, ref in sec.controllers.items():
        cpath = _resolve(path, ref)
        gains = load_controller(cpath)
        if gains.kind != name:
            raise ConfigError(
                f"{path}: experiment.controllers.{name} points to a {gains.kind!r} controller"
            )
        check_dimensions(robot, gains, cpath)
        controllers[name] = gains
        files.append(cpath)
    return Experiment(
        path=path,
        robot=robot,
        controllers=controllers,
        q_d=tuple(math.radians(v) for v in sec.q_d_deg),
        q0=tuple(math.radians(v) for v in sec.q0_deg),
        duration_s=sec.duration_s,
        period_s=sec.period_s,
        settle_band_deg=sec.settle_band_deg,
        files=tuple(files),
    )
