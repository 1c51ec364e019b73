# The kernels are untyped numba functions, in the scalar loop's own expressions.
# mypy: disable-error-code="no-untyped-def"
"""The batched closed loop compiled per sample with numba (optional: ``pip install numba``).

:func:`hil.batch.closed_loop` spends its time in numpy's per-call overhead and in the
friction steps every sample pays for when one needs them; here each sample runs the
scalar loop's own arithmetic (:mod:`firmware_sim.plant`, :mod:`firmware_sim.friction`,
the controllers), compiled, the samples spread over the cores. Same discretisation,
timing faults and figures as :func:`hil.batch.closed_loop` (without recording); tested
equal to it (``tests/test_batch.py``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .batch import ArmBatch, BatchController, BatchL00, BatchResult, BatchSk97, Draws, Motion
from .saturation import LinTanh, Sat, Tanh

SPSDC, L00K, SK97K = 0, 1, 2


@njit(cache=True)
def _sat(kind: int, m: float, lim: float, x: float) -> float:
    if kind == 0:
        return m if x > m else (-m if x < -m else x)
    if kind == 1:
        return m * math.tanh(x / m)
    tail = m - lim
    if x > lim:
        return min(m, lim + tail * math.tanh((x - lim) / tail))
    if x < -lim:
        return max(-m, -lim + tail * math.tanh((x + lim) / tail))
    return x


@njit(cache=True)
def _rhs(k, q1, q2, v1, v2, t1, t2):
    c2 = math.cos(q2)
    s12 = math.sin(q1 + q2)
    h = -k[5] * math.sin(q2)
    th2s = k[7] * s12
    r1 = t1 - (h * v2 * v1 + h * (v1 + v2) * v2) - k[8] * v1 - k[6] * math.sin(q1) - th2s
    r2 = t2 + h * v1 * v1 - k[9] * v2 - th2s
    return k[0] + k[1] * c2, k[2] + k[3] * c2, r1, r2


@njit(cache=True)
def _solve(a22, h11, h12, r1, r2, fon, st1, st2, ft1, ft2):
    if not fon:
        det = h11 * a22 - h12 * h12
        return (a22 * r1 - h12 * r2) / det, (h11 * r2 - h12 * r1) / det
    e1, e2 = r1 - ft1, r2 - ft2
    if st1 and st2:
        return 0.0, 0.0
    if st1:
        return 0.0, e2 / a22
    if st2:
        return e1 / h11, 0.0
    f = h12 / h11
    x2 = (e2 - f * e1) / (a22 - f * h12)
    return (e1 - h12 * x2) / h11, x2


@njit(cache=True)
def _accel(k, q1, q2, v1, v2, t1, t2, fon, st1, st2, ft1, ft2):
    h11, h12, r1, r2 = _rhs(k, q1, q2, v1, v2, t1, t2)
    return _solve(k[4], h11, h12, r1, r2, fon, st1, st2, ft1, ft2)


@njit(cache=True)
def _rk4(k, x, t1, t2, h, fon, st1, st2, ft1, ft2):
    q1, q2, v1, v2 = x
    a1, a2 = _accel(k, q1, q2, v1, v2, t1, t2, fon, st1, st2, ft1, ft2)
    w1, w2 = v1 + 0.5 * h * a1, v2 + 0.5 * h * a2
    b1, b2 = _accel(
        k, q1 + 0.5 * h * v1, q2 + 0.5 * h * v2, w1, w2, t1, t2, fon, st1, st2, ft1, ft2
    )
    x1, x2 = v1 + 0.5 * h * b1, v2 + 0.5 * h * b2
    c1, c2 = _accel(
        k, q1 + 0.5 * h * w1, q2 + 0.5 * h * w2, x1, x2, t1, t2, fon, st1, st2, ft1, ft2
    )
    y1, y2 = v1 + h * c1, v2 + h * c2
    d1, d2 = _accel(k, q1 + h * x1, q2 + h * x2, y1, y2, t1, t2, fon, st1, st2, ft1, ft2)
    return (
        q1 + h / 6.0 * (v1 + 2.0 * w1 + 2.0 * x1 + y1),
        q2 + h / 6.0 * (v2 + 2.0 * w2 + 2.0 * x2 + y2),
        v1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
        v2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
    )


@njit(cache=True)
def _advance(k, x, t1, t2, dt, substeps, fon, fr):
    band, c1, c2, s1, s2 = fr
    if not fon:
        h = dt / substeps
        for _ in range(substeps):
            x = _rk4(k, x, t1, t2, h, False, False, False, 0.0, 0.0)
        return x
    h_max = dt / substeps
    left = dt
    while left > 1e-12 * dt:
        h = min(h_max, left)
        q1, q2, v1, v2 = x
        h11, h12, r1, r2 = _rhs(k, q1, q2, v1, v2, t1, t2)
        # Karnopp.mode for two joints
        st1, st2 = abs(v1) < band, abs(v2) < band
        sl1 = 0.0 if (st1 or c1 == 0.0) else math.copysign(1.0, v1)
        sl2 = 0.0 if (st2 or c2 == 0.0) else math.copysign(1.0, v2)
        ft1, ft2 = c1 * sl1, c2 * sl2
        while True:
            a1, a2 = _solve(k[4], h11, h12, r1, r2, True, st1, st2, ft1, ft2)
            worst, kk, push = 1.0, -1, 0.0
            if st1:
                hold = r1 - (h11 * a1 + h12 * a2)
                if abs(hold) > s1:
                    ratio = abs(hold) / s1 if s1 else math.inf
                    if ratio >= worst:
                        worst, kk, push = ratio, 0, hold
            if st2:
                hold = r2 - (h12 * a1 + k[4] * a2)
                if abs(hold) > s2:
                    ratio = abs(hold) / s2 if s2 else math.inf
                    if ratio >= worst:
                        worst, kk, push = ratio, 1, hold
            if kk < 0:
                break
            if kk == 0:
                st1, ft1 = False, math.copysign(s1, push)
            else:
                st2, ft2 = False, math.copysign(s2, push)
        x0 = (q1, q2, 0.0 if st1 else v1, 0.0 if st2 else v2)
        end = _rk4(k, x0, t1, t2, h, True, st1, st2, ft1, ft2)
        frac = 1.0
        if sl1 and sl1 * end[2] < 0.0:
            frac = min(frac, x0[2] / (x0[2] - end[2]))
        if sl2 and sl2 * end[3] < 0.0:
            frac = min(frac, x0[3] / (x0[3] - end[3]))
        if frac < 1.0:
            h *= frac
            end = _rk4(k, x0, t1, t2, h, True, st1, st2, ft1, ft2)
        x = end
        left -= h
    return x


@njit(cache=True)
def _law(kind, g, q1, q2, qc, phi, qd, qs, u, qcn, phin):
    """One controller step: ``u`` and ``x_(k+1)`` (in place) from ``q`` and ``x_k``.

    ``g`` layouts: SP-SDc-ga K_P, K_D, B, Γ, qc_gain, phi_gain (2 each), then per joint
    (kind, M) of s_P, s_D and (kind, M, L) of s_a; L00 k_P k_D λ δ k α β η μ T_s Gd (4);
    SK97 K_P, K_D, A, B, M_P, M_D, θ_e (2 each), T_s.
    """
    e1, e2 = q1 - qd[0], q2 - qd[1]
    if kind == 0:
        s1, s12 = math.sin(q1), math.sin(q1 + q2)
        y1 = math.cos(qs[0]) - math.cos(q1)
        y2 = math.cos(qs[0] + qs[1]) - math.cos(q1 + q2)
        th1 = _sat(int(g[20]), g[21], g[22], phi[0] - g[6] * y1)
        th2 = _sat(int(g[23]), g[24], g[25], phi[1] - g[7] * y2)
        v1, v2 = qc[0] + g[4] * e1, qc[1] + g[5] * e2
        sp1 = _sat(int(g[12]), g[13], 0.0, g[0] * e1)
        sp2 = _sat(int(g[14]), g[15], 0.0, g[1] * e2)
        sd1 = _sat(int(g[16]), g[17], 0.0, g[2] * v1)
        sd2 = _sat(int(g[18]), g[19], 0.0, g[3] * v2)
        u[0] = -sp1 - sd1 + ((0.0 + s1 * th1) + s12 * th2)
        u[1] = -sp2 - sd2 + ((0.0 + 0.0 * th1) + s12 * th2)
        qcn[0] = qc[0] - g[8] * sd1
        qcn[1] = qc[1] - g[9] * sd2
        phin[0] = phi[0] - g[10] * ((0.0 + s1 * sp1) + 0.0 * sp2)
        phin[1] = phi[1] - g[11] * ((0.0 + s12 * sp1) + s12 * sp2)
    elif kind == 1:
        kP, kD, lam, dl, kk, al, be, et, mu, Ts = (
            g[0],
            g[1],
            g[2],
            g[3],
            g[4],
            g[5],
            g[6],
            g[7],
            g[8],
            g[9],
        )
        G00, G01, G10, G11 = g[10], g[11], g[12], g[13]
        th1 = phi[0] - be * ((0.0 + G00 * e1) + G10 * e2)
        th2 = phi[1] - be * ((0.0 + G01 * e1) + G11 * e2)
        v1, v2 = qc[0] + kk * e1, qc[1] + kk * e2
        tl1, tl2 = math.tanh(lam * e1), math.tanh(lam * e2)
        td1, td2 = math.tanh(dl * v1), math.tanh(dl * v2)
        u[0] = -kP * tl1 - kD * td1 + ((0.0 + G00 * th1) + G01 * th2)
        u[1] = -kP * tl2 - kD * td2 + ((0.0 + G10 * th1) + G11 * th2)
        qcn[0] = qc[0] - Ts * al * kk * v1
        qcn[1] = qc[1] - Ts * al * kk * v2
        w1, w2 = et * td1 - mu * tl1, et * td2 - mu * tl2
        phin[0] = phi[0] + Ts * be * ((0.0 + G00 * w1) + G10 * w2)
        phin[1] = phi[1] + Ts * be * ((0.0 + G01 * w1) + G11 * w2)
    else:
        s1, s12 = math.sin(q1), math.sin(q1 + q2)
        v1, v2 = qc[0] + g[6] * e1, qc[1] + g[7] * e2
        gc1 = (0.0 + s1 * g[12]) + s12 * g[13]
        gc2 = (0.0 + 0.0 * g[12]) + s12 * g[13]
        u[0] = -_sat(0, g[8], 0.0, g[0] * e1) - _sat(0, g[10], 0.0, g[2] * v1) + gc1
        u[1] = -_sat(0, g[9], 0.0, g[1] * e2) - _sat(0, g[11], 0.0, g[3] * v2) + gc2
        qcn[0] = qc[0] - g[14] * g[4] * v1
        qcn[1] = qc[1] - g[14] * g[5] * v2
        phin[0], phin[1] = phi[0], phi[1]


@njit(cache=True, parallel=True)
def _run(kind, g, qd, qs, Ts, kk, substeps, band, coul, stat, T, q0, dq0, qc0, phic0, enc, lsb,
         delay, jitter, missed, steps, band_rad, tail):  # fmt: skip
    B = q0.shape[1]
    min_m = np.full((2, B), np.inf)
    min_s = np.zeros((2, B), dtype=np.int64)
    last = np.full(B, -1, dtype=np.int64)
    ferr = np.zeros((2, B))
    # hil.batch.Motion, sample by sample as its _MotionTracker does: peak |Δq|/T_s, the
    # range of q, peak |u|; over the last ``tail`` steps the range and the reversals
    speed, upk = np.zeros((2, B)), np.zeros((2, B))
    lo, hi = np.full((2, B), np.inf), np.full((2, B), -np.inf)
    tlo, thi = np.full((2, B), np.inf), np.full((2, B), -np.inf)
    rev = np.zeros((2, B), dtype=np.int64)
    tail_from = steps - tail
    for b in prange(B):
        k = kk[:, b]
        fon = band[b] > 0.0
        fr = (band[b], coul[0, b], coul[1, b], stat[0, b], stat[1, b])
        x = (q0[0, b], q0[1, b], dq0[0, b], dq0[1, b])
        t1 = t2 = 0.0
        w1 = w2 = 0.0
        qc = np.array([qc0[0, b], qc0[1, b]])
        phi = np.array([phic0[0, b], phic0[1, b]])
        qcn, phin = qc.copy(), phi.copy()
        u = np.zeros(2)
        step = 2.0 * math.pi / enc[b] if enc[b] > 0 else 0.0
        m1 = m2 = 0.0
        p1 = p2 = 0.0  # the previous sample's measured q
        s1 = s2 = 0.0  # the sign of the last motion in the tail
        for n in range(steps):
            late = jitter[n, b] if jitter.shape[0] else 0.0
            if late > 0.0:
                x = _advance(k, x, t1, t2, late, substeps, fon, fr)
            m1, m2 = x[0], x[1]
            if step > 0.0:
                m1, m2 = np.rint(m1 / step) * step, np.rint(m2 / step) * step
            if not (missed.shape[0] and missed[n, b]):
                qc[0], qc[1], phi[0], phi[1] = qcn[0], qcn[1], phin[0], phin[1]
                _law(kind, g, m1, m2, qc, phi, qd, qs, u, qcn, phin)
            if tail > 0:
                if n:
                    speed[0, b] = max(speed[0, b], abs(m1 - p1) / Ts)
                    speed[1, b] = max(speed[1, b], abs(m2 - p2) / Ts)
                lo[0, b], hi[0, b] = min(lo[0, b], m1), max(hi[0, b], m1)
                lo[1, b], hi[1, b] = min(lo[1, b], m2), max(hi[1, b], m2)
                upk[0, b], upk[1, b] = max(upk[0, b], abs(u[0])), max(upk[1, b], abs(u[1]))
                if n >= tail_from:
                    tlo[0, b], thi[0, b] = min(tlo[0, b], m1), max(thi[0, b], m1)
                    tlo[1, b], thi[1, b] = min(tlo[1, b], m2), max(thi[1, b], m2)
                    if n > tail_from:
                        r1, r2 = np.sign(m1 - p1), np.sign(m2 - p2)
                        if r1 != 0.0:
                            if s1 != 0.0 and r1 != s1:
                                rev[0, b] += 1
                            s1 = r1
                        if r2 != 0.0:
                            if s2 != 0.0 and r2 != s2:
                                rev[1, b] += 1
                            s2 = r2
                p1, p2 = m1, m2
            a1, a2 = u[0], u[1]
            if lsb[b] > 0.0:
                a1, a2 = math.trunc(a1 / lsb[b]) * lsb[b], math.trunc(a2 / lsb[b]) * lsb[b]
            if delay[b]:
                a1, a2, w1, w2 = w1, w2, a1, a2
            t1 = T[0] if a1 > T[0] else (-T[0] if a1 < -T[0] else a1)
            t2 = T[1] if a2 > T[1] else (-T[1] if a2 < -T[1] else a2)
            g1, g2 = T[0] - abs(u[0]), T[1] - abs(u[1])
            if g1 < min_m[0, b]:
                min_m[0, b], min_s[0, b] = g1, n
            if g2 < min_m[1, b]:
                min_m[1, b], min_s[1, b] = g2, n
            if abs(m1 - qd[0]) > band_rad or abs(m2 - qd[1]) > band_rad:
                last[b] = n
            x = _advance(k, x, t1, t2, Ts - late, substeps, fon, fr)
        ferr[0, b], ferr[1, b] = m1 - qd[0], m2 - qd[1]
    return min_m, min_s, last, ferr, (speed, lo, hi, upk, thi - tlo, rev)


def _sat_code(s: object) -> tuple[float, float, float]:
    if isinstance(s, LinTanh):
        return 2.0, s.bound, s.linear
    if isinstance(s, Tanh):
        return 1.0, s.bound, 0.0
    if isinstance(s, Sat):
        return 0.0, s.bound, 0.0
    raise TypeError(f"no compiled form of {type(s).__name__}")


def _gains(bc: BatchController) -> tuple[int, np.ndarray]:
    c = bc.ctrl
    if isinstance(bc, BatchL00):
        g = c.gains  # type: ignore[attr-defined]
        Gd = c._Gd  # type: ignore[attr-defined]
        vals = [g.k_P, g.k_D, g.lam, g.delta, g.k, g.alpha, g.beta, g.eta, g.mu, c.period_s]
        return L00K, np.array([*vals, Gd[0][0], Gd[0][1], Gd[1][0], Gd[1][1]])
    if isinstance(bc, BatchSk97):
        g = c.gains  # type: ignore[attr-defined]
        th = c.theta_e  # type: ignore[attr-defined]
        return SK97K, np.array([*g.K_P, *g.K_D, *g.A, *g.B, *g.M_P, *g.M_D, *th, c.period_s])
    sp = [v for s in c.s_P for v in _sat_code(s)[:2]]  # type: ignore[attr-defined]
    sd = [v for s in c.s_D for v in _sat_code(s)[:2]]  # type: ignore[attr-defined]
    sa = [v for s in c.s_a for v in _sat_code(s)]  # type: ignore[attr-defined]
    head = [*c.K_P, *c.K_D, *c.B, *c.Gamma, *c._qc_gain, *c._phi_gain]  # type: ignore[attr-defined]
    return SPSDC, np.array(head + sp + sd + sa)


def closed_loop(
    ctrl: BatchController, arm: ArmBatch, draws: Draws, steps: int, band_rad: float, tail: int = 0
) -> BatchResult:
    """:func:`hil.batch.closed_loop` without recording, compiled; ``tail`` > 0: the
    :class:`hil.batch.Motion` figures too, as the numpy engine's."""
    kind, g = _gains(ctrl)
    B = ctrl.size
    none_f = np.zeros((0, B))
    min_m, min_s, last, ferr, mo = _run(
        kind,
        g,
        np.asarray(ctrl.q_d, dtype=float),
        np.asarray(ctrl.q_star, dtype=float),
        ctrl.ctrl.period_s,
        np.stack(arm.k),
        arm.substeps,
        arm.band,
        arm.coulomb,
        arm.static,
        arm.torque_bounds,
        np.asarray(draws.q0, dtype=float),
        np.asarray(draws.dq0, dtype=float),
        np.asarray(draws.q_c0, dtype=float),
        np.asarray(draws.phi_c0, dtype=float),
        np.asarray(draws.encoder_counts, dtype=np.int64),
        np.asarray(draws.torque_lsb, dtype=float),
        np.asarray(draws.delay, dtype=np.bool_),
        none_f if draws.jitter is None else np.ascontiguousarray(draws.jitter),
        np.zeros((0, B), dtype=np.bool_) if draws.missed is None else draws.missed,
        steps,
        band_rad,
        tail,
    )
    finite = np.all(np.isfinite(min_m), axis=0) & np.all(np.isfinite(ferr), axis=0)
    speed, lo, hi, upk, swing, rev = mo
    motion = Motion(speed, lo, hi, upk, swing, rev, tail) if tail else None
    return BatchResult(min_m, min_s, last, ferr, finite, motion=motion)
