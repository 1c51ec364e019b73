"""SP-SDc-ga: López-Araujo, Zavala-Río, Santibáñez, Reyes, eq. (4), (6), (7)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..config import Vec, all_positive, require, same_length
from ..model import RobotModel
from ..plugins import ControllerPlugin
from ..regulation import spsdc_ga_form
from ..saturation import Saturation, make_saturation
from ..tuning import check_spsdc_ga
from .base import Gains, PaperController

#: From this many joints on, ``G θ̂`` and ``Gᵀ s_P`` are numpy products on the model's
#: array regressor (:meth:`~hil.model.RobotModel.regressor_array`); below, plain loops are
#: cheaper (bench/bench_models.py measures both). The paper's 2-DOF arm stays on the loops.
VECTOR_MIN_N = 3


@dataclass(frozen=True)
class SpsdcGaGains(Gains):
    """SP-SDc-ga (paper eq. 4, 6, 7, 15)."""

    kind: Literal["spsdc-ga"]
    K_P: Vec
    K_D: Vec
    A: Vec
    B: Vec
    Gamma: Vec
    epsilon: float
    M_P: Vec
    M_D: Vec
    M_a: Vec
    L_a_fraction: float = 0.9
    sat_P: Literal["sat", "tanh"] = "sat"
    sat_D: Literal["sat", "tanh"] = "sat"
    sat_a: Literal["lintanh", "tanh"] = "lintanh"

    def __post_init__(self) -> None:
        n = len(self.K_P)
        same_length(n, K_D=self.K_D, A=self.A, B=self.B, M_P=self.M_P, M_D=self.M_D)
        require(len(self.Gamma) == len(self.M_a), "Gamma and M_a need one entry per parameter")
        all_positive(
            K_P=self.K_P,
            K_D=self.K_D,
            A=self.A,
            B=self.B,
            Gamma=self.Gamma,
            M_P=self.M_P,
            M_D=self.M_D,
            M_a=self.M_a,
            epsilon=(self.epsilon,),
        )
        require(0 < self.L_a_fraction < 1, "L_a_fraction must be in (0, 1)")

    def joints(self) -> int:
        return len(self.K_P)

    def parameters(self) -> int:
        return len(self.M_a)


class SpsdcGa(PaperController):
    """Saturated P + saturated dirty-derivative D + bounded adaptive gravity compensation.

    ``u = −s_P(K_P q̄) − s_D(K_D ϑ) + G(q) θ̂`` with ``ϑ = q_c + B q̄``,
    ``q̇_c = −A K_D⁻¹ s_D(K_D ϑ)``, ``φ̇_c = −ε Γ Gᵀ(q) s_P(K_P q̄)`` and
    ``θ̂ = s_a(φ_c − Γ ϒᵀ(q))``. ``θ̂`` is an output, so it stays in ``[−M_a, M_a]``
    whatever ``φ_c`` does, and ``|u_i| ≤ M_Pi + M_Di + Σ_j B_Gij M_aj`` always.
    """

    name = "spsdc-ga"

    def __init__(
        self, model: RobotModel, gains: SpsdcGaGains, period_s: float, q_d: Sequence[float]
    ) -> None:
        super().__init__(model, period_s, q_d)
        self.gains = gains
        self.K_P = list(gains.K_P)
        self.K_D = list(gains.K_D)
        self.B = list(gains.B)
        self.Gamma = list(gains.Gamma)
        self.eps = gains.epsilon
        # q̇_c = −(A/K_D) s_D(.): precompute the per-joint factor times T_s.
        self._qc_gain = [period_s * a / kd for a, kd in zip(gains.A, gains.K_D)]
        self._phi_gain = [period_s * gains.epsilon * g for g in gains.Gamma]
        self.s_P: list[Saturation] = [make_saturation(gains.sat_P, m) for m in gains.M_P]
        self.s_D: list[Saturation] = [make_saturation(gains.sat_D, m) for m in gains.M_D]
        self.s_a: list[Saturation] = [
            make_saturation(gains.sat_a, m, gains.L_a_fraction) for m in gains.M_a
        ]
        self._sp = [0.0] * self.n
        self.vectorized = self.n >= VECTOR_MIN_N

    def step(self, q: Sequence[float]) -> list[float]:
        if self.vectorized:
            return self._step_vectorized(q)
        n, p = self.n, self.p
        G, Y, sp, u = self.G_q, self.Y_q, self._sp, self.u
        self._take_up_state()
        q_c, phi_c, q_c_next, phi_c_next = self.q_c, self.phi_c, self._q_c_next, self._phi_c_next
        self.model.regressor_into(q, G)
        self.model.potential_into(q, Y)
        th = self.theta_hat
        for j in range(p):
            th[j] = self.s_a[j](phi_c[j] - self.Gamma[j] * Y[j])
        for i in range(n):
            e = q[i] - self.q_d[i]
            self.q_err[i] = e
            v = q_c[i] + self.B[i] * e
            self.vartheta[i] = v
            spi = self.s_P[i](self.K_P[i] * e)
            sdi = self.s_D[i](self.K_D[i] * v)
            sp[i] = spi
            Gi = G[i]
            gc = 0.0
            for j in range(p):
                gc += Gi[j] * th[j]
            u[i] = -spi - sdi + gc
            q_c_next[i] = q_c[i] - self._qc_gain[i] * sdi
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += G[i][j] * sp[i]
            phi_c_next[j] = phi_c[j] - self._phi_gain[j] * acc
        self.steps += 1
        return u

    def _step_vectorized(self, q: Sequence[float]) -> list[float]:
        """:meth:`step` with the two n×p products in numpy (equal to rounding)."""
        Y, sp, u = self.Y_q, self._sp, self.u
        self._take_up_state()
        q_c, phi_c, q_c_next, phi_c_next = self.q_c, self.phi_c, self._q_c_next, self._phi_c_next
        G = self.model.regressor_array(q)
        self.model.potential_into(q, Y)
        th, s_a, Gamma = self.theta_hat, self.s_a, self.Gamma
        for j in range(self.p):
            th[j] = s_a[j](phi_c[j] - Gamma[j] * Y[j])
        gc = np.dot(G, th).tolist()
        q_d, q_err, vt, B = self.q_d, self.q_err, self.vartheta, self.B
        K_P, K_D, s_P, s_D, qc_gain = self.K_P, self.K_D, self.s_P, self.s_D, self._qc_gain
        for i in range(self.n):
            e = q[i] - q_d[i]
            q_err[i] = e
            v = q_c[i] + B[i] * e
            vt[i] = v
            spi = s_P[i](K_P[i] * e)
            sdi = s_D[i](K_D[i] * v)
            sp[i] = spi
            u[i] = -spi - sdi + gc[i]
            q_c_next[i] = q_c[i] - qc_gain[i] * sdi
        acc = np.dot(sp, G).tolist()
        phi_gain = self._phi_gain
        for j in range(self.p):
            phi_c_next[j] = phi_c[j] - phi_gain[j] * acc[j]
        self.steps += 1
        return u

    def output_bound(self) -> list[float]:
        bg = self.model.gravity_bound([s.bound for s in self.s_a])
        return [sp.bound + sd.bound + b for sp, sd, b in zip(self.s_P, self.s_D, bg)]


PLUGIN = ControllerPlugin(
    "spsdc-ga",
    SpsdcGaGains,
    SpsdcGa,
    check_spsdc_ga,
    "SP-SDc-ga: saturated P, saturated dirty-derivative D, bounded adaptive gravity compensation",
    linear=spsdc_ga_form,
)
