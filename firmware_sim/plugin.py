"""The simulator as ``hil`` sees it through the ``hil.simulators`` entry point.

It validates its own tables (``[sim]``, ``[robot.plant]``), builds the plant of a
robot model, and puts one simulated drive node per drive group of a run on the
bus, each built by its drive profile's twin factory (``DriveProfile.sim_node``).
Several nodes share one plant: the first owns its time (lockstep advances it
once per period), the others act on their own joints of it (:class:`JointView`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import can

from hil.config import RobotConfig, load_section
from hil.errors import ConfigError
from hil.transmission import Transmission

from .config import PlantParams, SimConfig, UrdfPlantParams
from .plant import Arm2DofPlant, Plant

if TYPE_CHECKING:
    from hil.runconfig import RunConfig

    from .bus_node import BusNode


class JointView:
    """Some joints of a shared plant, in motor space, as a drive node serving them sees it.

    ``integrates`` is False for a lockstep node that does not own the plant's time: its
    SYNC must not advance the arm a second time in the same period. Through ``tr`` (the
    run's transmissions) positions read as the motors' encoders and commands act as the
    motors' torque (or current) through the gearing.
    """

    def __init__(
        self,
        plant: Plant,
        joints: Sequence[int],
        integrates: bool,
        tr: Transmission,
        torque_sign: Sequence[int] = (),
    ) -> None:
        self.plant = plant  # the whole arm
        self.joints = tuple(joints)
        self.n = len(self.joints)
        self.integrates = integrates
        self.tr = tr
        #: each joint's torque sign against its encoder (sim.torque_direction), rig order
        self.torque_sign = [float(s) for s in torque_sign] or [1.0] * len(plant.q)
        self.torque_bounds = [tr.motor_limit(j, plant.torque_bounds[j]) for j in self.joints]
        self.substeps = plant.substeps

    @property
    def q(self) -> list[float]:
        q, tr = self.plant.q, self.tr
        return [tr.motor_position(j, q[j]) for j in self.joints]

    @property
    def dq(self) -> list[float]:
        dq, tr = self.plant.dq, self.tr
        return [dq[j] * tr.ratio[j] * tr.direction[j] for j in self.joints]

    @property
    def tau(self) -> list[float]:
        tau, tr = self.plant.tau, self.tr
        return [tr.motor_command(j, tau[j]) for j in self.joints]

    @property
    def time(self) -> float:
        return self.plant.time

    def apply(self, u: Sequence[float]) -> None:
        for i, v in enumerate(u):
            self.apply_joint(i, v)

    def apply_joint(self, i: int, u: float) -> None:
        j = self.joints[i]
        self.plant.apply_joint(j, self.torque_sign[j] * self.tr.joint_torque(j, u))

    def advance(self, dt: float, steps: int = 0) -> None:
        if self.integrates:
            self.plant.advance(dt, steps)


class _Plugin:
    def sim_config(self, robot: RobotConfig, table: dict[str, Any], source: str) -> SimConfig:
        sim = load_section(SimConfig, table, source, "sim")
        if sim.q0_deg and len(sim.q0_deg) != robot.n:
            raise ConfigError(f"{source}: sim.q0_deg must have {robot.n} entries")
        if sim.dq0_deg_s and len(sim.dq0_deg_s) != robot.n:
            raise ConfigError(f"{source}: sim.dq0_deg_s must have {robot.n} entries")
        for key in ("direction", "torque_direction"):
            if getattr(sim, key) and len(getattr(sim, key)) != robot.n:
                raise ConfigError(f"{source}: sim.{key} must have {robot.n} entries")
        return sim

    def plant_config(self, robot: RobotConfig, table: dict[str, Any], source: str) -> Any:
        schema = _PLANT_TABLES.get(robot.model)
        if schema is None:
            raise ConfigError(
                f"{source}: robot.plant: no simulated plant for robot model {robot.model!r}"
            )
        return load_section(schema, table, source, "robot.plant")

    def make_plant(self, robot: RobotConfig) -> Plant:
        if robot.model not in _PLANT_TABLES:
            raise ConfigError(f"no simulated plant for robot model {robot.model!r}")
        if robot.plant is None:
            raise ConfigError(f"robot {robot.model!r}: the simulator needs a [robot.plant] table")
        if robot.model == "urdf":
            from hil.plugins import robot_models

            from .pin_plant import UrdfPlant

            # the model plug-in's Pinocchio chain (reduced to the actuated joints); the
            # plant makes its own data from it
            chain = robot_models.get("urdf").model(robot).chain  # type: ignore[attr-defined]
            return UrdfPlant(robot.plant, chain, robot.torque_bounds)
        return Arm2DofPlant(robot.plant, robot.torque_bounds)

    def make_nodes(
        self, cfg: RunConfig, buses: Sequence[can.BusABC], lockstep: bool | None = None
    ) -> list[BusNode]:
        """One node per drive group of ``cfg``, each on its own bus handle."""
        if getattr(cfg.sim, "actuation_delay_periods", 0) and any(
            g.profile != "hil" for g in cfg.groups
        ):
            raise ConfigError(
                f"{cfg.path}: sim.actuation_delay_periods delays the default protocol's "
                "drives only (run.profile = 'hil')"
            )
        plant = self.make_plant(cfg.robot)
        dq0 = [math.radians(v) for v in getattr(cfg.sim, "dq0_deg_s", ())] or None
        plant.reset(cfg.q0, dq0)
        if lockstep is None:
            lockstep = cfg.sim.time_mode == "lockstep"
        contexts = cfg.contexts()
        nodes: list[BusNode] = []
        tc = cfg.transmission
        if getattr(cfg.sim, "direction", ()):  # the arm's true sign, not the host's
            tc = dataclasses.replace(tc, direction=tuple(cfg.sim.direction))
        tr = Transmission(tc, cfg.robot.n)
        signs = tuple(getattr(cfg.sim, "torque_direction", ()))
        whole = len(contexts) == 1 and tc.identity and not signs
        for k, ((profile, ctx), bus) in enumerate(zip(contexts, buses)):
            integrates = k == 0 or not lockstep
            view: Any = plant if whole else JointView(plant, ctx.joints, integrates, tr, signs)
            node: BusNode = profile.sim_factory()(ctx, bus, view, lockstep)
            if nodes:
                node.share_time(nodes[0])
            nodes.append(node)
        return nodes


#: The robot models this simulator has a plant for, and their ``[robot.plant]`` schema.
_PLANT_TABLES: dict[str, type] = {"arm2dof": PlantParams, "urdf": UrdfPlantParams}

PLUGIN = _Plugin()
