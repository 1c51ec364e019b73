"""The ``[certify]`` table and the draws it states, one seeded stream per run.

Run ``r`` of a campaign draws from ``SeedSequence(seed).spawn(...)[r]`` (the child with
spawn key ``(r,)``), always the same values in the same order, and its late and missed
samples from :class:`hil.sample_faults.SampleFaults` of ``(seed, r)``: a run is the same
whichever chunk, worker or chunk size computes it, a worst case can be drawn again
alone, and its replay over CAN draws the same samples late and missed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..config import Experiment, Mat, RigLimits, Vec, read_toml, require
from ..errors import ConfigError
from ..loaders import load_experiment
from ..sample_faults import SampleFaults

Range = tuple[float, ...]


def _range(name: str, r: Range, lo: float | None = None, hi: float | None = None) -> None:
    require(len(r) != 0, f"certify.{name} is an empty range: give [low, high]")
    require(len(r) == 2, f"certify.{name} must be [low, high], got {list(r)}")
    require(r[0] <= r[1], f"certify.{name} = {list(r)} is inverted: low must be <= high")
    if lo is not None:
        require(r[0] >= lo, f"certify.{name} = {list(r)} must not go below {lo:g}")
    if hi is not None:
        require(r[1] <= hi, f"certify.{name} = {list(r)} must not go above {hi:g}")


@dataclass(frozen=True)
class CertifySection:
    """What a campaign draws, uniformly, each run independently.

    Scales multiply the robot's ``[robot.plant]`` values (masses ``m1, m2``; lengths
    ``l1, lc1, lc2``; inertias ``I1, I2``; viscous and Coulomb friction), each parameter
    drawn on its own; the static level is ``stiction_ratio`` times the drawn Coulomb
    level. ``q0_deg`` is one ``[low, high]`` per joint (default: the robot's joint ranges,
    else ±180°), ``q̇(0)`` is within ``±dq0_max_deg_s``, ``q_c(0)`` and ``φ_c(0)`` within
    their ranges. ``encoder_counts`` (0: exact) and ``torque_lsb_Nm`` (0: none) are choices.
    A sample is ``jitter_s`` late at most (uniform per period), missed with probability
    ``missed_sample_p``; ``delay`` "on" adds a one-period delay to every run, "both" to
    half of them (drawn). A run has converged when it stays within
    ``experiment.settle_band_deg`` over at least its last ``converged_for_s`` (a run
    merely passing through the band at the end has not); ``settle_by_s`` is the time the
    share within the band is reported at. ``duration_s`` (0: the experiment's or run's)
    is each run's length, ``--duration`` overriding it: the verdict fails any run that has
    not converged by then.
    """

    controllers: tuple[str, ...] = ()  # of the experiment; empty: all
    mass_scale: Range = (1.0, 1.0)
    length_scale: Range = (1.0, 1.0)
    inertia_scale: Range = (1.0, 1.0)
    viscous_scale: Range = (1.0, 1.0)
    coulomb_scale: Range = (0.0, 0.0)
    stiction_ratio: Range = (1.0, 1.0)
    q0_deg: Mat | None = None
    dq0_max_deg_s: float = 0.0
    q_c0: Range = (0.0, 0.0)
    phi_c0: Range = (0.0, 0.0)
    encoder_counts: tuple[int, ...] = (0,)
    torque_lsb_Nm: Vec = (0.0,)
    jitter_s: float = 0.0
    missed_sample_p: float = 0.0
    delay: Literal["off", "on", "both"] = "off"
    settle_by_s: float = 2.0
    converged_for_s: float = 0.5
    worst_cases: int = 3
    duration_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("mass_scale", "length_scale", "inertia_scale", "viscous_scale"):
            _range(name, getattr(self, name))
            require(getattr(self, name)[0] > 0, f"certify.{name} must be positive")
        _range("coulomb_scale", self.coulomb_scale, lo=0.0)
        _range("stiction_ratio", self.stiction_ratio, lo=1.0)
        _range("q_c0", self.q_c0)
        _range("phi_c0", self.phi_c0)
        for i, r in enumerate(self.q0_deg or ()):
            _range(f"q0_deg[{i}]", r)
        require(self.dq0_max_deg_s >= 0, "certify.dq0_max_deg_s must be >= 0")
        require(len(self.encoder_counts) > 0, "certify.encoder_counts is empty: give [0] for exact")
        require(all(c >= 0 for c in self.encoder_counts), "certify.encoder_counts must be >= 0")
        require(len(self.torque_lsb_Nm) > 0, "certify.torque_lsb_Nm is empty: give [0.0] for none")
        require(all(v >= 0 for v in self.torque_lsb_Nm), "certify.torque_lsb_Nm must be >= 0")
        require(self.jitter_s >= 0, "certify.jitter_s must be >= 0")
        require(0 <= self.missed_sample_p < 1, "certify.missed_sample_p must be in [0, 1)")
        require(self.settle_by_s > 0, "certify.settle_by_s must be positive")
        require(self.converged_for_s >= 0, "certify.converged_for_s must be >= 0")
        require(self.worst_cases >= 0, "certify.worst_cases must be >= 0")
        require(
            math.isfinite(self.duration_s) and self.duration_s >= 0,
            "certify.duration_s must be >= 0 (0: the experiment's)",
        )


def load_certify(path: object) -> tuple[Experiment, CertifySection]:
    """An experiment config with a ``[certify]`` table, or a run config with or without
    one (its controller, target, start pose and duration, 10 s when it has none; unless
    the table says otherwise, its wire's encoder and torque steps, and the one-period
    delay its drive profiles declare, always), validated whole."""
    from ..config import load_section

    p = Path(str(path))
    data = read_toml(p)
    table = data.get("certify")
    if "experiment" in data:
        if table is None:
            raise ConfigError(f"{p}: missing table [certify] (the ranges a campaign draws from)")
        exp = load_experiment(p, allow=frozenset({"certify"}))
    elif "run" in data:
        exp, table = _of_run(p, table)
    else:
        raise ConfigError(
            f"{p}: hil certify needs an experiment config ([experiment] table) or a run "
            "config ([run] table)"
        )
    spec = load_section(CertifySection, table, p, "certify")
    try:
        validate(exp, spec)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
    return exp, spec


def _of_run(p: Path, table: dict[str, object] | None) -> tuple[Experiment, dict[str, object]]:
    from ..runconfig import load_run_config

    cfg = load_run_config(p)
    table = dict(table or {})
    wire = cfg.sections.get("protocol")
    if wire is not None:  # the default protocol's steps, as its worst cases replay them
        table.setdefault("encoder_counts", [wire.counts_per_rev])
        table.setdefault("torque_lsb_Nm", [wire.torque_lsb])
    timing = cfg.loop_timing()
    # the rig's profiles declare a period of delay: so do its runs, always
    if max(timing.total) > 0 and table.setdefault("delay", "on") != "on":
        raise ConfigError(
            f"{p}: certify.delay = {table['delay']!r} would model less delay than the rig"
            f' has ({timing.text()}): leave it out or set "on"'
        )
    exp = Experiment(
        path=p,
        robot=cfg.robot,
        controllers={cfg.gains.kind: cfg.gains},
        q_d=cfg.q_d,
        q0=cfg.q0,
        duration_s=cfg.run.duration_s or 10.0,
        period_s=cfg.run.period_s,
        settle_band_deg=1.0,
        files=cfg.files,
        limits=RigLimits(
            cfg.safety.tau_max,
            cfg.safety.soft_limits_deg,
            cfg.safety.max_speed_deg_s,
            cfg.drive_torque_limits(),
        ),
    )
    return exp, table


#: The ``[certify]`` keys that scale the 2-DOF arm's ``[robot.plant]`` (and their "off").
PLANT_SCALES = {
    "mass_scale": (1.0, 1.0),
    "length_scale": (1.0, 1.0),
    "inertia_scale": (1.0, 1.0),
    "viscous_scale": (1.0, 1.0),
    "coulomb_scale": (0.0, 0.0),
    "stiction_ratio": (1.0, 1.0),
}


def validate(exp: Experiment, spec: CertifySection) -> None:
    """What the table alone cannot check: against the robot, its plant and the period."""
    robot = exp.robot
    require(robot.plant is not None, "the robot has no [robot.plant]: nothing to simulate")
    if robot.model != "arm2dof":
        for key, off in PLANT_SCALES.items():
            require(
                getattr(spec, key) == off,
                f"certify.{key}: hil certify scales the 2-DOF arm's [robot.plant] only; a "
                f"{robot.model!r} robot's plant is its own (leave {key} out)",
            )
    unknown = [c for c in spec.controllers if c not in exp.controllers]
    require(
        not unknown,
        f"certify.controllers: {unknown[0] if unknown else ''!r} is not one of the "
        f"experiment's ({', '.join(exp.controllers)})",
    )
    if spec.q0_deg is not None:
        require(len(spec.q0_deg) == robot.n, f"certify.q0_deg needs {robot.n} [low, high] rows")
    require(
        spec.jitter_s < exp.period_s,
        f"certify.jitter_s = {spec.jitter_s:g} must be below the period {exp.period_s:g} s",
    )


def q0_ranges(exp: Experiment, spec: CertifySection) -> Mat:
    if spec.q0_deg is not None:
        return spec.q0_deg
    if exp.robot.joint_ranges_deg is not None:
        return exp.robot.joint_ranges_deg
    return ((-180.0, 180.0),) * exp.robot.n


@dataclass(frozen=True)
class Draw:
    """One run's draw, as plant, controller-state and sim values (and its timing faults)."""

    run: int
    plant: object  # PlantParams of firmware_sim
    q0_deg: Vec
    dq0_deg_s: Vec
    q_c0: Vec
    phi_c0: Vec
    encoder_counts: int
    torque_lsb: float
    delay: bool
    jitter: np.ndarray | None  # s per period
    missed: np.ndarray | None  # bool per period

    @property
    def replayable(self) -> bool:
        """What a run config on the default protocol can express exactly: all but exact
        positions or torques (the wire has a step)."""
        return self.encoder_counts > 0 and self.torque_lsb > 0

    def summary(self) -> dict[str, object]:
        """The draw for the report (the per-period faults by count and extent)."""
        plant = {
            k: v
            for k, v in dataclasses.asdict(self.plant).items()  # type: ignore[call-overload]
            if k not in ("g", "substeps", "encoder_counts_per_rev", "coulomb_velocity_scale")
        }
        return {
            "run": self.run,
            "plant": plant,
            "q0_deg": list(self.q0_deg),
            "dq0_deg_s": list(self.dq0_deg_s),
            "q_c0": list(self.q_c0),
            "phi_c0": list(self.phi_c0),
            "encoder_counts": self.encoder_counts,
            "torque_lsb_Nm": self.torque_lsb,
            "delay": self.delay,
            "max_jitter_s": 0.0 if self.jitter is None else float(self.jitter.max()),
            "missed_samples": 0 if self.missed is None else int(self.missed.sum()),
            "replayable": self.replayable,
        }


