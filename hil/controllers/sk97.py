"""SK97: ref. [8] of the paper, its eq. (17); saturated PD with dirty derivative, no adaptation."""

from __future__ import annotations

from collections.abc import Sequence

from ..config import Sk97Gains
from ..model import RobotModel
from ..saturation import Sat
from .base import Controller


class Sk97(Controller):
    """``u = −S_P(K_P q̄) − S_D(K_D ϑ) + G(q) θ_e`` with ``q̇_c = −A(q_c + B q̄)``.

    ``θ_e = theta_bias · θ`` is a deliberately biased guess (the paper takes 1.2θ);
    the paper prints ``+`` before the saturated terms, negative feedback is meant.
    ``θ̂`` is logged as the constant ``θ_e`` and ``φ_c`` stays empty of meaning (zero).
    """

    name = "sk97"

    def __init__(
        self, model: RobotModel, gains: Sk97Gains, period_s: float, q_d: Sequence[float]
    ) -> None:
        super().__init__(model, period_s, q_d)
        self.gains = gains
        self.theta_e = [gains.theta_bias * t for t in model.theta]
        self.theta_hat[:] = self.theta_e
        self.S_P = [Sat(m) for m in gains.M_P]
        self.S_D = [Sat(m) for m in gains.M_D]

    def step(self, q: Sequence[float]) -> list[float]:
        g = self.gains
        n, p, G, Ts = self.n, self.p, self._G, self.period_s
        self.model.regressor_into(q, G)
        th = self.theta_e
        for i in range(n):
            e = q[i] - self.q_d[i]
            self.q_err[i] = e
            v = self.q_c[i] + g.B[i] * e
            self.vartheta[i] = v
            gc = 0.0
            Gi = G[i]
            for j in range(p):
                gc += Gi[j] * th[j]
            self.u[i] = -self.S_P[i](g.K_P[i] * e) - self.S_D[i](g.K_D[i] * v) + gc
            self.q_c[i] -= Ts * g.A[i] * v
        self.steps += 1
        return self.u

    def output_bound(self) -> list[float]:
        bg = self.model.gravity_bound(self.theta_e)
        return [sp.bound + sd.bound + b for sp, sd, b in zip(self.S_P, self.S_D, bg)]
