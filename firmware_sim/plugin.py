"""The simulator as ``hil`` sees it through the ``hil.simulators`` entry point."""

from __future__ import annotations

from hil.config import RobotConfig

from .plant import Arm2DofPlant, Plant


class _Plugin:
    def make_plant(self, robot: RobotConfig) -> Plant:
        if robot.model != "arm2dof":
            raise ValueError(f"no simulated plant for robot model {robot.model!r}")
        return Arm2DofPlant(robot.plant, robot.torque_bounds)


PLUGIN = _Plugin()
