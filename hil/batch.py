"""The CAN-free closed loop (:func:`hil.experiment.closed_loop`) over a batch of draws, in numpy.

Every array has the batch as its last axis: sample ``b`` is the scalar closed loop of
its own plant parameters, friction, start state, quantization and delay, with the same
discretisation — explicit Euler controller at ``T_s``, zero-order hold, the plant's RK4
with its ``substeps``, Karnopp friction decided per RK4 step (stuck joints solved with
masks, a sliding joint's reversal ending the step, each sample on its own step count).
The gains are common to the batch; the scalar controller and plant objects supply the
constants, so nothing of their derivation is written twice.

Two timing faults the scalar loop lacks, per sample and per period:

* a **missed sample** (``missed[k, b]``): the controller does not run in period ``k``;
  ``u`` is held, its states stay where they are (the next run takes them up), and the
  held ``u`` goes through quantization and the delay line as a fresh one would;
* **jitter** (``jitter[k, b]`` in ``[0, T_s)``): sample ``k`` is taken ``δ_k`` late;
  the plant runs ``δ_k`` on the previous torque, is sampled, then runs ``T_s − δ_k`` on
  the new one, while the controller still integrates with the nominal ``T_s``.

:func:`hil.experiment.closed_loop` takes the same timing faults: one draw on the scalar
objects, the reference the batch is tested against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .controllers import Controller
from .controllers.l00 import L00
from .controllers.sk97 import Sk97
from .controllers.spsdc_ga import SpsdcGa
from .model import Arm2Dof
from .saturation import LinTanh, Sat, Saturation, Tanh

Arr = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class Stacked:
    """One saturation per sample, of one kind: ``bound`` (and ``linear``) as arrays (B)."""

    kind: type[Saturation]
    bound: Arr
    linear: Arr

    @classmethod
    def of(cls, sats: Sequence[Saturation]) -> Stacked:
        kinds = {type(s) for s in sats}
        if len(kinds) != 1:
            raise ValueError("a stacked saturation has one kind")
        lin = [s.linear if isinstance(s, LinTanh) else s.bound for s in sats]
        return cls(kinds.pop(), np.array([s.bound for s in sats]), np.array(lin))


def saturate(s: Saturation | Stacked, x: Arr) -> Arr:
    """The scalar saturation ``s`` element-wise (same branches, same rounding guards);
    a :class:`Stacked` one applies sample ``b``'s own bound to column ``b``."""
    kind, m = (s.kind, s.bound) if isinstance(s, Stacked) else (type(s), s.bound)
    if kind is Sat:
        return np.clip(x, -m, m)
    if kind is Tanh:
        return m * np.tanh(x / m)
    if kind is LinTanh:
        lim = s.linear if isinstance(s, (Stacked, LinTanh)) else m
        tail = m - lim
        hi = np.minimum(m, lim + tail * np.tanh((x - lim) / tail))
        lo = np.maximum(-m, -lim + tail * np.tanh((x + lim) / tail))
        return np.where(x > lim, hi, np.where(x < -lim, lo, x))
    raise TypeError(f"no batched form of {kind.__name__}")


# --------------------------------------------------------------------------- controllers