def _plant(exp: Experiment, spec: CertifySection, u: Callable[[Range], float]) -> object:
    """The 2-DOF arm's ``[robot.plant]`` scaled, each parameter drawn on its own."""
    base = exp.robot.plant
    coulomb = tuple(c * u(spec.coulomb_scale) for c in base.coulomb)
    return dataclasses.replace(
        base,
        m1=base.m1 * u(spec.mass_scale),
        m2=base.m2 * u(spec.mass_scale),
        l1=base.l1 * u(spec.length_scale),
        lc1=base.lc1 * u(spec.length_scale),
        lc2=base.lc2 * u(spec.length_scale),
        I1=base.I1 * u(spec.inertia_scale),
        I2=base.I2 * u(spec.inertia_scale),
        viscous=tuple(v * u(spec.viscous_scale) for v in base.viscous),
        coulomb=coulomb,
        static_friction=tuple(c * u(spec.stiction_ratio) for c in coulomb),
        coulomb_enabled=spec.coulomb_scale[1] > 0,
        encoder_counts_per_rev=0,  # the loop quantizes, as the wire does
    )


def draw(exp: Experiment, spec: CertifySection, seed: int, run: int, steps: int) -> Draw:
    """Run ``run``'s draw: the same values for the same ``(seed, run)`` wherever it runs."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(run,)))

    def u(r: Range) -> float:
        return float(rng.uniform(r[0], r[1]))

    plant = (
        _plant(exp, spec, u)
        if exp.robot.model == "arm2dof"
        else dataclasses.replace(exp.robot.plant, encoder_counts_per_rev=0)
    )
    q0 = tuple(u(r) for r in q0_ranges(exp, spec))
    lim = spec.dq0_max_deg_s
    dq0 = tuple(u((-lim, lim)) for _ in range(exp.robot.n))
    q_c0 = tuple(u(spec.q_c0) for _ in range(exp.robot.n))
    phi_c0 = tuple(u(spec.phi_c0) for _ in range(exp.robot.p))
    counts = int(spec.encoder_counts[int(rng.integers(len(spec.encoder_counts)))])
    lsb = float(spec.torque_lsb_Nm[int(rng.integers(len(spec.torque_lsb_Nm)))])
    late = bool(rng.random() < 0.5)
    delay = spec.delay == "on" or (spec.delay == "both" and late)
    timing = SampleFaults(seed, run, spec.jitter_s, spec.missed_sample_p)
    jitter, missed = timing.jitter_series(steps), timing.missed_series(steps)
    return Draw(run, plant, q0, dq0, q_c0, phi_c0, counts, lsb, delay, jitter, missed)


def theta_of(exp: Experiment, plant: object) -> tuple[float, ...]:
    """The drawn arm's true θ: the 2-DOF arm's by eq. 14 (``θ1 = (m1 lc1 + m2 l1) g``,
    ``θ2 = m2 lc2 g``), another robot's its own (its plant is not drawn)."""
    if exp.robot.model != "arm2dof":
        return tuple(exp.robot.theta)
    p = plant
    return (
        (p.m1 * p.lc1 + p.m2 * p.l1) * p.g,  # type: ignore[attr-defined]
        p.m2 * p.lc2 * p.g,  # type: ignore[attr-defined]
    )


def steps_of(duration_s: float, period_s: float) -> int:
    return math.ceil(duration_s / period_s - 1e-9)
