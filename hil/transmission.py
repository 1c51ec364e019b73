"""Transmissions: joint space at the loop, motor space at the wire, in one place.

As ros2_control's ``SimpleTransmission``, per joint: a reduction ``ratio`` (motor
turns per joint turn), a ``direction`` (±1), an ``offset`` (the joint angle where
the motor reads zero) and, for drives that take current, a ``torque_constant``::

    q_joint = direction · q_motor / ratio + offset
    τ_motor = direction · τ_joint / ratio          (ideal: no friction, efficiency 1)
    i_motor = τ_motor / torque_constant            (when the drive takes current)

A motor whose position wraps (a single-turn encoder, or a protocol's ±P range such
as the MIT protocol's ±12.5 rad) is unwrapped into multi-turn motor angle
before the ratio (``motor_wrap_rad``). ``T_i``, ``τ_max``, soft limits, the
controller and the log stay in joint space.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from .config import Vec, require

#: Gear ratios a real transmission has (a belt that speeds up ... a cascade of stages):
#: beyond them a typo, and the positions and torques scaled by it overflow the wire fields.
RATIO_MIN, RATIO_MAX = 1e-3, 1e4


@dataclass(frozen=True)
class TransmissionConfig:
    """The ``[transmission]`` table; each key one entry per joint, empty: identity."""

    ratio: Vec = ()
    direction: tuple[int, ...] = ()
    offset_deg: Vec = ()
    torque_constant: Vec = ()  # N m per A at the motor; 0: the drive takes torque
    motor_wrap_rad: Vec = ()  # the motor reads within ±this and wraps (0: no wrap)
    #: The directions were measured against the arm (``hil calibrate`` writes true). Until
    #: then the host cannot tell a joint from its mirror image, and its soft limits hold
    #: for both signs (:func:`hil.safety.sign_proof_limits`).
    directions_verified: bool = False

    def __post_init__(self) -> None:
        require(
            all(RATIO_MIN <= r <= RATIO_MAX for r in self.ratio),
            f"transmission.ratio must be in [{RATIO_MIN:g}, {RATIO_MAX:g}] (motor turns per "
            "joint turn)",
        )
        require(
            all(d in (1, -1) for d in self.direction), "transmission.direction entries: 1 or -1"
        )
        require(
            all(k >= 0 for k in self.torque_constant),
            "transmission.torque_constant must be >= 0 (0: the drive takes torque)",
        )
        require(
            all(w >= 0 for w in self.motor_wrap_rad), "transmission.motor_wrap_rad must be >= 0"
        )

    @property
    def identity(self) -> bool:
        return (
            all(r == 1 for r in self.ratio)
            and all(d == 1 for d in self.direction)
            and all(o == 0 for o in self.offset_deg)
            and all(k == 0 for k in self.torque_constant)
            and all(w == 0 for w in self.motor_wrap_rad)
        )

    def check(self, n: int) -> str:
        """'' if every given key has ``n`` entries, else what is wrong."""
        for name in ("ratio", "direction", "offset_deg", "torque_constant", "motor_wrap_rad"):
            v = getattr(self, name)
            if v and len(v) != n:
                return f"transmission.{name} must have {n} entries (one per joint), got {len(v)}"
        return ""


class Transmission:
    """Per-joint conversions in plain floats (they run every cycle for every joint)."""

    def __init__(self, cfg: TransmissionConfig, n: int) -> None:
        def vec(v: Sequence[float], default: float) -> list[float]:
            return [float(x) for x in v] if v else [default] * n

        self.n = n
        self.ratio = vec(cfg.ratio, 1.0)
        self.direction = vec(cfg.direction, 1.0)
        self.offset = [math.radians(o) for o in vec(cfg.offset_deg, 0.0)]
        self.kt = vec(cfg.torque_constant, 0.0)
        self.wrap = vec(cfg.motor_wrap_rad, 0.0)
        #: what a joint torque is multiplied by for its drive's command, per joint
        self.command_factor = [
            d / r / (k if k else 1.0) for d, r, k in zip(self.direction, self.ratio, self.kt)
        ]
        # the per-cycle forms' shortcuts: no motor wraps (no unwrapping), nothing to convert
        self.linear = not any(self.wrap)
        self.identity = self.linear and all(
            r == 1.0 and d == 1.0 and o == 0.0 and f == 1.0
            for r, d, o, f in zip(self.ratio, self.direction, self.offset, self.command_factor)
        )
        self._turns = [0] * n  # wraps counted per joint (unwrapping)
        self._last: list[float | None] = [None] * n

    # ------------------------------------------------------------------ host side
    def joint_position(self, j: int, motor: float) -> float:
        """Joint angle from the motor's reading (unwrapped when the motor wraps)."""
        w = self.wrap[j]
        if w:
            last = self._last[j]
            if last is not None:
                step = motor - last
                if step > w:
                    self._turns[j] -= 1
                elif step < -w:
                    self._turns[j] += 1
            self._last[j] = motor
            motor += self._turns[j] * 2.0 * w
        return self.direction[j] * motor / self.ratio[j] + self.offset[j]

    def joint_positions_into(
        self, q: list[float], pairs: Sequence[tuple[int, int]], motor: Sequence[float]
    ) -> None:
        """:meth:`joint_position` of ``motor[i]`` into ``q[j]`` for each ``(i, j)`` of
        ``pairs``: one drive group's readings, every cycle."""
        if self.identity:
            for i, j in pairs:
                q[j] = motor[i]
        elif self.linear:
            d, r, off = self.direction, self.ratio, self.offset
            for i, j in pairs:
                q[j] = d[j] * motor[i] / r[j] + off[j]
        else:
            for i, j in pairs:
                q[j] = self.joint_position(j, motor[i])

    def joint_velocity(self, j: int, motor: float) -> float:
        """Joint velocity from the motor's (rad/s): ``d · v_m / r``."""
        return self.direction[j] * motor / self.ratio[j]

    def joint_torque_measured(self, j: int, motor: float) -> float:
        """Joint torque from a torque the motor reports (N m at the motor, not current):
        ``d · r · τ_m``, the inverse of ``τ_m = d · τ_j / r``."""
        return self.direction[j] * self.ratio[j] * motor

    def motor_command(self, j: int, tau_joint: float) -> float:
        """What the drive is sent for joint torque ``tau_joint`` (torque, or current)."""
        return tau_joint * self.command_factor[j]

    def motor_commands_into(
        self, out: list[float], pairs: Sequence[tuple[int, int]], tau: Sequence[float]
    ) -> None:
        """:meth:`motor_command` of ``tau[j]`` into ``out[i]`` for each ``(i, j)`` of
        ``pairs``: one drive group's set-points, every cycle."""
        if self.identity:
            for i, j in pairs:
                out[i] = tau[j]
        else:
            f = self.command_factor
            for i, j in pairs:
                out[i] = tau[j] * f[j]

    def motor_limit(self, j: int, tau_joint: float) -> float:
        """A joint-space torque bound in the drive's units (for its own limit)."""
        return abs(self.motor_command(j, tau_joint))

    # ------------------------------------------------------------------ simulated motor side
    def motor_position(self, j: int, q_joint: float) -> float:
        """What the motor's encoder reads at joint angle ``q_joint`` (wrapped if it wraps)."""
        m = (q_joint - self.offset[j]) * self.ratio[j] * self.direction[j]
        w = self.wrap[j]
        if w:
            m = (m + w) % (2.0 * w) - w
        return m

    def joint_torque(self, j: int, command: float) -> float:
        """The joint torque a drive's command produces (inverse of :meth:`motor_command`)."""
        return command / self.command_factor[j]
