"""What a controller may know of the robot: the gravity regressor and its bounds.

The full dynamics (inertia, Coriolis, friction) are the simulator's business;
the controllers of the paper need only ``G(q)``, ``ϒ(q)`` and bounds
(paper Properties 1–4).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from functools import cached_property

import numpy as np

from .bounds import FULL_TURN, Range, RegressorSup, resolve_regressor_bounds, sup_abs_sin
from .config import Property1, RobotConfig
from .errors import ConfigError
from .plugins import RobotModelPlugin, robot_models
from .regulation import Dynamics


class RobotModel(ABC):
    """Gravity regressor ``g(q) = G(q) θ`` and potential ``U(q) = ϒ(q) θ`` (Property 3)."""

    n: int
    p: int
    _G_array: np.ndarray | None = None  # regressor_array's buffer, made on its first call
    _G_rows: list[list[float]]

    def __init__(self, cfg: RobotConfig) -> None:
        self.cfg = cfg
        self.torque_bounds: tuple[float, ...] = cfg.torque_bounds
        self.property1: Property1 | None = cfg.property1
        self.theta: tuple[float, ...] = cfg.theta
        self.q_star = tuple(math.radians(v) for v in cfg.q_star_deg) or (0.0,) * cfg.n
        self.joint_ranges: tuple[Range, ...] = (
            tuple((math.radians(lo), math.radians(hi)) for lo, hi in cfg.joint_ranges_deg)
            if cfg.joint_ranges_deg is not None
            else (FULL_TURN,) * cfg.n
        )

    @cached_property
    def regressor_bounds(self) -> tuple[tuple[float, ...], ...]:
        """``B_Gij``: the configured ones once checked, else ``sup |G_ij|`` (:mod:`hil.bounds`)."""
        return resolve_regressor_bounds(self, self.cfg.regressor_bounds)

    def regressor_sup(self, ranges: Sequence[Range]) -> RegressorSup | None:
        """``sup |G_ij(q)|`` over the box ``ranges`` in closed form, if the model knows it."""
        return None

    @abstractmethod
    def regressor_into(self, q: Sequence[float], out: list[list[float]]) -> None:
        """Write ``G(q)`` (n×p) into ``out`` without allocating (hot path)."""

    @abstractmethod
    def potential_into(self, q: Sequence[float], out: list[float]) -> None:
        """Write ``ϒ(q)`` (p) into ``out``; ``ϒ(q*) = 0``."""

    def regressor_array(self, q: Sequence[float]) -> np.ndarray:
        """``G(q)`` as an n×p array the next call overwrites (the vectorized controllers').

        This default goes through :meth:`regressor_into`; a model that computes ``G`` as an
        array anyway (:class:`hil.urdf.UrdfArm`) returns its own buffer.
        """
        buf = self._G_array
        if buf is None:
            buf = self._G_array = np.zeros((self.n, self.p))
            self._G_rows = [[0.0] * self.p for _ in range(self.n)]
        self.regressor_into(q, self._G_rows)
        buf[:] = self._G_rows
        return buf

    def regressor(self, q: Sequence[float]) -> list[list[float]]:
        out = [[0.0] * self.p for _ in range(self.n)]
        self.regressor_into(q, out)
        return out

    def potential(self, q: Sequence[float]) -> list[float]:
        out = [0.0] * self.p
        self.potential_into(q, out)
        return out

    def gravity(self, q: Sequence[float], theta: Sequence[float]) -> list[float]:
        G = self.regressor(q)
        return [sum(Gi[j] * theta[j] for j in range(self.p)) for Gi in G]

    def dynamics(self) -> Dynamics | None:
        """``H(q)`` and viscous friction where the robot file gives them (its simulated
        plant, a URDF), for the sampled-data conditions (:mod:`hil.regulation`); None:
        those fall back on Property 1."""
        return None

    def gravity_bound(self, bounds: Sequence[float]) -> list[float]:
        """``B_gi = Σ_j B_Gij |y_j|``: a valid bound of ``|G_i(x) y|`` for ``|y_j| <= bounds_j``.

        The paper's choice for ``B^Ma_gi`` (section 3 after (3b), and section 5).
        """
        return [sum(bij * abs(b) for bij, b in zip(row, bounds)) for row in self.regressor_bounds]


class Arm2Dof(RobotModel):
    """The 2-DOF direct-drive arm of the paper's experiment (eq. 14), ``q = 0`` hanging down."""

    n = 2
    p = 2

    def regressor_into(self, q: Sequence[float], out: list[list[float]]) -> None:
        s12 = math.sin(q[0] + q[1])
        r0 = out[0]
        r1 = out[1]
        r0[0] = math.sin(q[0])
        r0[1] = s12
        r1[0] = 0.0
        r1[1] = s12

    def regressor_sup(self, ranges: Sequence[Range]) -> RegressorSup:
        """``|sin q1|`` over q1's range and ``|sin(q1 + q2)|`` over the sum of both ranges."""
        (lo1, hi1), (lo2, hi2) = ranges
        v1, a1 = sup_abs_sin(lo1, hi1)
        v12, s = sup_abs_sin(lo1 + lo2, hi1 + hi2)
        q1 = min(max(s - lo2, lo1), hi1)  # a point of the box with q1 + q2 = s
        at12 = (q1, s - q1)
        return RegressorSup(
            values=((v1, v12), (0.0, v12)),
            argmax=(((a1, lo2), at12), ((lo1, lo2), at12)),
            exact=True,
        )

    def dynamics(self) -> Dynamics | None:
        """Eq. 14's ``H(q)`` (Reyes & Kelly 2001) from ``[robot.plant]``, when given."""
        p = self.cfg.plant
        if p is None or not all(
            hasattr(p, k) for k in ("m1", "l1", "lc1", "I1", "m2", "lc2", "I2", "viscous")
        ):
            return None
        a11 = p.m1 * p.lc1**2 + p.m2 * (p.l1**2 + p.lc2**2) + p.I1 + p.I2
        a12, h = p.m2 * p.lc2**2 + p.I2, p.m2 * p.l1 * p.lc2

        def inertia(q: Sequence[float]) -> np.ndarray:
            c2 = math.cos(q[1])
            return np.array([[a11 + 2 * h * c2, a12 + h * c2], [a12 + h * c2, a12]])

        return Dynamics(inertia, tuple(p.viscous), "the robot file's [robot.plant] (eq. 14)")

    def potential_into(self, q: Sequence[float], out: list[float]) -> None:
        qs = self.q_star
        out[0] = math.cos(qs[0]) - math.cos(q[0])
        out[1] = math.cos(qs[0] + qs[1]) - math.cos(q[0] + q[1])


PLUGIN = RobotModelPlugin("arm2dof", Arm2Dof, doc="the paper's 2-DOF direct-drive arm (eq. 14)")


def make_model(cfg: RobotConfig) -> RobotModel:
    model = robot_models.get(cfg.model, "robot.model").model(cfg)
    if cfg.n != model.n or cfg.p != model.p:
        raise ConfigError(
            f"robot model {cfg.model!r} has {model.n} joints and {model.p} parameters, "
            f"config gives {cfg.n} and {cfg.p}"
        )
    model.regressor_bounds  # noqa: B018 - computed and checked now, not in a later step
    return model
