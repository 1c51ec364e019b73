"""The simulator's own tables: ``[sim]`` of a run config and ``[robot.plant]`` of a robot.

The host never needs them: a real rig's config has neither, and ``hil`` hands
them to the installed simulator (``hil.simulators``) to validate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hil.config import MAX_SPEED_DEG_S, Vec, all_positive, require, same_length

MAX_G = 100.0  # m/s^2: a plant on any planet, or on a centrifuge
#: Integration steps per period: more is no more accurate than RK4 already is, only slower
#: (a 1e8 once hung a one-second lockstep demo).
MAX_SUBSTEPS = 1000
MAX_START_DEG = 3600.0  # a start pose of ten turns at most


def _check_substeps(n: int) -> None:
    require(1 <= n <= MAX_SUBSTEPS, f"substeps must be in [1, {MAX_SUBSTEPS}]")


@dataclass(frozen=True)
class PlantParams:
    """The physical arm, used only by the simulator (Reyes & Kelly 2001).

    Friction, when ``coulomb_enabled``: Coulomb level ``coulomb`` while sliding and a
    static level ``static_friction`` (default: the Coulomb level) that a joint at rest,
    ``|q̇| < coulomb_velocity_scale``, must be pushed beyond to break away (Karnopp).
    """

    m1: float
    l1: float
    lc1: float
    I1: float
    m2: float
    lc2: float
    I2: float
    g: float
    viscous: Vec
    coulomb: Vec
    coulomb_enabled: bool = False
    coulomb_velocity_scale: float = 0.01
    static_friction: Vec | None = None
    substeps: int = 2
    encoder_counts_per_rev: int = 0

    def __post_init__(self) -> None:
        same_length(2, viscous=self.viscous, coulomb=self.coulomb)
        all_positive(
            masses_and_inertias=(self.m1, self.m2, self.I1, self.I2),
            lengths=(self.l1, self.lc1, self.lc2),
        )
        require(0 <= self.g <= MAX_G, f"g must be in [0, {MAX_G:g}] m/s^2 (Earth: 9.81)")
        require(all(v >= 0 for v in self.viscous), "viscous must be >= 0 (friction takes energy)")
        _check_substeps(self.substeps)
        require(self.encoder_counts_per_rev >= 0, "encoder_counts_per_rev must be >= 0 (0 = off)")
        require(self.coulomb_velocity_scale > 0, "coulomb_velocity_scale must be positive")
        require(all(c >= 0 for c in self.coulomb), "coulomb must be >= 0")
        if self.static_friction is not None:
            same_length(2, static_friction=self.static_friction)
            require(
                all(s >= c for s, c in zip(self.static_friction, self.coulomb)),
                "static_friction must be >= coulomb (the level to break away from rest)",
            )

    @property
    def static_level(self) -> Vec:
        return self.coulomb if self.static_friction is None else self.static_friction


@dataclass(frozen=True)
class SimConfig:
    """The simulated drive node (``hil sim``, or in-process for ``hil demo``)."""

    time_mode: Literal["realtime", "lockstep"] = "realtime"
    q0_deg: Vec = ()  # empty: every joint at 0
    dq0_deg_s: Vec = ()  # the start velocity; empty: at rest
    # Periods between the SYNC a set-point answers and the one from which the default
    # protocol's drives apply it: 0 on receipt (the zero-order hold from the sample), 1
    # from the next SYNC (a one-period actuation delay, as `hil certify` draws it).
    actuation_delay_periods: int = 0
    watchdog_timeout_s: float = 0.02
    heartbeat_period_s: float = 0.1
    silence_timeout_s: float = 1.0
    # When a simulated CiA 402 drive acts on a synchronous RPDO (transmission type 0-240):
    # "next_sync" as CiA 301 v4.2 (PDO) specifies (the torque of cycle k from SYNC k+1: one
    # period of delay), or "on_receipt", which no real drive does (the CAN-free closed loop's
    # zero-order hold at the sampling instant). Here, not in [cia402]: it is the simulator's
    # choice, and [cia402] is what the host writes to real drives.
    rpdo_actuation: Literal["next_sync", "on_receipt"] = "next_sync"
    # The simulated arm's own transmission direction per joint (±1); empty: the run's
    # [transmission].direction. Another sign than the host's is a miscommissioned
    # direction the host does not know of (docs/faults.md, a wrong transmission sign).
    direction: tuple[int, ...] = ()
    # Each simulated drive's torque sign against its own encoder (±1; empty: all 1): -1 is
    # a drive whose torque is reversed (say its motor phases swapped), which no
    # [transmission] fixes: the loop pushes that joint away (docs/faults.md).
    torque_direction: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        for key in ("direction", "torque_direction"):
            require(all(d in (1, -1) for d in getattr(self, key)), f"sim.{key} entries: 1 or -1")
        require(
            all(abs(q) <= MAX_START_DEG for q in self.q0_deg),
            f"sim.q0_deg entries must be within ±{MAX_START_DEG:g} deg",
        )
        require(
            all(abs(v) <= MAX_SPEED_DEG_S for v in self.dq0_deg_s),
            f"sim.dq0_deg_s entries must be within ±{MAX_SPEED_DEG_S:g} deg/s (10 rev/s)",
        )
        require(self.watchdog_timeout_s > 0, "watchdog_timeout_s must be positive")
        require(
            self.actuation_delay_periods in (0, 1),
            "actuation_delay_periods must be 0 (on receipt) or 1 (from the next SYNC)",
        )
        require(self.heartbeat_period_s > 0, "heartbeat_period_s must be positive")
        require(self.silence_timeout_s > 0, "silence_timeout_s must be positive")


@dataclass(frozen=True)
class UrdfPlantParams:
    """``[robot.plant]`` of a ``urdf`` robot: the arm itself is the URDF's (inertials,
    joint damping as viscous friction, ``<dynamics friction>`` as the Coulomb level).

    Outside the URDF's position limits a joint meets an end stop, a spring
    ``end_stop_stiffness`` (N m/rad) with damping ``end_stop_damping`` (N m s/rad);
    ``substeps`` must keep RK4 stable on it (``sqrt(k/H_ii) · T_s/substeps`` ≲ 2).
    """

    substeps: int = 4
    coulomb_enabled: bool = False
    coulomb_velocity_scale: float = 0.01
    static_friction: Vec | None = None
    end_stop_stiffness: float = 1e4
    end_stop_damping: float = 50.0
    encoder_counts_per_rev: int = 0

    def __post_init__(self) -> None:
        _check_substeps(self.substeps)
        require(self.encoder_counts_per_rev >= 0, "encoder_counts_per_rev must be >= 0 (0 = off)")
        require(self.coulomb_velocity_scale > 0, "coulomb_velocity_scale must be positive")
        require(self.end_stop_stiffness >= 0, "end_stop_stiffness must be >= 0")
        require(self.end_stop_damping >= 0, "end_stop_damping must be >= 0")