class BatchController:
    """A paper controller over the batch: ``x_k`` held, ``x_(k+1)`` taken up at each run."""

    def __init__(self, ctrl: Controller, size: int) -> None:
        if not isinstance(ctrl.model, Arm2Dof):
            raise TypeError("the batched loop is written for the 2-DOF arm (eq. 14)")
        self.ctrl = ctrl
        self.size = size
        self.q_d = np.array(ctrl.q_d)
        self.q_star = np.array(ctrl.model.q_star)
        z = np.zeros((2, size))
        self.q_c, self.phi_c, self.q_c_next, self.phi_c_next = z.copy(), z.copy(), z.copy(), z
        self.u = np.zeros((2, size))

    def reset(self, q_c0: Arr | None = None, phi_c0: Arr | None = None) -> None:
        z = np.zeros((2, self.size))
        self.q_c = z.copy() if q_c0 is None else np.array(q_c0, dtype=float)
        self.phi_c = z.copy() if phi_c0 is None else np.array(phi_c0, dtype=float)
        self.q_c_next, self.phi_c_next = self.q_c.copy(), self.phi_c.copy()
        self.u = z

    def step(self, q: Arr, run: Mask | None) -> Arr:
        """``u_k`` for the measured ``q`` (2×B); samples with ``run`` false keep theirs."""
        q_c, phi_c = self.q_c_next, self.phi_c_next
        u, q_c_next, phi_c_next = self.law(q, q_c, phi_c)
        if run is None:
            self.q_c, self.phi_c, self.u = q_c, phi_c, u
            self.q_c_next, self.phi_c_next = q_c_next, phi_c_next
        else:
            self.q_c = np.where(run, q_c, self.q_c)
            self.phi_c = np.where(run, phi_c, self.phi_c)
            self.u = np.where(run, u, self.u)
            self.q_c_next = np.where(run, q_c_next, self.q_c_next)
            self.phi_c_next = np.where(run, phi_c_next, self.phi_c_next)
        return self.u

    def law(self, q: Arr, q_c: Arr, phi_c: Arr) -> tuple[Arr, Arr, Arr]:
        """``u_k, q_c(k+1), φ_c(k+1)`` from ``q_k`` and ``x_k``."""
        raise NotImplementedError


class BatchSpsdcGa(BatchController):
    """SP-SDc-ga over the batch; ``samples``: one controller per sample (their own gains,
    same period and target), for a campaign over gain sets; default ``ctrl``'s for all."""

    def __init__(self, ctrl: Controller, size: int, samples: Sequence[SpsdcGa] = ()) -> None:
        super().__init__(ctrl, size)
        assert isinstance(ctrl, SpsdcGa)
        cs: list[SpsdcGa] = list(samples) or [ctrl]
        if len(cs) not in (1, size) or any(
            c.period_s != ctrl.period_s or tuple(c.q_d) != tuple(ctrl.q_d) for c in cs
        ):
            raise ValueError("per-sample controllers: one per sample, same period and target")

        def col(name: str) -> Arr:
            return np.array([getattr(c, name) for c in cs], dtype=float).T  # 2×(B or 1)

        self.K_P, self.K_D, self.B = col("K_P"), col("K_D"), col("B")
        self.Gamma, self.qc_gain, self.phi_gain = col("Gamma"), col("_qc_gain"), col("_phi_gain")
        self.s_P = [Stacked.of([c.s_P[i] for c in cs]) for i in range(2)]
        self.s_D = [Stacked.of([c.s_D[i] for c in cs]) for i in range(2)]
        self.s_a = [Stacked.of([c.s_a[j] for c in cs]) for j in range(2)]

    def law(self, q: Arr, q_c: Arr, phi_c: Arr) -> tuple[Arr, Arr, Arr]:
        s1, s12 = np.sin(q[0]), np.sin(q[0] + q[1])
        qs = self.q_star
        y = (math.cos(qs[0]) - np.cos(q[0]), math.cos(qs[0] + qs[1]) - np.cos(q[0] + q[1]))
        th = [saturate(self.s_a[j], phi_c[j] - self.Gamma[j] * y[j]) for j in range(2)]
        e = q - self.q_d[:, None]
        v = q_c + self.B * e
        sp = [saturate(self.s_P[i], self.K_P[i] * e[i]) for i in range(2)]
        sd = [saturate(self.s_D[i], self.K_D[i] * v[i]) for i in range(2)]
        gc = (s1 * th[0] + s12 * th[1], 0.0 * th[0] + s12 * th[1])
        u = np.stack([-sp[i] - sd[i] + gc[i] for i in range(2)])
        q_c_next = np.stack([q_c[i] - self.qc_gain[i] * sd[i] for i in range(2)])
        acc = (s1 * sp[0] + 0.0 * sp[1], s12 * sp[0] + s12 * sp[1])
        phi_next = np.stack([phi_c[j] - self.phi_gain[j] * acc[j] for j in range(2)])
        return u, q_c_next, phi_next


