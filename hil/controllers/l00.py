"""L00: ref. [16] of the paper, its eq. (16); the adaptive baseline of the comparison."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from ..config import all_positive
from ..model import RobotModel
from ..plugins import ControllerPlugin
from ..regulation import l00_form
from ..tuning import check_l00
from .base import Gains, PaperController


@dataclass(frozen=True)
class L00Gains(Gains):
    """L00, ref. [16] of the paper (eq. 16)."""

    kind: Literal["l00"]
    k_P: float
    k_D: float
    lam: float
    delta: float
    k: float
    alpha: float
    beta: float
    eta: float
    mu: float

    def __post_init__(self) -> None:
        all_positive(
            gains=(
                self.k_P,
                self.k_D,
                self.lam,
                self.delta,
                self.k,
                self.alpha,
                self.beta,
                self.eta,
                self.mu,
            )
        )


class L00(PaperController):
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
        self._take_up_state()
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
            self._q_c_next[i] = self.q_c[i] - Ts * g.alpha * g.k * v
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += Gd[i][j] * (g.eta * self._th_d[i] - g.mu * self._th_l[i])
            self._phi_c_next[j] = self.phi_c[j] + Ts * g.beta * acc
        self.steps += 1
        return self.u


PLUGIN = ControllerPlugin(
    "l00",
    L00Gains,
    L00,
    check_l00,
    "L00 (paper ref. [16], eq. 16): the adaptive baseline",
    linear=l00_form,
)
