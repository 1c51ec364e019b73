"""``satpd``: a saturated PD with gravity compensation, as a controller plug-in.

``u_i = −S_Pi(K_Pi q̄_i) − S_Di(K_Di v_i) + G_i(q) θ`` with ``q̄ = q − q_d``, ``S`` the
conventional saturations of bounds ``M_P``, ``M_D``, the robot file's ``θ`` (fixed: no
adaptation) and ``v`` a dirty derivative of ``q̄`` (positions only, as the loop gives):
``v = b (q̄ − x)``, ``ẋ = v``, i.e. ``v = b s / (s + b) q̄``, which is ``q̇`` below ``b``.

By construction ``|u_i| ≤ M_Pi + M_Di + B_gi`` with ``B_gi = Σ_j B_Gij |θ_j|`` (the robot
file's regressor bounds); :func:`check` refuses gains for which that reaches ``T_i``, so
the actuators are never asked for more than they can give.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from hil.extend import (
    ConfigError,
    Controller,
    ControllerPlugin,
    Gains,
    RobotConfig,
    RobotModel,
    Sat,
    TuningError,
    TuningReport,
    Vec,
    all_positive,
    make_model,
    same_length,
)


@dataclass(frozen=True)
class SatPdGains(Gains):
    """The ``[controller]`` table: ``kind = "satpd"`` and one entry per joint in each vector."""

    kind: Literal["satpd"]
    K_P: Vec  # N m / rad
    K_D: Vec  # N m s / rad
    M_P: Vec  # N m, bound of the P term
    M_D: Vec  # N m, bound of the D term
    bandwidth: Vec  # rad/s, the dirty derivative's pole b

    def __post_init__(self) -> None:
        n = len(self.K_P)
        same_length(n, K_D=self.K_D, M_P=self.M_P, M_D=self.M_D, bandwidth=self.bandwidth)
        all_positive(
            K_P=self.K_P, K_D=self.K_D, M_P=self.M_P, M_D=self.M_D, bandwidth=self.bandwidth
        )

    def joints(self) -> int:
        return len(self.K_P)


class SatPd(Controller):
    """State: ``q_c`` is the filter's ``x``, ``vartheta`` the velocity estimate ``v``."""

    name = "satpd"

    def __init__(
        self, model: RobotModel, gains: SatPdGains, period_s: float, q_d: Sequence[float]
    ) -> None:
        super().__init__(model, period_s, q_d)
        check_period(gains, period_s)
        self.gains = gains
        self.q_c = [0.0] * self.n
        self.vartheta = [0.0] * self.n
        self._x_next = [0.0] * self.n  # x_(k+1): taken up at the next step, so that the log
        # pairs u_k with the x_k it came from
        self.S_P = [Sat(m) for m in gains.M_P]
        self.S_D = [Sat(m) for m in gains.M_D]

    def state_layout(self) -> tuple[tuple[str, int], ...]:
        """The lists :meth:`step` overwrites in place, for the record and the estimator topic."""
        return (("q_c", self.n), ("vartheta", self.n))

    def step(self, q: Sequence[float]) -> list[float]:
        g = self.gains
        n, p, G, Ts, th = self.n, self.p, self.G_q, self.period_s, self.model.theta
        x, v, x_next = self.q_c, self.vartheta, self._x_next
        self.model.regressor_into(q, G)
        first = self.steps == 0
        for i in range(n):
            e = q[i] - self.q_d[i]
            self.q_err[i] = e
            # start the filter at rest: no derivative kick from the first sample
            x[i] = e if first else x_next[i]
            v[i] = g.bandwidth[i] * (e - x[i])
            gc = 0.0
            Gi = G[i]
            for j in range(p):
                gc += Gi[j] * th[j]
            self.u[i] = -self.S_P[i](g.K_P[i] * e) - self.S_D[i](g.K_D[i] * v[i]) + gc
            x_next[i] = x[i] + Ts * v[i]
        self.steps += 1
        return self.u

    def output_bound(self) -> list[float]:
        return list(input_bound(self.model, self.gains))


def input_bound(model: RobotModel, g: SatPdGains) -> tuple[float, ...]:
    """``M_Pi + M_Di + B_gi``: what ``|u_i|`` never exceeds, whatever the state."""
    bg = model.gravity_bound(model.theta)
    return tuple(mp + md + b for mp, md, b in zip(g.M_P, g.M_D, bg))


def check_period(gains: SatPdGains, period_s: float) -> None:
    """Explicit Euler of ẋ = b(q̄ − x) is monotone only for T_s b < 1."""
    worst = max(gains.bandwidth)
    if not period_s * worst < 1.0:
        raise ConfigError(
            f"satpd: bandwidth {worst:g} rad/s needs a period below {1 / worst:g} s, "
            f"got {period_s:g} s"
        )


def check(
    robot: RobotConfig,
    g: SatPdGains,
    period_s: float | None = None,
    q_d: Sequence[float] | None = None,
) -> TuningReport:
    """Refuse gains whose bound ``M_P + M_D + B_g`` reaches an actuator's ``T``, or whose
    filter the period makes oscillate (what the controller itself refuses, said first)."""
    if period_s is not None:
        check_period(g, period_s)
    model = make_model(robot)
    bg = model.gravity_bound(robot.theta)
    bound = input_bound(model, g)
    for i, (name, b, mp, md, gb, t) in enumerate(
        zip(robot.joints, bound, g.M_P, g.M_D, bg, robot.torque_bounds)
    ):
        if not b < t:
            raise TuningError(
                f"satpd joint {i + 1} ({name}): M_P + M_D + B_g < T fails: "
                f"{mp:g} + {md:g} + {gb:g} = {b:g} >= T = {t:g} N m"
            )
    return TuningReport("satpd", bound, robot.torque_bounds, tuple(bg), joints=robot.joints)


PLUGIN = ControllerPlugin(
    "satpd", SatPdGains, SatPd, check, "saturated PD + fixed gravity compensation (an example)"
)
