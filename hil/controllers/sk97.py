"""SK97: ref. [8] of the paper, its eq. (17); saturated PD with dirty derivative, no adaptation."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from ..config import Vec, all_positive, same_length
from ..model import RobotModel
from ..plugins import ControllerPlugin
from ..regulation import sk97_form
from ..saturation import Sat
from ..tuning import check_sk97
from .base import Gains, PaperController


@dataclass(frozen=True)
class Sk97Gains(Gains):
    """SK97, ref. [8] of the paper (eq. 17), with a biased parameter guess."""

    kind: Literal["sk97"]
    K_P: Vec
    K_D: Vec
    A: Vec
    B: Vec
    M_P: Vec
    M_D: Vec
    theta_bias: float = 1.2

    def __post_init__(self) -> None:
        n = len(self.K_P)
        same_length(n, K_D=self.K_D, A=self.A, B=self.B, M_P=self.M_P, M_D=self.M_D)
        all_positive(K_P=self.K_P, K_D=self.K_D, A=self.A, B=self.B, M_P=self.M_P, M_D=self.M_D)

    def joints(self) -> int:
        return len(self.K_P)


class Sk97(PaperController):
    """``u = −S_P(K_P q̄) − S_D(K_D ϑ) + G(q) θ_e`` with ``q̇_c = −A(q_c + B q̄)``.

    ``θ_e = theta_bias · θ`` is a deliberately biased guess (the paper takes 1.2θ);
    the paper prints ``+`` before the saturated terms, negative feedback is meant.
    ``θ̂`` is logged as the constant ``θ_e``; there is no ``φ_c``.
    """

    name = "sk97"
    adaptive = False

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
        n, p, G, Ts = self.n, self.p, self.G_q, self.period_s
        self._take_up_state()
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
            self._q_c_next[i] = self.q_c[i] - Ts * g.A[i] * v
        self.steps += 1
        return self.u

    def output_bound(self) -> list[float]:
        bg = self.model.gravity_bound(self.theta_e)
        return [sp.bound + sd.bound + b for sp, sd, b in zip(self.S_P, self.S_D, bg)]


PLUGIN = ControllerPlugin(
    "sk97",
    Sk97Gains,
    Sk97,
    check_sk97,
    "SK97 (paper ref. [8], eq. 17): non-adaptive baseline",
    linear=sk97_form,
)
