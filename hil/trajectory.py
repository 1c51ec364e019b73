"""A run's per-cycle signals as arrays, and the summary the paper's claims are checked on.

Both the CAN-free experiment and log replay produce a :class:`Trajectory`, so
the summary (`hil paper`, `hil replay`) is computed by one function; its settling is
:mod:`hil.settling`'s, which the run summary uses too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .record import LoopState
from .settling import SettleTracker


@dataclass
class Trajectory:
    """Per-sample signals, row ``k`` at ``t[k] = k T_s``; angles in rad, torques in N m."""

    controller: str
    period_s: float
    t: np.ndarray
    q: np.ndarray
    q_d: np.ndarray
    u: np.ndarray
    tau: np.ndarray
    theta_hat: np.ndarray
    phi_c: np.ndarray
    q_c: np.ndarray
    vartheta: np.ndarray
    torque_bounds: tuple[float, ...]
    meta: dict[str, Any] = field(default_factory=dict)
    #: Per row, the loop's state (a :class:`~hil.record.LoopState` value; -1: unknown) and
    #: whether some joint's feedback was stale, as a run's record carries them; None: a
    #: simulation, every row RUNNING on fresh feedback.
    state: np.ndarray | None = None
    stale: np.ndarray | None = None

    @property
    def q_err(self) -> np.ndarray:
        return self.q - self.q_d

    @classmethod
    def allocate(
        cls,
        controller: str,
        period_s: float,
        steps: int,
        n: int,
        p: int,
        torque_bounds: tuple[float, ...],
    ) -> Trajectory:
        z = np.zeros
        return cls(
            controller=controller,
            period_s=period_s,
            t=np.arange(steps) * period_s,
            q=z((steps, n)),
            q_d=z((steps, n)),
            u=z((steps, n)),
            tau=z((steps, n)),
            theta_hat=z((steps, p)),
            phi_c=z((steps, p)),
            q_c=z((steps, n)),
            vartheta=z((steps, n)),
            torque_bounds=torque_bounds,
        )


def settle_time(
    t: np.ndarray,
    err: np.ndarray,
    band: float,
    state: np.ndarray | None = None,
    stale: np.ndarray | None = None,
) -> float | None:
    """When the samples settled into ``|err_i| <= band`` (:mod:`hil.settling`'s definition,
    the run summary's); None if never. ``state``/``stale`` as :class:`Trajectory`'s."""
    return settle_tracker(t, err, band, state, stale).settle_time_s


_STATES = {int(s): s for s in LoopState}


def settle_tracker(
    t: np.ndarray,
    err: np.ndarray,
    band: float,
    state: np.ndarray | None = None,
    stale: np.ndarray | None = None,
) -> SettleTracker:
    """The samples fed, in order, to a :class:`~hil.settling.SettleTracker` (as the loop
    feeds its cycles), ``err`` as the positions against a target of zero."""
    tr = SettleTracker(band)
    e = np.asarray(err, dtype=float)
    zero = [0.0] * (e.shape[1] if e.ndim == 2 else 0)
    st = [LoopState.RUNNING] * len(t) if state is None else [_STATES.get(int(v)) for v in state]
    fresh = [True] * len(t) if stale is None else [not bool(v) for v in stale]
    for k, tk in enumerate(np.asarray(t, dtype=float).tolist()):
        tr.update(tk, e[k].tolist(), zero, st[k], fresh[k])
    return tr


def trajectory_settling(traj: Trajectory, settle_band_deg: float = 1.0) -> SettleTracker:
    """A trajectory's settling, as the loop that recorded it tracked it."""
    return settle_tracker(traj.t, traj.q_err, math.radians(settle_band_deg), traj.state, traj.stale)


def summarize(traj: Trajectory, settle_band_deg: float = 1.0) -> dict[str, Any]:
    """The figures `hil paper` and `hil replay` report (keys are a contract)."""
    bounds = np.asarray(traj.torque_bounds)
    err = traj.q_err
    st = trajectory_settling(traj, settle_band_deg).settle_time_s
    n_samples = len(traj.t)
    return {
        "settle_time_s": st,
        "final_error_deg": [float(math.degrees(v)) for v in err[-1]] if n_samples else [],
        "max_abs_u": [float(v) for v in np.max(np.abs(traj.u), axis=0)] if n_samples else [],
        "torque_bounds": [float(v) for v in bounds],
        "clamp_events": int(np.count_nonzero(np.any(np.abs(traj.u) > bounds, axis=1))),
        "theta_hat_final": [float(v) for v in traj.theta_hat[-1]] if n_samples else [],
        "duration_s": float(n_samples * traj.period_s),
    }


def format_table(summaries: dict[str, dict[str, Any]]) -> str:
    """A readable table of several summaries, one row per controller (or run label)."""
    w = max([10, *map(len, summaries)])
    head = (
        f"{'controller':<{w}} {'settle [s]':>10} {'final err [deg]':>18} {'max|u| [N m]':>17} "
        f"{'bounds T':>12} {'clamps':>6} {'theta_hat final':>18}"
    )
    lines = [head, "-" * len(head)]
    for name, s in summaries.items():
        st = "never" if s["settle_time_s"] is None else f"{s['settle_time_s']:.3f}"
        fe = ", ".join(f"{v:+.3f}" for v in s["final_error_deg"])
        mu = ", ".join(f"{v:.2f}" for v in s["max_abs_u"])
        tb = ", ".join(f"{v:g}" for v in s["torque_bounds"])
        th = ", ".join(f"{v:.3f}" for v in s["theta_hat_final"])
        lines.append(
            f"{name:<{w}} {st:>10} {fe:>18} {mu:>17} {tb:>12} {s['clamp_events']:>6} {th:>18}"
        )
    return "\n".join(lines)