class BatchL00(BatchController):
    def law(self, q: Arr, q_c: Arr, phi_c: Arr) -> tuple[Arr, Arr, Arr]:
        c = self.ctrl
        assert isinstance(c, L00)
        g, Gd, Ts = c.gains, c._Gd, c.period_s
        e = q - self.q_d[:, None]
        th = [phi_c[j] - g.beta * (Gd[0][j] * e[0] + Gd[1][j] * e[1]) for j in range(2)]
        v = q_c + g.k * e
        tl, td = np.tanh(g.lam * e), np.tanh(g.delta * v)
        u = np.stack(
            [-g.k_P * tl[i] - g.k_D * td[i] + (Gd[i][0] * th[0] + Gd[i][1] * th[1]) for i in (0, 1)]
        )
        q_c_next = q_c - Ts * g.alpha * g.k * v
        w = g.eta * td - g.mu * tl
        phi_next = np.stack(
            [phi_c[j] + Ts * g.beta * (Gd[0][j] * w[0] + Gd[1][j] * w[1]) for j in range(2)]
        )
        return u, q_c_next, phi_next


class BatchSk97(BatchController):
    def law(self, q: Arr, q_c: Arr, phi_c: Arr) -> tuple[Arr, Arr, Arr]:
        c = self.ctrl
        assert isinstance(c, Sk97)
        g, th = c.gains, c.theta_e
        s1, s12 = np.sin(q[0]), np.sin(q[0] + q[1])
        e = q - self.q_d[:, None]
        v = q_c + np.array(g.B)[:, None] * e
        gc = (s1 * th[0] + s12 * th[1], 0.0 * th[0] + s12 * th[1])
        u = np.stack(
            [
                -saturate(c.S_P[i], g.K_P[i] * e[i]) - saturate(c.S_D[i], g.K_D[i] * v[i]) + gc[i]
                for i in (0, 1)
            ]
        )
        q_c_next = np.stack([q_c[i] - c.period_s * g.A[i] * v[i] for i in (0, 1)])
        return u, q_c_next, phi_c


BATCHED: dict[type[Controller], type[BatchController]] = {
    SpsdcGa: BatchSpsdcGa,
    L00: BatchL00,
    Sk97: BatchSk97,
}


def batch_controller(ctrl: Controller, size: int) -> BatchController:
    try:
        return BATCHED[type(ctrl)](ctrl, size)
    except KeyError:
        raise TypeError(f"controller {ctrl.name!r} has no batched form") from None


# --------------------------------------------------------------------------- plant


