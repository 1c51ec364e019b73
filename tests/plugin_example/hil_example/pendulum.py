"""``pendulum``: a robot-model plug-in, one link swinging about a horizontal axis.

``g(q) = θ sin(q − q_0)`` with one parameter ``θ = m g l_c`` (N m) and ``q_0`` the
encoder's reading with the link hanging down (``[robot.params] hanging_deg``): the
model's own table, validated by this plug-in. The simulator has no plant for it, so it
serves ``hil check`` and real rigs; ``hil demo`` refuses it in one line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hil.extend import RobotConfig, RobotModel, RobotModelPlugin, require


@dataclass(frozen=True)
class PendulumParams:
    """``[robot.params]``."""

    hanging_deg: float = 0.0

    def __post_init__(self) -> None:
        require(-180.0 <= self.hanging_deg <= 180.0, "hanging_deg must be in [-180, 180]")


class Pendulum(RobotModel):
    n = 1
    p = 1

    def __init__(self, cfg: RobotConfig) -> None:
        super().__init__(cfg)
        self.q0 = math.radians(cfg.params.hanging_deg)

    def regressor_into(self, q: Sequence[float], out: list[list[float]]) -> None:
        out[0][0] = math.sin(q[0] - self.q0)

    def potential_into(self, q: Sequence[float], out: list[float]) -> None:
        out[0] = math.cos(self.q_star[0] - self.q0) - math.cos(q[0] - self.q0)


PLUGIN = RobotModelPlugin("pendulum", Pendulum, PendulumParams, "one link (an example)")
