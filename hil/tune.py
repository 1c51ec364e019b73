"""``hil tune``: SP-SDc-ga gains proposed for a robot, each bounded by a named condition.

The order follows the conditions' dependencies. ``M_a`` first, from (3a): a factor above
the known bound of θ (with a floor for parameters whose bound is 0: a centred link's
first moment, which (3a) still needs strictly positive). Then (3b): ``B^Ma_gi = Σ_j B_Gij
M_aj`` must stay below ``T_i``, or no gains exist and the robot is refused. (5) splits the
rest, ``T_i − B^Ma_gi``, between ``M_Pi`` and ``M_Di`` with a margin.

Then each joint's loop for **the rig**: its period and the loop timing its drive profiles
declare (``--delay``, or the run config's), over the inertia the joint takes (the range
:mod:`hil.regulation` judges: ``min 1/(H⁻¹)_ii … max H_ii`` from the model, Property 1
without one). A bandwidth ``ω`` on the joint's largest inertia gives ``K_P = h ω²``; the
dirty derivative's corner ``A`` is a multiple of ``ω`` (``B = A/4``, the paper's ratio)
and ``K_D`` damps the loop through it (``K_D B/A = 2 ζ sqrt(K_P h)``); of a few corners
and damping ratios, the one whose worst ρ over the inertia range is least, among those
that stay stable with the gains × and ÷ :data:`GAIN_MARGIN`. The top bandwidth is the
larger of :data:`BANDWIDTH` and the one that gives ``s_P`` a :data:`P_LINEAR_DEG` linear
zone (stiffness against what the adaptation has not yet learnt); each joint steps down
:data:`BANDWIDTHS` to the first that keeps the margin (:func:`joint_ladders`). ``ε`` is,
of :data:`EPSILONS` below the adaptation loop's discrete-time edge, the one whose whole
loop at the target converges fastest; with ``strict``, ``ε = 0.9 ε_M`` so that (8) holds
as well (often very slow adaptation: no simulated trial then).

Each candidate is checked by the check ``hil check`` runs (the regulation condition at
the rig's timing included) and, where the robot has a simulated plant and a target, run
for :data:`TRIAL_S` from the rig's start: it must settle within :data:`TRIAL_BAND_DEG`
below :data:`SPEED_USE` of ``safety.max_speed_deg_s``. Where none does, the joints step
down their ladders together; where every candidate is too fast, ``M_P`` and ``M_D`` of
the joints that are are lowered (:func:`search`). The comments say what bounded each
gain, or the proposal is refused naming the limit that stops it. Where no candidate
settles, the search runs once more with the filter's corner up to half Euler's edge and
``M_a`` :data:`SLOW_M_A_FACTOR` × the θ bound (:func:`search_stages`): at a slow period
the corner caps a light joint's stiffness.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .config import RobotConfig
from .controllers.spsdc_ga import SpsdcGaGains
from .discrete import EDGE, adaptation_rate
from .errors import TuningError
from .model import RobotModel, make_model
from .regulation import INERTIA_POINTS, JointLoop, Timing, inertia_range, joint_rho
from .trial import Trial, positions, speeds
from .trial import run as run_trial
from .tuning import TuningReport, check, check_spsdc_ga

M_A_FACTOR = 1.1  # M_a = 1.1 × the θ bound, (3a)
M_A_FLOOR = 0.02  # of the largest bound, for parameters bounded by 0
#: Where trials end with θ̂ held at a bound even with :func:`scaled_gamma`, that
#: parameter's ``M_a`` is raised this much (where (3b) still holds): more room below the
#: bound for the transient's wind-up, and a faster unwinding, ``∝ M_a − θ``.
M_A_RAISE = 2.0
SHARE_5 = 0.9  # of T − B^Ma_g given to M_P + M_D, (5)
BANDWIDTH = 10.0  # rad/s of the P loop on the joint's largest inertia, at most
#: The P bandwidth's factors tried, most aggressive first (then: refused).
BANDWIDTHS = (1.0, 0.8, 0.64, 0.5, 0.4, 0.3, 0.2, 0.14, 0.1, 0.07, 0.05)
#: The dirty derivative's corner ``A`` as multiples of the bandwidth, and the damping
#: ratios of the P loop through it, among which each joint's fastest is chosen.
FILTER_RATIOS = (2.0, 3.0, 5.0, 8.0)
DAMPINGS = (0.7, 1.0, 1.4)
FILTER_USE = 0.25  # T_s A σ'_D as a fraction of Euler's edge 2, at most
#: Where no candidate settles, tune searches again once with these: the filter's corner up
#: to half Euler's edge (its pole ``1 − T_s A`` still positive; at a slow period the corner
#: is what caps a light joint's stiffness: the UR5e's wrists' K_P at 10 ms go from 43,
#: 12.5, 6.6 to 168, 78, 30 N m/rad, and behind a period to 42, 50, 30, so the estimates
#: still held at their bounds move them less) and ``M_a`` = this x the θ bound, whose
#: larger ``B^Ma_g`` leaves a gravity-loaded joint a smaller M_P by (5) (the UR5e's
#: shoulder 25 N m for 30: its saturated s_P winds the other estimates up through ``G_2j``
#: as its arm tips over; measured: ``L_a`` 0.98 M_a instead of 0.9 changes nothing there).
SLOW_FILTER_USE = 0.5
SLOW_M_A_FACTOR = 1.25
GAIN_MARGIN = 1.5  # each joint loop stays stable with K_P, K_D × and ÷ this
ADAPT_USE = 0.2  # T_s λ_max of the adaptation loop as a fraction of the edge
#: The adaptation rates tried (the paper's 3 among them), below the discrete-time edge.
EPSILONS = (24.0, 12.0, 6.0, 3.0, 1.5, 0.75, 0.375, 0.1875, 0.09375, 0.046875)
P_LINEAR_DEG = 2.0  # s_P's linear zone on the largest inertia at the top bandwidth
MAX_TRIALS = 8  # simulated runs of candidates the condition accepts, at most, per M_P step
TRIAL_BUDGET = 24  # simulated runs in all (speed probes aside), at most (then: refused)
#: M_P and M_D are lowered from their share of (5), per joint, at most this many times:
#: where a joint moves too fast, by the square of the speed's excess (the saturated torque
#: accelerates the arm, and the speed it reaches over a distance goes as its square root);
#: where no candidate settles, every joint by :data:`SHARE_STEP`.
MAX_SHARE_STEPS = 8
SHARE_STEP = 0.7
SHARE_FLOOR = 0.02  # of (5)'s share, at least
#: A trial's peak speed must stay below this fraction of ``safety.max_speed_deg_s`` (a
#: start near the rig's, as ``hil certify`` draws it, moves further and faster); lowering
#: for speed aims at :data:`SPEED_AIM` of it.
SPEED_USE = 0.8
SPEED_AIM = 0.7
TRIAL_S = 10.0  # s, each
SPEED_PROBE_S = 1.0  # s: a trial's start, run first (the peak speed is reached early)
#: A trial settles within 0.9° of the rig's 1° band: the run through the CAN stack differs
#: by the wire's encoder and torque steps (measured: by 0.004° on the paper's arm).
TRIAL_BAND_DEG = 0.9


@dataclass(frozen=True)
class Proposal:
    gains: SpsdcGaGains
    why: dict[str, str]  # per gain: the condition that bounded it
    report: TuningReport
    at: str = ""  # the rig's period and loop timing it was tuned for

    def toml(self, robot_name: str, command: str = "hil tune") -> str:
        """The controller file; its header names ``command`` (what produced it) and the
        period and timing it was tuned for."""
        g = self.gains
        head = (
            f"SP-SDc-ga for {robot_name}, proposed by `{command}` for {self.at}. Each gain's"
            " comment names the condition that bounded it. Checked by the same certificate as"
            " hil check."
        )
        out = [
            *(
                f"# {ln}"
                for ln in textwrap.wrap(head, 88, break_long_words=False, break_on_hyphens=False)
            ),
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


def inertia_ranges(model: RobotModel) -> tuple[list[tuple[float, float]], str]:
    """Per joint the inertia it takes over its range, as :mod:`hil.regulation` judges it."""
    return inertia_range(model.dynamics(), model.n, model.joint_ranges, model.property1)


@dataclass(frozen=True)
class JointDesign:
    """One joint's loop for a bandwidth: ``K_P``, ``K_D``, ``A`` (``B = A/4``), what
    chose them, and the worst ρ over the joint's inertia range at the rig's timing."""

    K_P: float
    K_D: float
    A: float
    ratio: float  # A / bandwidth
    damping: float
    rho: float


def joint_design(
    omega: float,
    inertia: tuple[float, float],
    f: float,
    period_s: float,
    timing: Timing,
    filter_use: float = FILTER_USE,
) -> JointDesign | None:
    """The joint loop of bandwidth ``omega`` on the joint's largest inertia (``K_P = h
    ω²``, ``K_D B/A = 2 ζ sqrt(K_P h)``) whose worst ρ over the inertia range is least
    among :data:`FILTER_RATIOS` × :data:`DAMPINGS` (``T_s A`` at most ``filter_use`` ×
    Euler's edge), and that stays stable with its gains × and ÷ :data:`GAIN_MARGIN` there
    (None: no such loop at this bandwidth)."""
    lo, hi = inertia
    grid = np.geomspace(lo, hi, INERTIA_POINTS) if hi > lo else np.array([lo])
    k_p = hi * omega * omega
    best: JointDesign | None = None
    for ratio in FILTER_RATIOS:
        a = ratio * omega
        if period_s * a > filter_use * EDGE:
            continue
        for zeta in DAMPINGS:
            k_d = 2.0 * zeta * math.sqrt(k_p * hi) * 4.0

            def worst(s: float, k_d: float = k_d, a: float = a) -> float:
                loop = JointLoop(k_p * s, k_d * s, a, a / 4.0)
                return max(joint_rho(float(h), f, loop, period_s, timing) for h in grid)

            if worst(GAIN_MARGIN) >= 1.0 or worst(1.0 / GAIN_MARGIN) >= 1.0:
                continue
            rho = worst(1.0)
            if best is None or rho < best.rho:
                best = JointDesign(k_p, k_d, a, ratio, zeta, rho)
    return best


@dataclass(frozen=True)
class RigRun:
    """What a proposal is simulated against: the rig's start pose [rad], its ``[safety]``
    speed limit, soft limits and host clamp, and its run's duration (0: none)."""

    q0: tuple[float, ...]
    max_speed_deg_s: float
    soft_limits_deg: tuple[tuple[float, float], ...] = ()
    tau_max: tuple[float, ...] = ()
    duration_s: float = 0.0

    @property
    def trial_s(self) -> float:
        """:data:`TRIAL_S`, or the run's duration where it is shorter (``hil check`` tries
        the move for the run's duration)."""
        return min(TRIAL_S, self.duration_s) if self.duration_s > 0 else TRIAL_S


@dataclass(frozen=True)
class TuneTarget:
    """What the gains are for: the robot, the rig's period, target and loop timing, and
    (where the robot has a simulated plant) the rig's start and speed limit."""

    robot: RobotConfig
    period_s: float
    q_d: Sequence[float] | None
    timing: Timing
    rig: RigRun | None = None
    filter_use: float = FILTER_USE  # T_s A at most this x Euler's edge

    @property
    def at(self) -> str:
        return f"T_s = {self.period_s * 1e3:g} ms, {self.timing.text()}"


def simulate(target: TuneTarget, gains: SpsdcGaGains) -> Trial:
    """The CAN-free closed loop for :data:`TRIAL_S` from the rig's start, with its delay
    (:mod:`hil.trial`): settled when every joint ends within :data:`TRIAL_BAND_DEG` and
    swings ≤ 0.2° over the last 2 s. Its first :data:`SPEED_PROBE_S` run alone first: a
    candidate too fast there is not run on (its final error and swing are then ``inf``)."""
    rig = target.rig
    assert rig is not None and target.q_d is not None
    args = (target.robot, gains, target.period_s, rig.q0, target.q_d, max(target.timing.total))
    clamp = rig.tau_max or None
    probe, _ = positions(*args, min(SPEED_PROBE_S, rig.trial_s), clamp)
    fast = Trial(False, math.inf, math.inf, speeds(probe, target.period_s))
    if too_fast(target, fast):
        return fast
    return run_trial(*args, rig.trial_s, TRIAL_BAND_DEG, clamp)


@dataclass(frozen=True)
class Found:
    """The proposal's search result: gains and what bounded them."""

    gains: SpsdcGaGains
    bandwidths: tuple[float, ...]  # rad/s, per joint
    designs: tuple[JointDesign, ...]
    eps_why: str
    trial: Trial | None
    shares: tuple[float, ...] = ()  # per joint, of M_P, M_D's share of (5); () all 1
    gamma_scaled: bool = False  # Γ by :func:`scaled_gamma`, not 1 per parameter
    raised: tuple[int, ...] = ()  # the parameters whose M_a is raised M_A_RAISE times
    m_a_factor: float = M_A_FACTOR  # M_a over the θ bound, (3a)
    filter_use: float = FILTER_USE  # T_s A at most this x Euler's edge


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
    timing = timing or Timing.uniform(robot.n, 0, 0, "no drive profile: the CAN-free loop")
    # strict: (8)'s slow adaptation does not settle in a trial's 10 s, so none is run
    sim = rig if rig is not None and q_d is not None and robot.plant is not None else None
    target = TuneTarget(robot, period_s, q_d, timing, None if strict else sim)
    found = search_stages(target, model, strict)
    report = check(robot, found.gains, period_s, q_d, timing)
    return Proposal(found.gains, _why(target, model, found), report, target.at)


def search_stages(target: TuneTarget, model: RobotModel, strict: bool) -> Found:
    """:func:`search_adaptation`; where none settles, once more with
    :data:`SLOW_FILTER_USE` and :data:`SLOW_M_A_FACTOR` (where (3b) allows them)."""
    robot = target.robot
    try:
        return search_adaptation(target, model, adaptive_bound(robot, model), strict)
    except NotSettling as exc:
        first = exc
    slow = replace(target, filter_use=SLOW_FILTER_USE)
    tried = (
        f"nor with the filter's corner up to {SLOW_FILTER_USE:g} x Euler's edge and M_a ="
        f" {SLOW_M_A_FACTOR:g} x the theta bound"
    )
    try:
        M_a = adaptive_bound(robot, model, SLOW_M_A_FACTOR)
    except TuningError:
        raise NotSettling(f"{first}; not {tried[4:]}: (3b) fails with it", first.best) from None
    try:
        found = search_adaptation(slow, model, M_a, strict)
    except NotSettling as exc:
        raise NotSettling(f"{first}; {tried}: {exc}", exc.best) from None
    return replace(found, m_a_factor=SLOW_M_A_FACTOR, filter_use=SLOW_FILTER_USE)


def adaptive_bound(
    robot: RobotConfig, model: RobotModel, factor: float = M_A_FACTOR
) -> tuple[float, ...]:
    """``M_a`` by (3a), ``factor`` x the θ bound, refused where (3b) cannot hold: ``T_i``
    below the gravity bound."""
    bound = robot.theta_bound
    floor = M_A_FLOOR * max(bound)
    M_a = tuple(max(factor * b, floor) for b in bound)
    bg = model.gravity_bound(M_a)
    for i, (name, b, t) in enumerate(zip(robot.joints, bg, robot.torque_bounds)):
        if not b < t:
            raise TuningError(
                f"joint {i + 1} ({name}): T_{i + 1} = {t:g} N m cannot cover the gravity bound"
                f" B^Ma_g{i + 1} = {b:.4g} N m ((3b), with M_a = {factor:g} x the theta"
                f" bound, {robot.theta_bound_source}): no SP-SDc-ga gains exist; stronger"
                " actuators or a tighter bound of theta"
            )
    return M_a


def epsilons(
    target: TuneTarget, model: RobotModel, gains: SpsdcGaGains, strict: bool
) -> tuple[tuple[float, ...], str]:
    """The adaptation rates to try, largest first: :data:`EPSILONS` up to the adaptation
    loop's discrete-time edge (at :data:`ADAPT_USE` of it); with ``strict``, 0.9 ``ε_M``
    alone, so that (8) holds."""
    if strict:
        rep = check_spsdc_ga(target.robot, replace(gains, epsilon=1.0), target.period_s, target.q_d)
        if rep.epsilon_max is not None:
            return (0.9 * rep.epsilon_max,), (
                "(8): 0.9 eps_M, so that Proposition 1's sufficient condition holds"
            )
    lam = adaptation_rate(model, replace(gains, epsilon=1.0), target.q_d)
    edge = ADAPT_USE * EDGE / (target.period_s * lam) if lam > 0 else math.inf
    out = tuple(e for e in EPSILONS if e <= edge) or (edge,)
    return out, (
        f"of {EPSILONS[0]:g}..{EPSILONS[-1]:g} (below the adaptation loop's discrete-time"
        f" T_s lambda_max = {ADAPT_USE:g} x edge {EDGE:g}), the one whose whole loop at q_d"
        " converges fastest (hil check's slowest rate); (8) eps < eps_M is only sufficient"
    )


class NotSettling(TuningError):
    """No candidate the regulation condition accepts settles in its trial; ``best``: the
    one that comes closest."""

    def __init__(self, message: str, best: Trial) -> None:
        super().__init__(message)
        self.best = best


def scaled_gamma(M_a: Sequence[float]) -> tuple[float, ...]:
    """``Γ_j = M_aj / max M_a``: each parameter's adaptation in proportion to its bound.

    The transient's saturated error winds ``φ_cj`` up by ``ε Γ_j ∫(Gᵀ s_P)_j dt``, as much
    for a small parameter as for a large one; past ``L_a`` the estimate is held near its
    bound (``s_a``'s flat zone) and unwinds only at ``ε Γ_j (G²(M_a − θ))_j`` a second,
    tens of seconds for a small parameter. Scaled, every parameter winds up the same
    fraction of its bound, and the small ones, whose errors move the arm little, adapt
    slowly.
    """
    top = max(M_a)
    return tuple(m / top for m in M_a)


def shaped(
    robot: RobotConfig, model: RobotModel, M_a: Sequence[float], Gamma: Sequence[float]
) -> SpsdcGaGains:
    """The gains' bounds for ``M_a``: ``M_P = M_D``, of (5)'s share of what (3b) leaves
    (the loop's gains are the search's: placeholders)."""
    head = [t - b for t, b in zip(robot.torque_bounds, model.gravity_bound(M_a))]
    M_P = tuple(0.5 * SHARE_5 * h for h in head)
    one = (1.0,) * robot.n
    return SpsdcGaGains(
        kind="spsdc-ga", K_P=one, K_D=one, A=one, B=one, Gamma=tuple(Gamma), epsilon=3.0,
        M_P=M_P, M_D=M_P, M_a=tuple(M_a),
    )  # fmt: skip


def search_adaptation(
    target: TuneTarget, model: RobotModel, M_a: Sequence[float], strict: bool
) -> Found:
    """:func:`search` with ``Γ = 1`` per parameter; then, while no candidate settles and
    the best ends with a θ̂ held at its bound, with :func:`scaled_gamma`, and with the held
    parameters' ``M_a`` raised :data:`M_A_RAISE` times where (3b) allows (a floor too: the
    room below it lets a centred link's estimate return to 0); refused, naming what held,
    when none settles."""
    robot = target.robot
    try:
        return search(target, model, shaped(robot, model, M_a, (1.0,) * robot.p), strict)
    except NotSettling as exc:
        if not exc.best.held:
            raise
        first = exc
    try:
        found = search(target, model, shaped(robot, model, M_a, scaled_gamma(M_a)), strict)
        return replace(found, gamma_scaled=True)
    except NotSettling as exc:
        held = tuple(sorted({*first.best.held, *exc.best.held}))
        tried = "Gamma_j = M_aj / max M_a"
        last = exc
    raised = tuple(m * M_A_RAISE if j in held else m for j, m in enumerate(M_a))
    gravity = model.gravity_bound(raised)
    if held and all(b < t for b, t in zip(gravity, robot.torque_bounds)):
        names = ", ".join(f"theta_{j + 1}" for j in held)
        tried += f", nor with M_a of {names} raised {M_A_RAISE:g}x"
        try:
            gains = shaped(robot, model, raised, scaled_gamma(raised))
            return replace(search(target, model, gains, strict), gamma_scaled=True, raised=held)
        except NotSettling as exc:
            last = exc
    raise NotSettling(f"{first}; nor with {tried} (best: {closest(last.best)})", last.best)


class TooFast(TuningError):
    """Every candidate the regulation condition accepts moves faster than the rig allows;
    ``speeds``: each joint's peak, deg/s, in the slowest of them."""

    def __init__(self, message: str, speeds: Sequence[float]) -> None:
        super().__init__(message)
        self.speeds = tuple(speeds)


def search(target: TuneTarget, model: RobotModel, base: SpsdcGaGains, strict: bool) -> Found:
    """:func:`candidates`, with ``M_P`` and ``M_D`` lowered per joint (see
    :data:`MAX_SHARE_STEPS`) while every candidate is too fast for
    ``safety.max_speed_deg_s`` or none settles."""
    shares = [1.0] * target.robot.n
    budget = [TRIAL_BUDGET]
    for _ in range(MAX_SHARE_STEPS):
        g = replace(
            base,
            M_P=tuple(m * s for m, s in zip(base.M_P, shares)),
            M_D=tuple(m * s for m, s in zip(base.M_D, shares)),
        )
        try:
            return replace(candidates(target, model, g, strict, budget), shares=tuple(shares))
        except TooFast as exc:
            last: TuningError = exc
            assert target.rig is not None
            aim = SPEED_AIM * target.rig.max_speed_deg_s
            shares = [
                s * min(SHARE_STEP, (aim / v) ** 2)
                if v >= SPEED_USE * target.rig.max_speed_deg_s
                else s
                for s, v in zip(shares, exc.speeds)
            ]
        except NotSettling as exc:
            last = exc
            shares = [s * SHARE_STEP for s in shares]
        if min(shares) < SHARE_FLOOR or budget[0] <= 0:
            break
    low = ", ".join(f"{s:.2g}" for s in shares)
    if isinstance(last, TooFast):
        raise TuningError(
            f"{last} (with M_P and M_D lowered to ({low}) of their share of (5)): raise"
            " safety.max_speed_deg_s if the arm may move that fast"
        )
    assert isinstance(last, NotSettling)
    raise NotSettling(
        f"{last} (also with M_P and M_D lowered to ({low}) of their share of (5))", last.best
    )


def joint_ladders(
    target: TuneTarget, model: RobotModel, M_P: Sequence[float]
) -> list[list[tuple[float, JointDesign]]]:
    """Per joint, ``(factor, design)`` for the factors of :data:`BANDWIDTHS` whose
    :func:`joint_design` keeps the gain margin, of a top bandwidth that is the larger of
    :data:`BANDWIDTH` and the one giving ``s_P`` a :data:`P_LINEAR_DEG` linear zone on
    the largest inertia (stiffness against what the adaptation has not yet learnt)."""
    ranges, _ = inertia_ranges(model)
    dyn = model.dynamics()
    if dyn is not None:
        viscous = dyn.viscous
    else:  # the least damping Property 1 allows (regulation judges it so)
        assert model.property1 is not None
        viscous = (model.property1.f_m,) * model.n
    lin = math.radians(P_LINEAR_DEG)
    out = []
    for i, ((lo, hi), f, m) in enumerate(zip(ranges, viscous, M_P)):
        top = max(BANDWIDTH, math.sqrt(m / (lin * hi)))
        rungs = []
        for factor in BANDWIDTHS:
            d = joint_design(
                factor * top, (lo, hi), f, target.period_s, target.timing.joint(i),
                target.filter_use,
            )  # fmt: skip
            if d is not None:
                rungs.append((factor * top, d))
        out.append(rungs)
    return out


def candidates(
    target: TuneTarget, model: RobotModel, base: SpsdcGaGains, strict: bool, budget: list[int]
) -> Found:
    """The most aggressive candidate — each joint's loop one rung down its
    :func:`joint_ladders` at a time, ``ε`` by :func:`epsilons` — that the regulation
    condition accepts at the rig's timing and, where the target has a rig, settles from its
    start within its speed limit (at most :data:`MAX_TRIALS` simulations, and no more
    than are left in ``budget[0]``, which it counts down); refused, naming the limit that
    stops it, when none does."""
    ladders = joint_ladders(target, model, base.M_P)
    if not all(ladders):
        raise TuningError(
            f"no SP-SDc-ga gains regulate at {target.at}: joint"
            f" {next(i for i, r in enumerate(ladders) if not r) + 1}'s loop keeps no gain margin"
            f" of {GAIN_MARGIN:g} down to {BANDWIDTHS[-1]:g} x its bandwidth: sample faster"
        )
    trials: list[Trial] = []
    first_refusal = ""
    for rung in range(max(len(r) for r in ladders)):
        picked = [r[min(rung, len(r) - 1)] for r in ladders]
        joints = tuple(d for _, d in picked)
        g = replace(
            base,
            K_P=tuple(d.K_P for d in joints),
            K_D=tuple(d.K_D for d in joints),
            A=tuple(d.A for d in joints),
            B=tuple(d.A / 4.0 for d in joints),
        )
        eps_set, eps_why = epsilons(target, model, g, strict)
        accepted = []
        for eps in eps_set:
            try:
                rep = check(target.robot, replace(g, epsilon=eps), target.period_s, target.q_d,
                            target.timing)  # fmt: skip
            except TuningError as exc:
                if not str(exc).startswith("regulation:"):
                    raise
                first_refusal = first_refusal or str(exc)
                continue
            rate = rep.regulation.rate_target if rep.regulation is not None else None
            accepted.append((rate if rate is not None else -math.inf, eps))
        for _, eps in sorted(accepted, reverse=True)[:2]:
            cand = replace(g, epsilon=eps)
            found = Found(cand, tuple(w for w, _ in picked), joints, eps_why, None)
            if target.rig is None:
                return found
            trial = simulate(target, cand)
            if trial.settled and not too_fast(target, trial) and not outside(target, trial):
                return replace(found, trial=trial)
            trials.append(trial)
            budget[0] -= 0 if math.isinf(trial.final_deg) else 1
        if len(trials) >= MAX_TRIALS or budget[0] <= 0:
            break
    return _refused(target, trials, first_refusal or "none accepted")


def too_fast(target: TuneTarget, trial: Trial) -> bool:
    assert target.rig is not None
    return trial.peak_speed_deg_s >= SPEED_USE * target.rig.max_speed_deg_s


def outside(target: TuneTarget, trial: Trial) -> bool:
    """The trial leaves the rig's soft limits on the way (``hil check`` refuses that)."""
    assert target.rig is not None
    return any(
        a < lo or b > hi for (lo, hi), (a, b) in zip(target.rig.soft_limits_deg, trial.reach_deg)
    )


def _refused(target: TuneTarget, trials: list[Trial], first_refusal: str) -> Found:
    if not trials:
        raise TuningError(
            f"no SP-SDc-ga gains regulate at {target.at}, down to"
            f" {BANDWIDTHS[-1]:g} x the bandwidth and eps = {EPSILONS[-1]:g} ({first_refusal}):"
            " sample faster"
        )
    assert target.rig is not None
    limit = target.rig.max_speed_deg_s
    fast = [t for t in trials if too_fast(target, t)]
    if len(fast) == len(trials):
        slowest = min(fast, key=lambda t: t.peak_speed_deg_s)
        raise TooFast(
            f"at {target.at}, every candidate moves faster than {SPEED_USE:g} x"
            f" safety.max_speed_deg_s = {limit:g} (at least {slowest.peak_speed_deg_s:.0f}"
            " deg/s)",
            slowest.speeds,
        )
    best = min(trials, key=lambda t: t.final_deg + t.swing_deg)  # a probe's inf: not best
    raise NotSettling(
        f"at {target.at}, none settles within {TRIAL_BAND_DEG:g} deg in {target.rig.trial_s:g}"
        f" s from the start inside the soft limits (best: {closest(best)}): sample faster,"
        " shorten the delay or lengthen run.duration_s",
        best,
    )


def closest(t: Trial) -> str:
    """A trial's end: its final error and swing, and the estimates held at a bound."""
    return t.end()


def _why(target: TuneTarget, model: RobotModel, found: Found) -> dict[str, str]:
    """Per gain, the condition that bounded it (the proposal's comments)."""
    at = f"T_s = {target.period_s * 1e3:g} ms, {target.timing.text()}"
    _, h_src = inertia_ranges(model)
    speed_note = ""
    if found.shares and min(found.shares) < 1.0:
        limit = target.rig.max_speed_deg_s if target.rig else 0.0
        low = ", ".join(f"{s:.3g}" for s in found.shares)
        speed_note = (
            f"; lowered to ({low}) x that for the rig's max_speed_deg_s = {limit:g} and to"
            " settle in the trial (the saturated torque accelerates the arm)"
        )
    trial_note = ""
    if found.trial is not None:
        tr = found.trial
        trial_note = (
            f"; simulated from the rig's start: within {TRIAL_BAND_DEG:g} deg in {TRIAL_S:g} s"
            f" (final {tr.final_deg:.2g} deg), peak speed {tr.peak_speed_deg_s:.0f} deg/s"
        )
    bws = ", ".join(f"{w:.3g}" for w in found.bandwidths)
    bw = (
        f"bandwidths ({bws}) rad/s on each joint's largest inertia ({h_src}): from the larger"
        f" of {BANDWIDTH:g} rad/s and a {P_LINEAR_DEG:g} deg linear zone of s_P, down by"
        f" {BANDWIDTHS[1]:g}..{BANDWIDTHS[-1]:g} to the first whose joint loop keeps a gain"
        f" margin of {GAIN_MARGIN:g} over its inertia range at {at}, and lower while the"
        f" whole loop is refused or does not settle{trial_note}"
    )
    ratios = ", ".join(f"{d.ratio:g}" for d in found.designs)
    slow = ""
    if found.filter_use != FILTER_USE:
        slow = (
            f"; {found.filter_use:g}, not {FILTER_USE:g}, and M_a {found.m_a_factor:g}, not"
            f" {M_A_FACTOR:g} x the theta bound: no candidate settled with those"
        )
    damp = ", ".join(f"{d.damping:g}" for d in found.designs)
    eps_why = found.eps_why
    share = f"(5): M_P + M_D = {SHARE_5:g} (T - B^Ma_g), split evenly{speed_note}"
    raised = ""
    if found.raised:
        names = ", ".join(f"theta_{j + 1}" for j in found.raised)
        raised = (
            f"; {M_A_RAISE:g}x that for {names}, whose estimate the transient's wind-up of"
            " phi_c held at the bound (more room below it, a faster unwinding)"
        )
    return {
        "M_a": f"(3a): {found.m_a_factor:g} x the theta bound"
        f" ({target.robot.theta_bound_source}), at least {M_A_FLOOR:g} x its largest entry{raised}",
        "M_P": share,
        "M_D": share,
        "K_P": bw,
        "A": f"the filter's corner at ({ratios}) x the bandwidth: of {FILTER_RATIOS}, the"
        f" fastest joint loop over its inertia range (T_s A at most {found.filter_use:g} x"
        f" Euler's edge {EDGE:g}{slow})",
        "B": "A/4, the paper's ratio (section 5)",
        "K_D": f"damping ratio ({damp}) of the P loop through the dirty derivative, K_D B/A ="
        f" 2 zeta sqrt(K_P h): of {DAMPINGS}, the fastest joint loop over its inertia range",
        "Gamma": (
            "M_aj / max M_a: each parameter's adaptation in proportion to its bound (with 1"
            " per parameter, the transient's wind-up of phi_c held a small theta_hat at its"
            " bound, unwinding for tens of seconds)"
            if found.gamma_scaled
            else "1 per parameter (theta in N m); epsilon sets the rate"
        ),
        "epsilon": eps_why,
    }