@dataclass
class ArmBatch:
    """The 2-DOF arm (:class:`firmware_sim.plant.Arm2DofPlant`) per sample; ``band`` 0: no
    Coulomb friction for that sample."""

    k: tuple[Arr, ...]  # a11, a_cos, a12, a12_cos, a22, h0, θ1, θ2, f1, f2
    coulomb: Arr  # 2×B
    static: Arr  # 2×B
    band: Arr  # B
    substeps: int
    torque_bounds: Arr  # 2

    @classmethod
    def of(cls, plants: Sequence[object], torque_bounds: Sequence[float]) -> ArmBatch:
        """From scalar :class:`Arm2DofPlant` objects, one per sample (same ``substeps``)."""
        steps = {p.substeps for p in plants}  # type: ignore[attr-defined]
        if len(steps) != 1:
            raise ValueError("a batch shares one substeps count")
        k = tuple(np.array(col) for col in zip(*(p._k for p in plants)))  # type: ignore[attr-defined]
        fr = [p.friction for p in plants]  # type: ignore[attr-defined]
        coulomb = np.array([f.coulomb if f else [0.0, 0.0] for f in fr]).T
        static = np.array([f.static if f else [0.0, 0.0] for f in fr]).T
        band = np.array([f.band if f else 0.0 for f in fr])
        return cls(k, coulomb, static, band, steps.pop(), np.array(torque_bounds, dtype=float))

    @property
    def friction(self) -> bool:
        return bool(np.any(self.band > 0))

    def rhs(self, x: tuple[Arr, ...], tau: Arr) -> tuple[Arr, Arr, Arr, Arr]:
        a11, a_cos, a12, a12_cos, _, h0, th1, th2, f1, f2 = self.k
        q1, q2, v1, v2 = x
        c2 = np.cos(q2)
        s12 = np.sin(q1 + q2)
        h = -h0 * np.sin(q2)
        th2s = th2 * s12
        r1 = tau[0] - (h * v2 * v1 + h * (v1 + v2) * v2) - f1 * v1 - th1 * np.sin(q1) - th2s
        r2 = tau[1] + h * v1 * v1 - f2 * v2 - th2s
        return a11 + a_cos * c2, a12 + a12_cos * c2, r1, r2

    def accel(self, x: tuple[Arr, ...], tau: Arr, mode: Mode | None) -> tuple[Arr, Arr]:
        h11, h12, r1, r2 = self.rhs(x, tau)
        return self._solve(h11, h12, r1, r2, mode)

    def _solve(self, h11: Arr, h12: Arr, r1: Arr, r2: Arr, mode: Mode | None) -> tuple[Arr, Arr]:
        a22 = self.k[4]
        if mode is None:
            det = h11 * a22 - h12 * h12
            return (a22 * r1 - h12 * r2) / det, (h11 * r2 - h12 * r1) / det
        # Karnopp.accel's elimination where friction is on, the plain solve where it is off.
        e1, e2 = r1 - mode.torque[0], r2 - mode.torque[1]
        f = h12 / h11
        x2 = (e2 - f * e1) / (a22 - f * h12)
        x1 = (e1 - h12 * x2) / h11
        on = mode.on
        if on.all():  # (the common case spared the plain solve and the selects)
            b1, b2 = x1, x2
        else:
            det = h11 * a22 - h12 * h12
            b1 = np.where(on, x1, (a22 * r1 - h12 * r2) / det)
            b2 = np.where(on, x2, (h11 * r2 - h12 * r1) / det)
        s1, s2 = mode.stuck
        if s1.any() or s2.any():
            b1 = np.where(s1, 0.0, np.where(s2, e1 / h11, b1))
            b2 = np.where(s2, 0.0, np.where(s1, e2 / a22, b2))
        return b1, b2

    def rk4(self, x: tuple[Arr, ...], tau: Arr, h: Arr, mode: Mode | None) -> tuple[Arr, ...]:
        q1, q2, v1, v2 = x
        acc = self.accel
        a1, a2 = acc(x, tau, mode)
        w1, w2 = v1 + 0.5 * h * a1, v2 + 0.5 * h * a2
        b1, b2 = acc((q1 + 0.5 * h * v1, q2 + 0.5 * h * v2, w1, w2), tau, mode)
        x1, x2 = v1 + 0.5 * h * b1, v2 + 0.5 * h * b2
        c1, c2 = acc((q1 + 0.5 * h * w1, q2 + 0.5 * h * w2, x1, x2), tau, mode)
        y1, y2 = v1 + h * c1, v2 + h * c2
        d1, d2 = acc((q1 + h * x1, q2 + h * x2, y1, y2), tau, mode)
        return (
            q1 + h / 6.0 * (v1 + 2.0 * w1 + 2.0 * x1 + y1),
            q2 + h / 6.0 * (v2 + 2.0 * w2 + 2.0 * x2 + y2),
            v1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
            v2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
        )

    def mode(self, x: tuple[Arr, ...], tau: Arr) -> Mode:
        """:meth:`firmware_sim.friction.Karnopp.mode` for every sample at once."""
        h11, h12, r1, r2 = self.rhs(x, tau)
        on = self.band > 0
        v = (x[2], x[3])
        stuck = [on & (np.abs(v[i]) < self.band) for i in (0, 1)]
        sliding = [
            np.where(stuck[i] | (self.coulomb[i] == 0) | ~on, 0.0, np.copysign(1.0, v[i]))
            for i in (0, 1)
        ]
        torque = [self.coulomb[i] * sliding[i] for i in (0, 1)]
        H = ((h11, h12), (h12, self.k[4]))
        r = (r1, r2)
        for _ in range(3):  # at most one release per joint, then a check
            mode = Mode(on, (stuck[0], stuck[1]), (torque[0], torque[1]), (sliding[0], sliding[1]))
            a = self._solve(h11, h12, r1, r2, mode)
            hold = [r[i] - (H[i][0] * a[0] + H[i][1] * a[1]) for i in (0, 1)]
            cand = [stuck[i] & (np.abs(hold[i]) > self.static[i]) for i in (0, 1)]
            if not (cand[0].any() or cand[1].any()):
                return mode
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = [
                    np.where(self.static[i] > 0, np.abs(hold[i]) / self.static[i], np.inf)
                    for i in (0, 1)
                ]
            rel1 = cand[1] & (~cand[0] | (ratio[1] >= ratio[0]))
            rel = (cand[0] & ~rel1, rel1)
            for i in (0, 1):
                stuck[i] = stuck[i] & ~rel[i]
                torque[i] = np.where(rel[i], np.copysign(self.static[i], hold[i]), torque[i])
        raise AssertionError("Karnopp release did not settle")  # pragma: no cover

    def advance(self, x: tuple[Arr, ...], tau: Arr, dt: Arr) -> tuple[Arr, ...]:
        """:meth:`Arm2DofPlant.advance` over ``dt`` (per sample) with the held ``tau``."""
        if not self.friction:
            h = dt / self.substeps
            for _ in range(self.substeps):
                x = self.rk4(x, tau, h, None)
            return x
        return self._slide(x, tau, dt.copy(), dt / self.substeps, dt)

    def _slide(
        self, x: tuple[Arr, ...], tau: Arr, left: Arr, h_max: Arr, dt: Arr
    ) -> tuple[Arr, ...]:
        """The friction steps of :meth:`advance`; once fewer than half of the samples have
        time left (the others are done), the rest go on as a smaller batch."""
        while True:
            active = left > 1e-12 * dt
            n = int(np.count_nonzero(active))
            if n == 0:
                return x
            if n < active.size // 2:
                i = np.flatnonzero(active)
                rest = self.take(i)._slide(
                    tuple(v[i] for v in x), tau[:, i], left[i], h_max[i], dt[i]
                )
                out = tuple(v.copy() for v in x)
                for o, r in zip(out, rest):
                    o[i] = r
                return out
            every = n == active.size
            h = np.minimum(h_max, left) if every else np.where(active, np.minimum(h_max, left), 0.0)
            mode = self.mode(x, tau)
            s1, s2 = mode.stuck
            x0 = (x[0], x[1], np.where(s1, 0.0, x[2]), np.where(s2, 0.0, x[3]))
            end = self.rk4(x0, tau, h, mode)
            frac = mode.crossing((x0[2], x0[3]), (end[2], end[3]))
            short = np.flatnonzero(frac < 1.0)
            if short.size:  # a sliding joint reverses: those samples end the step there
                h = h.copy()
                h[short] *= frac[short]
                again = self.take(short).rk4(
                    tuple(v[short] for v in x0), tau[:, short], h[short], mode.take(short)
                )
                end = tuple(e.copy() for e in end)
                for e, a in zip(end, again):
                    e[short] = a
            if every:
                x, left = end, left - h
            else:
                x = tuple(np.where(active, a, b) for a, b in zip(end, x))
                left = np.where(active, left - h, left)

    def take(self, i: NDArray[np.intp]) -> ArmBatch:
        """The samples ``i`` as a batch of their own."""
        return ArmBatch(
            tuple(k[i] for k in self.k),
            self.coulomb[:, i],
            self.static[:, i],
            self.band[i],
            self.substeps,
            self.torque_bounds,
        )


