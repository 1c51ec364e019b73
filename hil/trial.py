"""The nominal run from the rig's start: what ``hil check`` and ``hil tune`` judge a move by.

The conditions of :mod:`hil.regulation` are necessary conditions for the loop at its
target; they cannot see the move there: the saturated transient, the adaptation winding
``θ̂`` to its bound ``M_a`` on the way and unwinding slowly, which of several limit cycles
the transient falls into, the speed and reach of the arm on the way (measured:
docs/regulation.md). A **trial** runs the move itself on the rig's model: the CAN-free
closed loop (:func:`hil.experiment.closed_loop`: the controller's own Euler steps at the
rig's period, the profile's actuation delay, the simulated arm of ``[robot.plant]`` or
the URDF) from the rig's start at rest to its target for the run's duration. It
**settles** when every joint ends within the band and swings by at most
:data:`SWING_DEG` over the last :data:`TAIL_S`; its peak speed (each period's step over
the period, as the rig's jump check measures) and reach are held to ``[safety]``.

A trial is the model's promise, not the rig's: the real arm differs from its model by
what ``hil certify`` draws (masses, friction, start, timing); the trial says the nominal
rig settles, moves below its speed limit and stays inside its soft limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .config import RobotConfig
    from .controllers.base import Gains

SWING_DEG = 0.2  # peak to peak over the tail, at most
TAIL_S = 2.0  # s: the tail the swing is judged over
#: The trial of a run with no end (``duration_s = 0``, until Ctrl-C): the campaign's runs.
OPEN_RUN_S = 12.0


@dataclass(frozen=True)
class Trial:
    settled: bool
    final_deg: float  # the largest joint's |error| at the end
    swing_deg: float  # the largest joint's peak to peak over the tail
    speeds: tuple[float, ...]  # each joint's peak, deg/s (a period's step over the period)
    #: The parameters whose θ̂ ends in s_a's saturated zone (beyond ``L_a``), 0-based: held
    #: near ``±M_a`` by the transient's wind-up of ``φ_c``, which unwinds only slowly.
    held: tuple[int, ...] = ()
    settle_s: float | None = None  # from when every joint stays within the band (None: never)
    reach_deg: tuple[tuple[float, float], ...] = ()  # each joint's lowest and highest, deg
    seconds: float = 0.0  # how long it ran
    theta_hat_end: tuple[float, ...] = ()  # the estimates at its end (() : none)

    @property
    def peak_speed_deg_s(self) -> float:
        return max(self.speeds)

    def end(self) -> str:
        """Its end: final error and swing, and the estimates held at a bound."""
        out = (
            f"final {self.final_deg:.3g} deg, swing {self.swing_deg:.3g} deg over the last"
            f" {TAIL_S:g} s"
        )
        if self.held:
            js = ", ".join(f"theta_hat_{j + 1}" for j in self.held)
            out += f", {js} held at the bound M_a by the transient's wind-up of phi_c"
        return out


def run(
    robot: RobotConfig,
    gains: Gains,
    period_s: float,
    q0: Sequence[float],
    q_d: Sequence[float],
    delay: int,
    seconds: float,
    band_deg: float,
    clamp: Sequence[float] | None = None,
) -> Trial:
    """The nominal closed loop for ``seconds`` from ``q0`` (rad) at rest, ``delay`` periods
    of actuation delay, the torques cut at ``clamp`` (the host's ``safety.tau_max``); its
    positions and estimates judged."""
    q, theta_hat = positions(robot, gains, period_s, q0, q_d, delay, seconds, clamp)
    return judged(q, theta_hat, gains, period_s, q_d, band_deg)


def positions(
    robot: RobotConfig,
    gains: Gains,
    period_s: float,
    q0: Sequence[float],
    q_d: Sequence[float],
    delay: int,
    seconds: float,
    clamp: Sequence[float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The run's positions and θ̂ (empty where the controller has none), one row a period."""
    from .controllers import make_controller
    from .experiment import closed_loop
    from .model import make_model
    from .plugins import load_simulator

    ctrl = make_controller(make_model(robot), gains, period_s, q_d)
    plant = load_simulator().make_plant(robot)
    steps = max(round(seconds / period_s), 1)
    tr = closed_loop(
        ctrl, plant, q0, steps, robot.torque_bounds, actuation_delay=delay, clamp=clamp
    )
    return np.asarray(tr.q), np.asarray(tr.theta_hat)


def judged(
    q: np.ndarray,
    theta_hat: np.ndarray,
    gains: Gains,
    period_s: float,
    q_d: Sequence[float],
    band_deg: float,
) -> Trial:
    seconds = len(q) * period_s
    if not np.isfinite(q).all():
        return Trial(False, math.inf, math.inf, (math.inf,) * q.shape[1], seconds=seconds)
    err = np.degrees(q - np.asarray(q_d))
    tail = err[-max(round(TAIL_S / period_s), 1) :]
    final = float(np.abs(err[-1]).max())
    swing = float((tail.max(axis=0) - tail.min(axis=0)).max())
    outside = np.flatnonzero(np.abs(err).max(axis=1) > band_deg)
    settle_s = None
    if final <= band_deg:
        settle_s = (int(outside[-1]) + 1) * period_s if outside.size else 0.0
    held: tuple[int, ...] = ()
    M_a = getattr(gains, "M_a", None)
    if M_a is not None and theta_hat.size:
        l_a = float(getattr(gains, "L_a_fraction", 1.0)) * np.asarray(M_a)
        held = tuple(int(j) for j in np.flatnonzero(np.abs(theta_hat[-1]) > l_a))
    deg = np.degrees(q)
    reach = tuple((float(lo), float(hi)) for lo, hi in zip(deg.min(axis=0), deg.max(axis=0)))
    return Trial(
        final <= band_deg and swing <= SWING_DEG,
        final,
        swing,
        speeds(q, period_s),
        held,
        settle_s,
        reach,
        seconds,
        tuple(float(v) for v in theta_hat[-1]) if theta_hat.size else (),
    )


def speeds(q: np.ndarray, period_s: float) -> tuple[float, ...]:
    """Each joint's peak of ``|Δq| / T_s``, deg/s (what the rig's jump check measures)."""
    if len(q) < 2:
        return (0.0,) * q.shape[1]
    v = np.degrees(np.abs(np.diff(q, axis=0)).max(axis=0)) / period_s
    return tuple(float(x) for x in v)


@dataclass(frozen=True)
class Move:
    """A trial of the rig's move and the limits it is judged by (``hil check``)."""

    trial: Trial
    band_deg: float
    q0_deg: tuple[float, ...]
    at: str  # the period and loop timing it ran at
    max_speed_deg_s: float | None = None  # the rig's ``[safety]``; None: no rig (experiment)
    soft_limits_deg: tuple[tuple[float, float], ...] | None = None
    #: A rig's move refuses; an experiment's (a comparison of controllers, no rig) warns.
    binding: bool = True

    def findings(self) -> list[str]:
        """What refuses the move: it does not settle, or it would trip the rig's
        ``[safety]`` (its jump check's speed, its soft limits); each a line naming the limit."""
        t = self.trial
        if not math.isfinite(t.final_deg):
            return [f"the simulated run diverges within {t.seconds:g} s"]
        out = []
        if not t.settled:
            out.append(
                f"the simulated arm does not settle within {self.band_deg:g} deg in the run's"
                f" {t.seconds:g} s: {t.end()}"
            )
        lim = self.max_speed_deg_s
        j = int(np.argmax(t.speeds))
        if lim is not None and t.speeds[j] >= lim:
            out.append(
                f"joint {j + 1} reaches {t.speeds[j]:.4g} deg/s on the way, at or above"
                f" safety.max_speed_deg_s = {lim:g}: the rig's jump check would latch"
                " POSITION_JUMP; lower that joint's M_P and M_D (hil tune does)"
            )
        for i, ((lo, hi), (a, b)) in enumerate(zip(self.soft_limits_deg or (), t.reach_deg)):
            if a < lo or b > hi:
                out.append(
                    f"joint {i + 1} reaches {a if a < lo else b:.4g} deg on the way, outside"
                    f" safety.soft_limits_deg [{lo:g}, {hi:g}]: the rig would latch SOFT_LIMIT"
                )
        return out

    def line(self) -> str:
        """What ``hil check`` prints of it."""
        t = self.trial
        q0 = ", ".join(f"{v:g}" for v in self.q0_deg)
        head = f"  move (simulated, {t.seconds:g} s from q0 = ({q0}) deg at {self.at}): "
        if not math.isfinite(t.final_deg):
            return head + "diverges"
        settle = (
            f"settles within {self.band_deg:g} deg at {t.settle_s:.3g} s"
            if t.settle_s is not None and t.settled
            else "does not settle"
        )
        j = int(np.argmax(t.speeds))
        speed = f"peak speed {t.speeds[j]:.4g} deg/s (joint {j + 1}"
        lim = self.max_speed_deg_s
        speed += f", limit {lim:g})" if lim is not None else ")"
        return f"{head}{settle}, {t.end()}; {speed}"


@dataclass(frozen=True)
class RigLimits:
    """What of a run config's ``[safety]`` the move is judged by and runs under."""

    max_speed_deg_s: float
    soft_limits_deg: tuple[tuple[float, float], ...]
    tau_max: tuple[float, ...]  # the host's clamp


def move(
    robot: RobotConfig,
    gains: Gains,
    period_s: float,
    q0: Sequence[float],
    q_d: Sequence[float],
    delay: int,
    seconds: float,
    band_deg: float,
    at: str,
    limits: RigLimits | None = None,
) -> Move | None:
    """The rig's move tried (None where the robot has no simulated plant: a real rig's
    robot file); ``limits``: the rig's, None for an experiment (reported, not refused)."""
    if robot.plant is None:
        return None
    clamp = limits.tau_max if limits is not None else None
    t = run(robot, gains, period_s, q0, q_d, delay, seconds or OPEN_RUN_S, band_deg, clamp)
    q0_deg = tuple(math.degrees(v) for v in q0)
    if limits is None:
        return Move(t, band_deg, q0_deg, at, binding=False)
    return Move(t, band_deg, q0_deg, at, limits.max_speed_deg_s, limits.soft_limits_deg)
