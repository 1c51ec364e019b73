"""``hil tune``: SP-SDc-ga gains proposed for a robot, each bounded by a named condition.

The order follows the conditions' dependencies. ``M_a`` first, from (3a): a factor above
the known bound of θ (with a floor for parameters whose bound is 0: a centred link's
first moment, which (3a) still needs strictly positive). Then (3b): ``B^Ma_gi = Σ_j B_Gij
M_aj`` must stay below ``T_i``, or no gains exist and the robot is refused. (5) splits the
rest, ``T_i − B^Ma_gi``, between ``M_Pi`` and ``M_Di`` with a margin. ``K_P`` sets a
bandwidth on the largest inertia the joint sees (``max_q H_ii``, sampled; ``μ_M`` when the
model cannot tell), and at least ``M_P`` over a 2° linear zone; ``A`` keeps the filter
(6a) at a tenth of Euler's edge at the period, ``B = A/4`` (the paper's ratio) and
``K_D`` damps that bandwidth critically through the dirty derivative (``K_D B/A ≈
2 sqrt(K_P H_ii)``). ``ε`` is the paper's 3 unless the adaptation loop's discrete-time
condition needs it lower (kept at a fifth of its edge);
with ``strict``, ``ε = 0.9 ε_M`` so that (8) holds as well (often very slow adaptation:
no simulated trial then, below).

Then the rig: the regulation condition of :mod:`hil.regulation` at the period and the
loop timing the rig's drive profiles declare (``--delay``, or the run config's). Where
it does not hold, or the proposal does not settle from the rig's start in a simulated
run within ``safety.max_speed_deg_s``, the P bandwidth is lowered and ``ε`` halved
(:func:`for_the_rig`); the comments say what bounded each gain, or the proposal is
refused naming the limit that stops it.
The proposal is checked by the same check ``hil check`` runs before it is written.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .config import RobotConfig
from .controllers.spsdc_ga import SpsdcGaGains
from .discrete import EDGE, adaptation_rate
from .errors import TuningError
from .model import RobotModel, make_model
from .regulation import Timing
from .tuning import TuningReport, check, check_spsdc_ga

M_A_FACTOR = 1.1  # M_a = 1.1 × the θ bound, (3a)
M_A_FLOOR = 0.02  # of the largest bound, for parameters bounded by 0
SHARE_5 = 0.9  # of T − B^Ma_g given to M_P + M_D, (5)
BANDWIDTH = 10.0  # rad/s of the P loop on the largest inertia, at least
P_LINEAR_DEG = 2.0  # s_P(K_P q̄) saturates beyond this error, at most
FILTER_USE = 0.1  # T_s A σ'_D as a fraction of Euler's edge 2
ADAPT_USE = 0.2  # T_s λ_max of the adaptation loop as a fraction of the edge
#: The P bandwidth's factors tried, most aggressive first (then: refused).
BANDWIDTHS = (1.0, 0.8, 0.64, 0.5, 0.4, 0.3, 0.2, 0.14, 0.1, 0.07, 0.05)
MAX_HALVINGS = 6  # of epsilon, at most (then: refused)
MAX_TRIALS = 8  # simulated runs of candidates the condition accepts, at most
#: M_P and M_D as fractions of their share of (5), tried while every candidate is too fast.
TORQUE_SHARES = (1.0, 0.7, 0.5, 0.35)
TRIAL_S = 10.0  # s, each


@dataclass(frozen=True)
class Proposal:
    gains: SpsdcGaGains
    why: dict[str, str]  # per gain: the condition that bounded it
    report: TuningReport

    def toml(self, robot_name: str) -> str:
        g = self.gains
        out = [
            f"# SP-SDc-ga for {robot_name}, proposed by hil tune; each gain's comment names the",
            "# condition that bounded it. Checked by the same certificate as hil check.",
            "[controller]",
            'kind = "spsdc-ga"',
        ]
        for key in ("K_P", "K_D", "A", "B", "Gamma", "M_P", "M_D", "M_a"):
            vals = ", ".join(f"{v:.6g}" for v in getattr(g, key))
            out.append(f"{key} = [{vals}]  # {self.why[key]}")
        out.append(f"epsilon = {g.epsilon:.6g}  # {self.why['epsilon']}")
        out += [f"L_a_fraction = {g.L_a_fraction:g}", 'sat_P = "sat"', 'sat_D = "sat"',
                'sat_a = "lintanh"']  # fmt: skip
        return "\n".join(out) + "\n"


def _inertia_diag(model: RobotModel) -> tuple[list[float], str]:
    chain = getattr(model, "chain", None)
    p1 = model.property1
    if chain is None:
        assert p1 is not None
        return [p1.mu_M] * model.n, "mu_M"
    from .bounds import sample_points

    pts, _ = sample_points(model.joint_ranges, 500)
    diag = np.max([np.diag(chain.inertia(np.array(q))) for q in pts], axis=0)
    return [float(v) for v in diag], "max_q H_ii (500 sampled q)"


def propose(
    robot: RobotConfig,
    period_s: float,
    q_d: Sequence[float] | None,
    strict: bool = False,
    timing: Timing | None = None,
    rig: RigRun | None = None,
) -> Proposal:
    """Gains for ``robot`` at ``period_s`` (and ``q_d``: the target-dependent conditions)
    on a rig with ``timing`` (None: no delay, the CAN-free loop's), simulated from
    ``rig``'s start within its speed limit where the robot has a plant."""
    model = make_model(robot)
    bound = robot.theta_bound
    floor = M_A_FLOOR * max(bound)
    M_a = tuple(max(M_A_FACTOR * b, floor) for b in bound)
    bg = model.gravity_bound(M_a)
    for i, (name, b, t) in enumerate(zip(robot.joints, bg, robot.torque_bounds)):
        if not b < t:
            raise TuningError(
                f"joint {i + 1} ({name}): T_{i + 1} = {t:g} N m cannot cover the gravity bound"
                f" B^Ma_g{i + 1} = {b:.4g} N m ((3b), with M_a = {M_A_FACTOR:g} x the theta"
                f" bound, {robot.theta_bound_source}): no SP-SDc-ga gains exist; stronger"
                " actuators or a tighter bound of theta"
            )
    head = [t - b for t, b in zip(robot.torque_bounds, bg)]
    M_P = tuple(0.5 * SHARE_5 * h for h in head)
    M_D = M_P
    H, h_src = _inertia_diag(model)
    lin = math.radians(P_LINEAR_DEG)
    K_P = tuple(max(h * BANDWIDTH**2, mp / lin) for h, mp in zip(H, M_P))
    a = FILTER_USE * EDGE / period_s
    A = tuple(a for _ in H)
    B = tuple(a / 4.0 for _ in H)
    K_D = tuple(2.0 * math.sqrt(kp * h) * 4.0 for kp, h in zip(K_P, H))
    gains = SpsdcGaGains(
        kind="spsdc-ga", K_P=K_P, K_D=K_D, A=A, B=B, Gamma=(1.0,) * robot.p, epsilon=3.0,
        M_P=M_P, M_D=M_D, M_a=M_a,
    )  # fmt: skip
    lam = adaptation_rate(model, gains, q_d) / gains.epsilon
    eps_disc = ADAPT_USE * EDGE / (period_s * lam) if lam > 0 else math.inf
    why_eps = "the paper's 3 (Remark 1); (8) eps < eps_M is only sufficient: see hil check"
    eps = 3.0
    if eps_disc < eps:
        eps = eps_disc
        why_eps = f"discrete time: adaptation loop T_s lambda_max = {ADAPT_USE:g} x edge {EDGE:g}"
    gains = replace(gains, epsilon=eps)
    report = check_spsdc_ga(robot, gains, period_s, q_d)
    if strict and report.epsilon_max is not None and report.epsilon_max < eps:
        gains = replace(gains, epsilon=0.9 * report.epsilon_max)
        why_eps = "(8): 0.9 eps_M, so that Proposition 1's sufficient condition holds"
        report = check_spsdc_ga(robot, gains, period_s, q_d)
    timing = timing or Timing.uniform(robot.n, 0, 0, "no drive profile: the CAN-free loop")
    # strict: (8)'s slow adaptation does not settle in a trial's 10 s, so none is run
    trial_rig = None if strict else rig
    gains, factor, halvings, trial, share = for_the_rig(
        robot, gains, period_s, q_d, timing, trial_rig
    )
    report = check(robot, gains, period_s, q_d, timing)
    rig_note = ""
    if factor < 1.0:
        rig_note = (
            f"; lowered to {factor:.3g} x that bandwidth for regulation at T_s ="
            f" {period_s * 1e3:g} ms, {timing.text()}"
        )
    speed_note = ""
    if share < 1.0:
        speed_note = (
            f"; lowered to {share:g} x that for the rig's max_speed_deg_s ="
            f" {rig.max_speed_deg_s if rig else 0:g} (the saturated torque accelerates the arm)"
        )
    if trial is not None:
        rig_note += (
            f"; simulated from the rig's start: within 1 deg in {TRIAL_S:g} s (final"
            f" {trial.final_deg:.2g} deg), peak speed {trial.peak_speed_deg_s:.0f} deg/s"
        )
    if halvings:
        why_eps = (
            f"{why_eps}; halved {halvings} x for regulation at T_s = {period_s * 1e3:g} ms"
            " (the adaptation loop)"
        )
    why = {
        "M_a": f"(3a): {M_A_FACTOR:g} x the theta bound ({robot.theta_bound_source}), at least"
        f" {M_A_FLOOR:g} x its largest entry",
        "M_P": f"(5): M_P + M_D = {SHARE_5:g} (T - B^Ma_g), split evenly{speed_note}",
        "M_D": f"(5): M_P + M_D = {SHARE_5:g} (T - B^Ma_g), split evenly{speed_note}",
        "K_P": ", ".join(
            f"joint {i + 1}: {'linear zone' if zone else 'bandwidth'}"
            for i, zone in enumerate(mp / lin > h * BANDWIDTH**2 for h, mp in zip(H, M_P))
        )
        + f" (the larger of M_P over a {P_LINEAR_DEG:g} deg linear zone of s_P and a"
        f" {BANDWIDTH:g} rad/s bandwidth on {h_src}){rig_note}",
        "A": f"discrete time (6a): T_s A sigma'_D = {FILTER_USE:g} x Euler's edge {EDGE:g}",
        "B": "A/4, the paper's ratio (section 5)",
        "K_D": "critical damping of the P loop through the dirty derivative, K_D B/A ="
        f" 2 sqrt(K_P H_ii){rig_note}",
        "Gamma": "1 per parameter (theta in N m); epsilon sets the rate",
        "epsilon": why_eps,
    }
    return Proposal(gains, why, report)


@dataclass(frozen=True)
class RigRun:
    """What a proposal is simulated against: the rig's start pose [rad] and speed limit."""

    q0: tuple[float, ...]
    max_speed_deg_s: float


@dataclass(frozen=True)
class Trial:
    settled: bool
    final_deg: float
    swing_deg: float
    peak_speed_deg_s: float


def simulate(
    robot: RobotConfig,
    gains: SpsdcGaGains,
    period_s: float,
    q_d: Sequence[float],
    timing: Timing,
    rig: RigRun,
) -> Trial:
    """The CAN-free closed loop for :data:`TRIAL_S` from the rig's start, with its delay:
    settled when every joint ends within 1° and swings ≤ 0.2° over the last 2 s."""
    from .controllers import make_controller
    from .experiment import closed_loop
    from .plugins import load_simulator

    ctrl = make_controller(make_model(robot), gains, period_s, q_d)
    plant = load_simulator().make_plant(robot)
    steps = round(TRIAL_S / period_s)
    delay = max(timing.total)
    tr = closed_loop(ctrl, plant, rig.q0, steps, robot.torque_bounds, actuation_delay=delay)
    err = np.degrees(tr.q - np.asarray(q_d))
    tail = err[-round(2.0 / period_s) :]
    final = float(np.abs(err[-1]).max())
    swing = float((tail.max(axis=0) - tail.min(axis=0)).max())
    speed = float(np.degrees(np.abs(np.diff(tr.q, axis=0)).max()) / period_s)
    return Trial(final <= 1.0 and swing <= 0.2, final, swing, speed)


class TooFast(TuningError):
    """Every candidate the regulation condition accepts moves faster than the rig allows."""


def for_the_rig(
    robot: RobotConfig,
    gains: SpsdcGaGains,
    period_s: float,
    q_d: Sequence[float] | None,
    timing: Timing,
    rig: RigRun | None,
) -> tuple[SpsdcGaGains, float, int, Trial | None, float]:
    """:func:`candidates_for_the_rig`, with ``M_P`` and ``M_D`` lowered by
    :data:`TORQUE_SHARES` (factor returned) while every candidate is too fast for
    ``safety.max_speed_deg_s``: the saturated torque is what accelerates a light arm."""
    for share in TORQUE_SHARES:
        g = replace(
            gains, M_P=tuple(m * share for m in gains.M_P), M_D=tuple(m * share for m in gains.M_D)
        )
        try:
            return (*candidates_for_the_rig(robot, g, period_s, q_d, timing, rig), share)
        except TooFast as exc:
            last = exc
    raise TuningError(
        f"{last} (with M_P and M_D down to {TORQUE_SHARES[-1]:g} of their share of (5)):"
        " raise safety.max_speed_deg_s if the arm may move that fast"
    )


def candidates_for_the_rig(
    robot: RobotConfig,
    gains: SpsdcGaGains,
    period_s: float,
    q_d: Sequence[float] | None,
    timing: Timing,
    rig: RigRun | None,
) -> tuple[SpsdcGaGains, float, int, Trial | None]:
    """The most aggressive of the candidates — the P bandwidth by :data:`BANDWIDTHS`
    (``K_P`` by its square, ``K_D`` with it), ``ε`` halved up to :data:`MAX_HALVINGS`
    times — that the regulation condition accepts at the rig's timing and, where the robot
    has a simulated plant and a target, that settles from the rig's start within the
    rig's speed limit (at most :data:`MAX_TRIALS` simulations); refused, naming the limit
    that stops it, when none does."""
    sim = rig if rig is not None and q_d is not None and robot.plant is not None else None
    trials: list[tuple[float, int, Trial]] = []
    first_refusal = ""
    for f in BANDWIDTHS:
        simulated_here = 0
        for h in range(MAX_HALVINGS + 1):
            g = replace(
                gains,
                K_P=tuple(k * f * f for k in gains.K_P),
                K_D=tuple(k * f for k in gains.K_D),
                epsilon=gains.epsilon / 2**h,
            )
            try:
                check(robot, g, period_s, q_d, timing)
            except TuningError as exc:
                if not str(exc).startswith("regulation:"):
                    raise
                first_refusal = first_refusal or str(exc)
                continue
            if sim is None:
                return g, f, h, None
            assert q_d is not None
            trial = simulate(robot, g, period_s, q_d, timing, sim)
            if trial.settled and trial.peak_speed_deg_s < sim.max_speed_deg_s:
                return g, f, h, trial
            trials.append((f, h, trial))
            simulated_here += 1
            if len(trials) >= MAX_TRIALS or simulated_here == 2:
                break  # one slower adaptation tried on a run that does not settle: next f
        if len(trials) >= MAX_TRIALS:
            break
    at = f"T_s = {period_s * 1e3:g} ms, {timing.text()}"
    if not trials:
        raise TuningError(
            f"hil tune: no SP-SDc-ga gains regulate at {at}, down to {BANDWIDTHS[-1]:g} x the"
            f" bandwidth and eps / {2**MAX_HALVINGS} ({first_refusal}): sample faster"
        )
    assert sim is not None
    fast = [t for _, _, t in trials if t.peak_speed_deg_s >= sim.max_speed_deg_s]
    best = min(trials, key=lambda c: c[2].final_deg + c[2].swing_deg)[2]
    if fast and len(fast) == len(trials):
        raise TooFast(
            f"hil tune: at {at}, every candidate moves faster than safety.max_speed_deg_s ="
            f" {sim.max_speed_deg_s:g} (at least {min(t.peak_speed_deg_s for t in fast):.0f}"
            " deg/s)"
        )
    raise TuningError(
        f"hil tune: at {at}, none settles within 1 deg in {TRIAL_S:g} s from the start"
        f" (best: final {best.final_deg:.3g} deg, swing {best.swing_deg:.3g} deg over the last"
        " 2 s): sample faster or shorten the delay"
    )