@dataclass
class Mode:
    """One RK4 step's friction per sample (:class:`firmware_sim.friction.FrictionMode`)."""

    on: Mask
    stuck: tuple[Mask, Mask]
    torque: tuple[Arr, Arr]
    sliding: tuple[Arr, Arr]

    def take(self, i: NDArray[np.intp]) -> Mode:
        return Mode(
            self.on[i],
            (self.stuck[0][i], self.stuck[1][i]),
            (self.torque[0][i], self.torque[1][i]),
            (self.sliding[0][i], self.sliding[1][i]),
        )

    def crossing(self, v0: tuple[Arr, Arr], v1: tuple[Arr, Arr]) -> Arr:
        frac = np.ones_like(v0[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            for s, a, b in zip(self.sliding, v0, v1):
                hit = (s != 0) & (s * b < 0.0)
                frac = np.where(hit, np.minimum(frac, a / (a - b)), frac)
        return frac


# --------------------------------------------------------------------------- the loop


@dataclass
class Draws:
    """What varies per sample besides the plant: start state, quantization, timing."""

    q0: Arr  # 2×B, rad
    dq0: Arr  # 2×B, rad/s
    q_c0: Arr  # 2×B
    phi_c0: Arr  # 2×B
    encoder_counts: NDArray[np.int64]  # B; 0 = exact positions
    torque_lsb: Arr  # B; 0 = no torque quantization
    delay: Mask  # B; one period between a sample and its torque
    jitter: Arr | None = None  # steps×B, s
    missed: Mask | None = None  # steps×B


@dataclass
class Motion:
    """Per joint and sample (n×B), what ``hil certify`` judges beyond the torque margin:
    the peak measured speed (``|Δq| / T_s``, as the host's jump check sees it), the range
    of the measured position, the peak ``|u|``, and over the run's last ``tail`` periods
    the position's peak-to-peak swing and the number of reversals of its motion."""

    peak_speed: Arr
    q_lo: Arr
    q_hi: Arr
    u_peak: Arr
    tail_swing: Arr
    tail_reversals: NDArray[np.int64]
    tail: int

    @classmethod
    def joined(cls, parts: Sequence[Motion], stack: bool = False) -> Motion:
        """Runs side by side: ``parts``' arrays concatenated along the run axis (``stack``:
        single runs, n-vectors, stacked into n×B)."""
        join = (lambda a: np.stack(a, axis=-1)) if stack else (lambda a: np.concatenate(a, -1))
        return cls(
            join([m.peak_speed for m in parts]),
            join([m.q_lo for m in parts]),
            join([m.q_hi for m in parts]),
            join([m.u_peak for m in parts]),
            join([m.tail_swing for m in parts]),
            join([m.tail_reversals for m in parts]),
            parts[0].tail,
        )

    @classmethod
    def of(cls, q: Arr, u: Arr, period_s: float, tail: int) -> Motion:
        """From a recorded run (steps×n×B), the reference the online form is tested on."""
        dq = np.diff(q, axis=0) / period_s
        t = q[-tail:]
        d = np.sign(np.diff(t, axis=0))
        rev = np.zeros(q.shape[1:], dtype=np.int64)
        last = np.zeros(q.shape[1:])
        for row in d:
            moving = row != 0
            rev += (moving & (last != 0) & (row != last)).astype(np.int64)
            last = np.where(moving, row, last)
        return cls(
            np.abs(dq).max(axis=0) if len(dq) else np.zeros(q.shape[1:]),
            q.min(axis=0),
            q.max(axis=0),
            np.abs(u).max(axis=0),
            t.max(axis=0) - t.min(axis=0),
            rev,
            tail,
        )


@dataclass
class BatchResult:
    """Per sample: the worst margin ``T_i − |u_i|`` and when, the settling, the end state."""

    min_margin: Arr  # 2×B
    min_margin_step: NDArray[np.int64]  # 2×B
    last_outside: NDArray[np.int64]  # B: last step some |q̄_i| > band, -1: never
    final_error: Arr  # 2×B, rad (measured q − q_d at the last sample)
    finite: Mask  # B
    q: Arr | None = None  # steps×2×B (measured), when recorded
    u: Arr | None = None
    tau: Arr | None = None
    motion: Motion | None = None  # when asked for (``tail``)


def closed_loop(
    ctrl: BatchController,
    arm: ArmBatch,
    draws: Draws,
    steps: int,
    band_rad: float,
    record: bool = False,
    tail: int = 0,
) -> BatchResult:
    """:func:`hil.experiment.closed_loop` for the batch, plus missed samples and jitter;
    ``tail`` > 0: the :class:`Motion` figures too, the swing over the last ``tail`` steps."""
    B = ctrl.size
    Ts = ctrl.ctrl.period_s
    ctrl.reset(draws.q_c0, draws.phi_c0)
    x: tuple[Arr, ...] = (*np.array(draws.q0, dtype=float), *np.array(draws.dq0, dtype=float))
    enc = np.where(draws.encoder_counts > 0, 2.0 * math.pi / np.maximum(draws.encoder_counts, 1), 0)
    quant_q = bool(np.any(enc > 0))
    enc_div = np.where(enc > 0, enc, 1.0)
    lsb = np.asarray(draws.torque_lsb, dtype=float)
    quant_u = bool(np.any(lsb > 0))
    lsb_div = np.where(lsb > 0, lsb, 1.0)
    delayed = bool(np.any(draws.delay))
    T = arm.torque_bounds[:, None]
    tau = np.zeros((2, B))
    queued = np.zeros((2, B))
    full = np.full(B, Ts)
    min_margin = np.full((2, B), np.inf)
    min_step = np.zeros((2, B), dtype=np.int64)
    last_out = np.full(B, -1, dtype=np.int64)
    rec = {k: np.empty((steps, 2, B)) for k in ("q", "u", "tau")} if record else {}
    q_d = ctrl.q_d[:, None]
    qm = np.zeros((2, B))
    mo = _MotionTracker(B, Ts, steps, tail) if tail else None
    for k in range(steps):
        dt = full
        if draws.jitter is not None:
            late = draws.jitter[k]
            x = arm.advance(x, tau, late)
            dt = Ts - late
        qm = np.stack(x[:2])
        if quant_q:
            qm = np.where(enc > 0, np.round(qm / enc_div) * enc_div, qm)
        u = ctrl.step(qm, None if draws.missed is None else ~draws.missed[k])
        if mo is not None:
            mo.add(k, qm, u)
        uq = np.where(lsb > 0, np.trunc(u / lsb_div) * lsb_div, u) if quant_u else u
        if delayed:
            act = np.where(draws.delay, queued, uq)
            queued = uq
        else:
            act = uq
        tau = np.clip(act, -T, T)
        margin = T - np.abs(u)
        worse = margin < min_margin
        min_margin = np.where(worse, margin, min_margin)
        min_step = np.where(worse, k, min_step)
        out = np.any(np.abs(qm - q_d) > band_rad, axis=0)
        last_out = np.where(out, k, last_out)
        if record:
            rec["q"][k], rec["u"][k], rec["tau"][k] = qm, u, tau
        x = arm.advance(x, tau, dt)
    finite = np.all(np.isfinite(np.stack(x)), axis=0) & np.all(np.isfinite(min_margin), axis=0)
    return BatchResult(
        min_margin,
        min_step,
        last_out,
        qm - q_d,
        finite,
        rec.get("q"),
        rec.get("u"),
        rec.get("tau"),
        mo.result() if mo is not None else None,
    )


class _MotionTracker:
    """:class:`Motion` sample by sample, without keeping the run."""

    def __init__(self, size: int, period_s: float, steps: int, tail: int) -> None:
        z = np.zeros((2, size))
        self.Ts, self.tail_from, self.tail = period_s, steps - tail, tail
        self.speed, self.u = z.copy(), z.copy()
        self.lo, self.hi = np.full((2, size), np.inf), np.full((2, size), -np.inf)
        self.t_lo, self.t_hi = self.lo.copy(), self.hi.copy()
        self.prev, self.last = z.copy(), z.copy()
        self.rev = np.zeros((2, size), dtype=np.int64)

    def add(self, k: int, q: Arr, u: Arr) -> None:
        if k:
            self.speed = np.maximum(self.speed, np.abs(q - self.prev) / self.Ts)
        self.lo, self.hi = np.minimum(self.lo, q), np.maximum(self.hi, q)
        self.u = np.maximum(self.u, np.abs(u))
        if k >= self.tail_from:
            self.t_lo, self.t_hi = np.minimum(self.t_lo, q), np.maximum(self.t_hi, q)
            if k > self.tail_from:
                row = np.sign(q - self.prev)
                moving = row != 0
                self.rev += moving & (self.last != 0) & (row != self.last)
                self.last = np.where(moving, row, self.last)
        self.prev = q.copy()

    def result(self) -> Motion:
        return Motion(
            self.speed, self.lo, self.hi, self.u, self.t_hi - self.t_lo, self.rev, self.tail
        )
