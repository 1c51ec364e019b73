"""L00: ref. [16] of the paper, its eq. (16); the adaptive baseline of the comparison."""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..config import L00Gains
from ..model import RobotModel
from .base import Controller


class L00(Controller):
    """``u = −k_P Th(λq̄) − k_D Th(δϑ) + G_d θ̂`` with a constant regressor ``G_d = G(q_d)``.

    ``q̇_c = −αk(q_c + k q̄)``, ``ϑ = q_c + k q̄``,
    ``φ̇_c = β G_dᵀ(η Th(δϑ) − μ Th(λq̄))``, ``θ̂ = φ_c − β G_dᵀ q̄``.
    ``θ̂`` is not bounded a priori, so neither is ``u``.
    """

    name = "l00"

    def __init__(
        self, model: RobotModel, gains: L00Gains, period_s: float, q_d: Sequence[float]
    ) -> None:
        super().__init__(model, period_s, q_d)
        self.gains = gains
        self._Gd = model.regressor(self.q_d)
        self._th_l = [0.0] * self.n
        self._th_d = [0.0] * self.n

    def set_target(self, q_d: Sequence[float]) -> None:
        super().set_target(q_d)
        self._Gd = self.model.regressor(self.q_d)

    def step(self, q: Sequence[float]) -> list[float]:
        g = self.gains
        n, p, Gd, Ts = self.n, self.p, self._Gd, self.period_s
        th = self.theta_hat
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += Gd[i][j] * (q[i] - self.q_d[i])
            th[j] = self.phi_c[j] - g.beta * acc
        for i in range(n):
            e = q[i] - self.q_d[i]
            self.q_err[i] = e
            v = self.q_c[i] + g.k * e
            self.vartheta[i] = v
            tl = math.tanh(g.lam * e)
            td = math.tanh(g.delta * v)
            self._th_l[i] = tl
            self._th_d[i] = td
            gc = 0.0
            for j in range(p):
                gc += Gd[i][j] * th[j]
            self.u[i] = -g.k_P * tl - g.k_D * td + gc
            self.q_c[i] -= Ts * g.alpha * g.k * v
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += Gd[i][j] * (g.eta * self._th_d[i] - g.mu * self._th_l[i])
            self.phi_c[j] += Ts * g.beta * acc
        self.steps += 1
        return self.u
