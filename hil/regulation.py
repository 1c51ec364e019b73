"""Regulation at the rig's sampling period and delay: the sampled-data conditions of ``hil check``.

Proposition 1 is a continuous-time result. The loop that runs is sampled: the controller
steps with explicit Euler at ``T_s`` (``hil/controllers``), its torque is held over the
period (zero-order hold) and, on most drive profiles, acts one period late (the profile's
``actuation_delay``), on a position that may be a period old (``measurement_age``). Gains
that Proposition 1 accepts can make that loop unstable at its equilibrium; the
saturations then hold the growth to a limit cycle instead of letting it diverge. These are
**necessary conditions for local convergence**, from the loop linearised at its
equilibrium; they are not a global proof, and the transient (the saturated terms, Coulomb
friction) is not covered.

**1. The joint loop, per joint, over the inertia the joint takes.** With gravity
compensated and the saturations in their linear zone (slopes ``σ'(0)``), joint ``i``
seen with effective inertia ``h`` and viscous friction ``f`` is::

    h q̈ + f q̇ = u,                       (held over each period, d periods late)
    u_k = −k_p y_k − k_d ϑ_k,   ϑ_k = q_c,k + b y_k,   q_c,k+1 = q_c,k − T_s a ϑ_k,

``y_k = q̄_(k−m)`` the measured error (``d`` and ``m`` per joint: each drive group's
:class:`hil.plugins.LoopTiming`). For SP-SDc-ga ``k_p = σ'_P K_P``, ``k_d = σ'_D K_D``,
``a = σ'_D A`` (``K_D⁻¹ σ_D(K_D ϑ)`` has slope ``σ'_D``), ``b = B``; SK97 the same with
``a = A`` (its filter is linear), L00 ``k_p = k_P λ + β Σ_j G_d,ij²``, ``k_d = k_D δ``,
``a = α k``, ``b = k``. The plant is
discretised exactly (the zero-order hold of ``[q, q̇]``), the controller as it runs, and
the delay and the age as shift registers: a ``3 + d + m`` state linear map whose spectral
radius ``ρ`` must be below 1. The effective inertia ranges from ``min_q 1/(H⁻¹)_ii``
(the other joints free) to ``max_q H_ii`` (the other joints held); ``ρ`` is taken at its
worst over that range (a geometric grid of :data:`INERTIA_POINTS`), from the model's
``H(q)`` over the joint ranges where it has one (the URDF's CRBA; the hand-coded arm's
``[robot.plant]``) and Property 1's ``[μ_m, μ_M]`` where it has not. A joint loop with
``ρ ≥ 1`` cannot settle alone where its inertia takes that value (the other joints may
take up its motion: see the verdict).

**2. The whole loop at the target, adaptation included.** Linearised at ``q = q_d``,
``q̇ = 0``, ``θ̂ = θ`` (the equilibrium of Corollary 1), the plant is ``H_d δq̈ + F δq̇ +
∂g/∂q δq = δτ``, and the controller's ``G(q) θ̂`` contributes ``∂(Gθ)/∂q δq + G_d δθ̂``: the
gravity stiffness cancels, leaving ``G_d δθ̂`` with (7)::

    δθ̂_k = S (δφ_k − Γ G_dᵀ y_k),      δφ_k+1 = δφ_k − T_s ε Γ G_dᵀ P y_k,

``S = diag σ'_aj`` at the equilibrium's argument ``σ_aj⁻¹(θ_j)``, ``P = diag σ'_P K_P``.
Only ``ψ = Wᵀ G_d S δφ`` (``W`` an orthonormal basis of the range of ``G_d S``) acts on the
arm; the rest of ``δφ`` is invisible and constant (eigenvalue 1, the parameters Corollary 1
cannot identify), so the map is built on ``ψ``. This is the exact form of the time-scale
separation that :mod:`hil.discrete` assumes for the adaptation rate: it holds when the
adaptation is slow against the joint loop and fails, with ``ρ ≥ 1``, when it is not.
Coriolis terms vanish at rest; Coulomb friction is not linearisable and is left out.

``θ̂ = θ`` is one equilibrium of many where ``G_d`` has fewer independent rows than there
are parameters (a URDF arm's base parameters at one target; the 3-DOF arm's yaw carries
no gravity): Corollary 1 fixes ``G_d θ̂ = G_d θ`` only. Measured on the 3-DOF arm, runs
that settle end with up to two parameters at ``±M_a`` (``φ_c`` wound into ``σ_a``'s tail,
``σ_a' ≈ 0``), the others inside their bounds keeping ``G_d θ̂``. Parts 2 to 4 are also
computed at each such equilibrium (:func:`held_at_bounds`: every set of up to
:data:`MAX_HELD` parameters that can be so held, ``S_j = 0`` for the held). Where no
oscillation grows at ``θ̂ = θ`` (a growth there is the free parameters' drift towards a
bound) the verdict judges the equilibrium whose decisive ρ is least; where one does, it
judges ``θ̂ = θ`` (measured: those runs keep oscillating).

**3. The saturated loop: a describing-function scan.** Gains whose equilibrium is stable
may still end in a limit cycle once a saturation is reached: with ``K_P`` large against
``M_P`` the P term is linear within a few hundredths of a degree only, and a saturated
D term no longer damps. Each saturated term of an error of amplitude ``A`` acts on the
harmonic of its input with its describing function ``N(X)/σ'(0)`` (``X = K_P A`` for P;
``X = K_D B A`` for D, ϑ's amplitude at frequencies above the filter's corner), which
falls from 1 towards 0 as ``X`` grows; part 2 is evaluated with the P and D paths scaled
so (the D factor scales the filter's ``a`` too: ``q̇_c`` is driven by ``σ_D``; the P
factor the adaptation's input) for :data:`AMPLITUDES` from 1e-4 to 1 rad. ``ρ ≥ 1`` at
amplitude ``A`` predicts that an oscillation of about that size is sustained. This is
the engineering approximation it is (one harmonic, all joints at one amplitude), not a
proof in either direction.

**4. Too slow to settle.** An oscillation the move excites decays at its mode's rate
``σ = −ln|λ| / T_s``: from 10° to the band's 0.2° peak to peak it takes ``ln(100)/σ``.
Part 2's slowest mode oscillating at :data:`OSCILLATION_HZ` or more must decay at
:data:`SETTLE_RATE` = 0.4 1/s or more (11.5 s from 10°). Slow non-oscillating modes (the
adaptation's creep, ``W ψ / k_p`` in position) are not judged so: measured, most sets
with one settle (the transient has already taught ``θ̂``).

**Verdict** (:meth:`Regulation.judged`), at the judged equilibrium: refused when part 2
has ``ρ ≥ 1``, or part 3 has ``ρ ≥ 1`` within the settling band (1°: the run cannot
leave such a cycle) growing at :data:`CYCLE_GROWTH` = 0.5 1/s or more (``ln ρ / T_s``);
"too slow" under part 4 (a
warning, ``regulation: too slow``: the set will not settle within a run, and
``bench/regulation_campaign.py`` counts it with the refused); warned when part 3 has
``ρ ≥ 1`` beyond the band, or within it growing slower (measured: most of those settle,
the one-harmonic scan being within its own error of ``ρ = 1``), when ``θ̂ = θ`` fails
where an equilibrium with parameters held does not, or when a joint alone (part 1) has
``ρ ≥ 1``. Part 1 is not refused where part 2 exists, because it is
not necessary: measured, a joint whose decoupled loop is unstable at every inertia it
takes settles when a stiff, damped neighbour takes up its motion through ``H_12``;
without a model ``H(q)`` part 1 (on Property 1's ``[μ_m, μ_M]``) is all there is, and it
refuses. The two thresholds are set from ``bench/regulation_campaign.py``, which measures
the verdict against the closed loop over random gain sets, periods and delays (tables
and command in ``docs/regulation.md``). All of it is necessary conditions for local
convergence and an estimate of the time to settle, not a global proof: the saturated
transient, the adaptation winding ``θ̂`` up to ``M_a`` on the way, and Coulomb friction
are not covered, and a warned set may not settle.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: ρ at or above which a loop cannot settle (its equilibrium is unstable): refused.
RHO_REFUSE = 1.0
#: Points of the geometric inertia grid per joint.
INERTIA_POINTS = 17
#: Error amplitudes [rad] of the describing-function scan (part 3).
AMPLITUDES = tuple(float(v) for v in np.geomspace(1e-4, 1.0, 25))
#: Amplitude up to which a predicted limit cycle is refused: the settling band, 1°.
BAND_RAD = math.radians(1.0)
#: Joint configurations sampled for the inertia range (:func:`hil.bounds.sample_points`).
INERTIA_SAMPLES = 500
#: Growth rate [1/s] a limit cycle predicted within the band (part 3) must reach to be
#: refused: below it the one-harmonic scan is within its own error of ρ = 1 (measured,
#: docs/regulation.md), and it warns.
CYCLE_GROWTH = 0.5
#: Decay rate [1/s] of the slowest oscillatory mode at the target below which the loop is
#: too slow to settle in a run: an oscillation the move excites at 10° takes ln(10/0.1)/0.4
#: = 11.5 s to fall within the band's 0.2° peak to peak.
SETTLE_RATE = 0.4
#: Frequency [Hz] from which a mode of the loop at the target counts as an oscillation.
OSCILLATION_HZ = 0.5
#: Parameters held at a bound at once, at most, in the equilibria part 2 looks at.
MAX_HELD = 2


@dataclass(frozen=True)
class JointLoop:
    """A joint's controller in its linear zone: ``u = −k_p y − k_d ϑ``, ``ϑ = q_c + b y``,
    ``q_c(k+1) = q_c − T_s a ϑ`` (module docstring, part 1)."""

    k_p: float
    k_d: float
    a: float
    b: float


@dataclass(frozen=True)
class Timing:
    """Per joint, whole periods between a sample and its torque acting
    (``actuation_delay``) and between the position's measurement and its sample
    (``measurement_age``); ``source`` says where they come from (the drive profiles)."""

    actuation_delay: tuple[int, ...]
    measurement_age: tuple[int, ...]
    source: str = ""

    def __post_init__(self) -> None:
        if len(self.actuation_delay) != len(self.measurement_age):
            raise ValueError("one actuation delay and one measurement age per joint")
        if not all(0 <= v <= 8 for v in (*self.actuation_delay, *self.measurement_age)):
            raise ValueError("actuation delays and measurement ages must be 0..8 periods")

    @classmethod
    def uniform(cls, n: int, delay: int = 0, age: int = 0, source: str = "") -> Timing:
        return cls((delay,) * n, (age,) * n, source)

    def joint(self, i: int) -> Timing:
        return Timing((self.actuation_delay[i],), (self.measurement_age[i],), self.source)

    @property
    def total(self) -> tuple[int, ...]:
        """Periods of delay round the loop, per joint (what part 1 depends on)."""
        return tuple(d + m for d, m in zip(self.actuation_delay, self.measurement_age))

    def text(self) -> str:
        def one(v: tuple[int, ...]) -> str:
            return str(v[0]) if len(set(v)) == 1 else "(" + ", ".join(map(str, v)) + ")"

        src = f" ({self.source})" if self.source else ""
        return (
            f"actuation delay {one(self.actuation_delay)}, measurement age"
            f" {one(self.measurement_age)} periods{src}"
        )


@dataclass(frozen=True)
class Dynamics:
    """What the condition needs of the arm: ``H(q)`` and the joints' viscous friction."""

    inertia: Callable[[Sequence[float]], np.ndarray]
    viscous: tuple[float, ...]
    source: str  # where they come from, printed by ``hil check``
    #: What is computed of ``H(q)`` over joint ranges (:func:`inertia_range`,
    #: :func:`property1_of`), by ranges: a model that keeps its Dynamics (a URDF chain's)
    #: computes them once, not at every check (``hil tune`` checks many candidates).
    cache: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)


@dataclass(frozen=True)
class JointMargin:
    """Part 1 for one joint: the worst ρ over its inertia range, and where it is."""

    joint: str
    rho: float
    inertia_at: float  # the h of the worst ρ
    inertia_range: tuple[float, float]
    period_s: float

    @property
    def rate(self) -> float:
        """The slowest closed-loop rate, 1/s (``−ln ρ / T_s``; ≤ 0: not converging)."""
        return -math.log(self.rho) / self.period_s if self.rho > 0 else math.inf

    def line(self) -> str:
        lo, hi = self.inertia_range
        return (
            f"joint {self.joint}: rho = {self.rho:.4f} (worst at h = {self.inertia_at:.4g} of"
            f" [{lo:.4g}, {hi:.4g}] kg m^2), slowest rate {self.rate:.3g} 1/s"
        )


#: A finding of :meth:`Regulation.judged`: what, its figure (ρ, or a rate in 1/s for
#: ``slow``), and what it means for the run.
Finding = tuple[str, float, str]


@dataclass(frozen=True)
class Target:
    """Parts 2 to 4 at the target, at one equilibrium of the adaptation: ``θ̂ = θ``
    (``held`` empty) or parameters ``G_d θ̂ = G_d θ`` leaves free held at a bound."""

    rho: float  # part 2
    describing: tuple[tuple[float, float], ...]  # part 3: (amplitude rad, ρ)
    oscillation: float  # part 4: the slowest oscillating mode's decay rate, 1/s (inf: none)
    held: tuple[int, ...] = ()  # the parameters (0-based) at ±M_a, where σ_a' ≈ 0
    reached: bool = False  # the estimates where the move tried (hil.trial) ends

    @property
    def name(self) -> str:
        which = ", ".join(str(j + 1) for j in self.held)
        if self.reached:
            return "theta_hat where the move ends" + (f" ({which} at a bound)" if which else "")
        return f"theta_hat {which} held at a bound" if self.held else "theta_hat = theta"


@dataclass(frozen=True)
class Regulation:
    """The parts of the condition, as ``hil check`` prints and judges them."""

    timing: Timing
    period_s: float
    joints: tuple[JointMargin, ...]
    inertia_source: str
    adaptive: bool = True  # part 2 includes an adaptation loop
    note: str = ""  # what the controller's linear form leaves out
    target: Target | None = None  # at θ̂ = θ; None: no target, or the model has no H(q)
    rests: tuple[Target, ...] = ()  # at the equilibria with parameters held at a bound
    #: At the estimates where the rig's move, tried, settles (``hil check`` of a run
    #: config): the equilibrium the arm reaches, judged instead of the others.
    reached: Target | None = None

    @property
    def rho_target(self) -> float | None:
        return self.target.rho if self.target is not None else None

    @property
    def rate_target(self) -> float | None:
        rho = self.rho_target
        if rho is None:
            return None
        return -self.growth(rho)

    @property
    def target_what(self) -> str:
        how = "adaptation included" if self.adaptive else "no adaptation in the form"
        return f"the whole loop at q_d ({how})"

    def growth(self, rho: float) -> float:
        """The growth rate [1/s] of a mode of spectral radius ``rho`` per period."""
        return math.log(rho) / self.period_s if rho > 0 else -math.inf

    def cycle(
        self, at: Target, within: bool, strong: bool | None = None
    ) -> tuple[float, float] | None:
        """Part 3's worst ``(A, ρ)`` at ``at`` with ``A`` within the band (``within``) or
        beyond it; ``strong`` True / False: only those with ``ρ ≥ 1`` growing at least /
        less than :data:`CYCLE_GROWTH`."""
        sel = [c for c in at.describing if (c[0] <= BAND_RAD) == within]
        if strong is not None:
            sel = [c for c in sel if c[1] >= RHO_REFUSE]
            sel = [c for c in sel if (self.growth(c[1]) >= CYCLE_GROWTH) == strong]
        return max(sel, key=lambda c: c[1]) if sel else None

    def decisive(self, at: Target) -> list[tuple[str, float]]:
        """What refuses at ``at``: part 2, and a limit cycle within the band that grows."""
        out = [(self.target_what, at.rho)]
        c = self.cycle(at, within=True, strong=True)
        if c is not None:
            out.append((f"a limit cycle near {math.degrees(c[0]):.3g} deg (saturated)", c[1]))
        return out

    @property
    def judged_at(self) -> Target:
        """The equilibrium judged: the one the tried move settles at, where there is one;
        else ``θ̂ = θ`` where an oscillation grows there; otherwise the one whose decisive
        ρ is least (settling needs one stable equilibrium, and a non-oscillating growth at
        ``θ̂ = θ`` is the free parameters' drift to a bound)."""
        assert self.target is not None
        if self.reached is not None:
            return self.reached
        if self.target.oscillation <= 0.0:
            return self.target
        return min((self.target, *self.rests), key=lambda t: max(v for _, v in self.decisive(t)))

    def lines(self) -> list[str]:
        out = [
            f"  regulation at T_s = {self.period_s * 1e3:g} ms, {self.timing.text()} (sampled"
            f" data, linearised: necessary for local convergence; rho < {RHO_REFUSE:g}):",
            f"    inertia: {self.inertia_source}",
        ]
        out += [f"    {j.line()}" for j in self.joints]
        if self.target is None:
            return out + ([f"    left out: {self.note}"] if self.note else [])
        at = self.judged_at
        for t in (self.target,) if at is self.target else (self.target, at):
            how = "" if not t.held else f", {t.name}"
            out.append(
                f"    {self.target_what}{how}: rho = {t.rho:.4f}, slowest rate"
                f" {-self.growth(t.rho):.3g} 1/s, slowest oscillation {t.oscillation:.3g} 1/s"
            )
        for within in (True, False):
            c = self.cycle(at, within)
            if c is not None:
                where = "up to" if within else "beyond"
                out.append(
                    f"    saturated (describing function, error amplitude {where}"
                    f" {math.degrees(BAND_RAD):g} deg): worst rho = {c[1]:.4f} at"
                    f" {math.degrees(c[0]):.3g} deg"
                )
        if self.note:
            out.append(f"    left out: {self.note}")
        return out

    def judged(self) -> tuple[list[Finding], list[Finding], list[Finding]]:
        """``(refused, warned, slow)`` at :attr:`judged_at`.

        Refused: the whole loop at the target (part 2), or a limit cycle within the
        settling band growing at :data:`CYCLE_GROWTH` or more (part 3; only warned where
        the tried move settles there: the one-harmonic scan is an approximation, the move
        the loop itself: on an arm 10 % off its model 5 of 14 such sets cycled, 9 settled,
        their growth no guide); with no part 2 (no
        ``H(q)`` or no target), a joint (part 1). Warned: a joint over its inertia range
        when part 2 holds (the joints couple: measured, a joint alone may be unstable where
        the whole loop is not), a limit cycle beyond the band, or one within it that grows
        slower. Slow: the slowest oscillation at the target decays slower than
        :data:`SETTLE_RATE` (part 4: too slow to settle in a run).
        """
        joints = [(f"joint {j.joint} (h = {j.inertia_at:.4g} kg m^2)", j.rho) for j in self.joints]
        if self.target is None:
            return [(w, r, "") for w, r in joints if r >= RHO_REFUSE], [], []
        at = self.judged_at
        how = "" if at is self.target else f" ({at.name})"
        decisive = self.decisive(at)
        cycles: list[Finding] = []
        if at.reached:  # the tried move settled within the band: part 3's cycle did not come
            decisive, cycles = decisive[:1], [
                (w + how, r, "the move tried on the model settles, but an arm off its model"
                 " may end in this cycle (measured: 5 of 14 such sets did, 10 % off)")
                for w, r in decisive[1:] if r >= RHO_REFUSE
            ]  # fmt: skip
        refused = [(w + how, r, "") for w, r in decisive if r >= RHO_REFUSE]
        elsewhere = "it may not settle at another target where the joint has that inertia"
        warned = [(w, r, elsewhere) for w, r in joints if r >= RHO_REFUSE] + cycles
        far = self.cycle(at, within=False)
        if far is not None and far[1] >= RHO_REFUSE:
            warned.append((
                f"a limit cycle near {math.degrees(far[0]):.3g} deg (saturated)", far[1],
                "a large error may end in that limit cycle instead of settling",
            ))  # fmt: skip
        weak = self.cycle(at, within=True, strong=False)
        if weak is not None:
            warned.append((
                f"a limit cycle near {math.degrees(weak[0]):.3g} deg (saturated)", weak[1],
                f"it grows at {self.growth(weak[1]):.2g} 1/s, below {CYCLE_GROWTH:g}: within"
                " the one-harmonic scan's error, it may settle or not",
            ))  # fmt: skip
        worst = max(self.decisive(self.target), key=lambda c: c[1])
        if at is not self.target and worst[1] >= RHO_REFUSE:
            where = "at the estimates the move ends with" if at.reached else (
                f"where the adaptation holds {at.name.split(' held')[0]} at a bound"
            )  # fmt: skip
            warned.append((
                f"{worst[0]} at theta_hat = theta", worst[1],
                f"it settles only {where} (rho = {max(v for _, v in self.decisive(at)):.4f}"
                " there)",
            ))  # fmt: skip
        rate = at.oscillation
        slow = []
        if rate < SETTLE_RATE:
            slow.append((
                f"the slowest oscillation at q_d{how}", rate,
                f"an oscillation the move excites at 10 deg takes"
                f" {math.log(10.0 / 0.1) / max(rate, 1e-9):.3g} s to fall within 0.2 deg"
                " peak to peak: it may not settle within a run (hil check tries the move)",
            ))  # fmt: skip
        return refused, warned, slow

    def worst(self) -> tuple[str, float]:
        """The decisive condition with the largest ρ, named (what ``hil check`` judges)."""
        if self.target is None:
            return max(((j.joint, j.rho) for j in self.joints), key=lambda c: c[1])
        return max(self.decisive(self.judged_at), key=lambda c: c[1])


# --------------------------------------------------------------------------- linear algebra


def expm(M: np.ndarray) -> np.ndarray:
    """``exp(M)`` by scaling and squaring a Taylor series (small matrices, 1e-15 relative)."""
    norm = float(np.abs(M).sum(axis=1).max()) if M.size else 0.0
    s = max(0, math.ceil(math.log2(norm)) + 1) if norm > 0.5 else 0
    A = M / 2.0**s
    E = np.eye(len(M))
    term = np.eye(len(M))
    for k in range(1, 20):
        term = term @ A / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def zoh(H: np.ndarray, F: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact zero-order hold of ``H ẍ + F ẋ = u`` over ``T_s``: ``Φ`` (2n×2n), ``Γ`` (2n×n)."""
    n = len(H)
    Hi = np.linalg.inv(H)
    aug = np.zeros((3 * n, 3 * n))
    aug[:n, n : 2 * n] = np.eye(n)
    aug[n : 2 * n, n : 2 * n] = -Hi @ F
    aug[n : 2 * n, 2 * n :] = Hi
    E = expm(aug * period_s)
    return E[: 2 * n, : 2 * n], E[: 2 * n, 2 * n :]


def closed_loop_matrix(
    H: np.ndarray,
    F: np.ndarray,
    k_p: np.ndarray,
    k_d: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    period_s: float,
    timing: Timing,
    adapt: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The sampled loop's one-period map (module docstring). ``adapt = (K_y, W, L)``:
    the adaptation's ``u += W ψ − K_y y`` and ``ψ(k+1) = ψ − L y`` (part 2).

    State: plant ``[q, q̇]``, ``q_c``, ``ψ``, the last ``D = max d_i`` commands and the
    last ``M = max m_i`` positions; joint ``i`` takes the command of ``d_i`` periods ago
    and the position of ``m_i`` periods ago."""
    n = len(H)
    d, m = timing.actuation_delay, timing.measurement_age
    D, Mx = max(d), max(m)
    r = 0 if adapt is None else adapt[1].shape[1]
    iq, ic, ip = 0, 2 * n, 3 * n
    iz = ip + r  # commands u_(k-1) .. u_(k-D)
    iw = iz + D * n  # positions q_(k-1) .. q_(k-M)
    N = iw + Mx * n
    Y = np.zeros((n, N))  # y_k: joint i's position m_i periods old
    for i in range(n):
        Y[i, iq + i if m[i] == 0 else iw + (m[i] - 1) * n + i] = 1.0
    Qc = np.zeros((n, N))
    Qc[:, ic : ic + n] = np.eye(n)
    vartheta = Qc + np.diag(b) @ Y
    U = -np.diag(k_p) @ Y - np.diag(k_d) @ vartheta
    M = np.zeros((N, N))
    if adapt is not None:
        K_y, W, L = adapt
        Psi = np.zeros((r, N))
        Psi[:, ip : ip + r] = np.eye(r)
        U = U + W @ Psi - K_y @ Y
        M[ip : ip + r] = Psi - L @ Y
    applied = np.zeros((n, N))  # the torque acting over this period, per joint
    for i in range(n):
        applied[i] = U[i] if d[i] == 0 else np.eye(N)[iz + (d[i] - 1) * n + i]
    Phi, Gam = zoh(H, F, period_s)
    M[: 2 * n, : 2 * n] = Phi
    M[: 2 * n] += Gam @ applied
    M[ic : ic + n] = Qc - period_s * np.diag(a) @ vartheta
    if D:
        M[iz : iz + n] = U
        for k in range(1, D):
            M[iz + k * n : iz + (k + 1) * n, iz + (k - 1) * n : iz + k * n] = np.eye(n)
    if Mx:
        M[iw : iw + n, iq : iq + n] = np.eye(n)
        for k in range(1, Mx):
            M[iw + k * n : iw + (k + 1) * n, iw + (k - 1) * n : iw + k * n] = np.eye(n)
    return M


def spectral_radius(M: np.ndarray) -> float:
    return float(np.abs(np.linalg.eigvals(M)).max())


# --------------------------------------------------------------------------- the arm


def inertia_range(
    dyn: Dynamics | None,
    n: int,
    ranges: Sequence[tuple[float, float]],
    property1: Any,
) -> tuple[list[tuple[float, float]], str]:
    """Per joint ``(min_q 1/(H⁻¹)_ii, max_q H_ii)`` over the joint ranges (sampled), or
    Property 1's ``(μ_m, μ_M)`` where the model has no ``H(q)``."""
    if dyn is None:
        if property1 is None:
            raise ValueError("no inertia: the model has no H(q) and Property 1 is missing")
        return [(property1.mu_m, property1.mu_M)] * n, (
            f"Property 1's [mu_m, mu_M] = [{property1.mu_m:g}, {property1.mu_M:g}] kg m^2 for"
            " every joint (the model has no H(q): conservative)"
        )
    key = ("inertia_range", tuple(ranges))
    if key not in dyn.cache:
        dyn.cache[key] = _inertia_range(dyn, n, ranges)
    hit: tuple[list[tuple[float, float]], str] = dyn.cache[key]
    return list(hit[0]), hit[1]


def _inertia_range(
    dyn: Dynamics, n: int, ranges: Sequence[tuple[float, float]]
) -> tuple[list[tuple[float, float]], str]:
    from .bounds import sample_points

    pts, _ = sample_points(ranges, INERTIA_SAMPLES)
    lo, hi = np.full(n, math.inf), np.zeros(n)
    for q in pts:
        Hq = np.asarray(dyn.inertia(q), dtype=float)
        lo = np.minimum(lo, 1.0 / np.diag(np.linalg.inv(Hq)))
        hi = np.maximum(hi, np.diag(Hq))
    return [(float(a), float(b)) for a, b in zip(lo, hi)], (
        f"min 1/(H^-1)_ii .. max H_ii over {len(pts)} sampled q in the joint ranges, from"
        f" {dyn.source}"
    )


def loop_rho(
    H: np.ndarray,
    F: np.ndarray,
    loops: Sequence[JointLoop],
    period_s: float,
    timing: Timing,
    adapt: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> float:
    """ρ of :func:`closed_loop_matrix` for the joint loops ``loops`` through ``H``, ``F``."""
    k_p, k_d, a, b = (np.array([getattr(lp, k) for lp in loops]) for k in ("k_p", "k_d", "a", "b"))
    return spectral_radius(closed_loop_matrix(H, F, k_p, k_d, a, b, period_s, timing, adapt))


def joint_rho(h: float, f: float, loop: JointLoop, period_s: float, timing: Timing) -> float:
    """Part 1's ρ for one joint seen with inertia ``h`` and viscous friction ``f``."""
    return loop_rho(np.array([[h]]), np.array([[f]]), [loop], period_s, timing)


def joint_margins(
    names: Sequence[str],
    loops: Sequence[JointLoop],
    ranges: Sequence[tuple[float, float]],
    viscous: Sequence[float],
    period_s: float,
    timing: Timing,
) -> tuple[JointMargin, ...]:
    """Part 1: each joint's worst ρ over a geometric grid of its inertia range."""
    out = []
    for i, (name, loop, (lo, hi), f) in enumerate(zip(names, loops, ranges, viscous)):
        grid = np.geomspace(lo, hi, INERTIA_POINTS) if hi > lo else np.array([lo])
        rhos = [joint_rho(float(h), f, loop, period_s, timing.joint(i)) for h in grid]
        k = int(np.argmax(rhos))
        out.append(JointMargin(name, rhos[k], float(grid[k]), (lo, hi), period_s))
    return tuple(out)


# --------------------------------------------------------------------------- the controllers


#: Part 2's adaptation in the loop: ``(K_y, W, L)`` (:func:`closed_loop_matrix`).
Adaptation = tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class LinearForm:
    """A controller linearised at its equilibrium: part 1's joint loops and, for an
    adaptive one at a given target, part 2's ``(K_y, W, L)`` (module docstring)."""

    loops: tuple[JointLoop, ...]
    adaptation: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    note: str = ""  # what the form leaves out, printed by ``hil check``
    #: Error amplitude [rad] -> the P and D paths' describing-function factors per joint
    #: (part 3); None: the controller has no saturated terms to scan.
    describing: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = None
    #: Part 2's other equilibria: the parameters held at a bound, and the adaptation there.
    rests: tuple[tuple[tuple[int, ...], Adaptation], ...] = ()
    #: The adaptation linearised at given estimates ``θ̂`` (where a move ends); None: the
    #: controller has none.
    at_estimates: Callable[[Sequence[float]], Adaptation] | None = None

    def scaled(self, alpha: np.ndarray, beta: np.ndarray) -> LinearForm:
        """The P paths at ``alpha``, the D paths at ``beta`` of their linear gains (a
        saturated term's describing function): the D saturation scales the filter too
        (``q̇_c`` is driven by ``σ_D``), the P one the adaptation's input (``σ_P``)."""
        loops = tuple(
            JointLoop(lp.k_p * al, lp.k_d * be, lp.a * be, lp.b)
            for lp, al, be in zip(self.loops, alpha, beta)
        )
        ad = self.adaptation
        if ad is not None:
            ad = (ad[0], ad[1], ad[2] @ np.diag(alpha))
        return LinearForm(loops, ad, self.note)

    def at_rest(self, adaptation: Adaptation) -> LinearForm:
        """The form with the adaptation linearised at another equilibrium."""
        return LinearForm(self.loops, adaptation, self.note, self.describing)


def slope(s: Callable[[float], float], x: float, scale: float) -> float:
    """``σ'(x)`` by a central difference (the saturations are smooth where it is taken)."""
    h = 1e-6 * scale
    return (s(x + h) - s(x - h)) / (2.0 * h)


def spsdc_ga_form(model: Any, g: Any, period_s: float, q_d: Sequence[float] | None) -> LinearForm:
    """SP-SDc-ga (docstring, parts 1 and 2): ``k_p = σ'_P K_P``, ``k_d = σ'_D K_D``,
    ``a = σ'_D A``, ``b = B``; the adaptation at ``θ̂ = θ`` (the robot's nominal θ)."""
    from .saturation import make_saturation

    sP = [make_saturation(g.sat_P, m) for m in g.M_P]
    sD = [make_saturation(g.sat_D, m) for m in g.M_D]
    loops = tuple(
        JointLoop(
            slope(p, 0.0, p.bound) * kp, slope(d, 0.0, d.bound) * kd, slope(d, 0.0, d.bound) * a, b
        )
        for p, d, kp, kd, a, b in zip(sP, sD, g.K_P, g.K_D, g.A, g.B)
    )

    def describing(amp: float) -> tuple[np.ndarray, np.ndarray]:
        alpha = [describing_gain(p, kp * amp, p.bound) for p, kp in zip(sP, g.K_P)]
        beta = [describing_gain(d, kd * b * amp, d.bound) for d, kd, b in zip(sD, g.K_D, g.B)]
        return np.array(alpha), np.array(beta)

    if q_d is None:
        return LinearForm(loops, describing=describing)
    sa = [make_saturation(g.sat_a, m, g.L_a_fraction) for m in g.M_a]
    Gd = np.asarray(model.regressor(list(q_d)), dtype=float)
    theta = np.asarray(model.theta, dtype=float)
    P = np.diag([lp.k_p for lp in loops])

    def adaptation(S: np.ndarray) -> Adaptation:
        C = Gd @ np.diag(S)
        Ur, sv, _ = np.linalg.svd(C, full_matrices=False)
        W = Ur[:, sv > sv.max() * 1e-9] if sv.size and sv.max() > 0 else Ur[:, :0]
        Gam = np.diag(g.Gamma)
        K_y = C @ Gam @ Gd.T
        return K_y, W, period_s * g.epsilon * W.T @ C @ Gam @ Gd.T @ P

    def at_estimates(theta_hat: Sequence[float]) -> Adaptation:
        inside = [min(max(t, -s.bound * (1 - 1e-12)), s.bound * (1 - 1e-12))
                  for s, t in zip(sa, theta_hat)]  # fmt: skip
        return adaptation(np.array([slope(s, s.inverse(t), s.bound) for s, t in zip(sa, inside)]))

    rests = tuple((held, adaptation(sh)) for held, sh in held_at_bounds(Gd, theta, sa))
    return LinearForm(
        loops,
        at_estimates(theta.tolist()),
        describing=describing,
        rests=rests,
        at_estimates=at_estimates,
    )


def held_at_bounds(
    Gd: np.ndarray, theta: np.ndarray, sa: Sequence[Any]
) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """Part 2's equilibria other than ``θ̂ = θ`` (module docstring): up to :data:`MAX_HELD`
    parameters at ``±M_a`` (``σ_a' ≈ 0``), the others inside their bounds keeping ``G_d θ̂ =
    G_d θ``. Each: the parameters held and ``S = diag σ_a'`` there."""
    from itertools import combinations, product

    p = len(theta)
    rank = int(np.linalg.matrix_rank(Gd)) if Gd.size else 0
    seen = np.abs(Gd).max(axis=0) > 0  # holding a parameter G_d does not see changes nothing
    out = []
    for k in range(1, min(p - rank, MAX_HELD) + 1):
        for held in combinations(range(p), k):
            free = [j for j in range(p) if j not in held]
            if not all(seen[j] for j in held) or np.linalg.matrix_rank(Gd[:, free]) < rank:
                continue
            for signs in product((-1.0, 1.0), repeat=k):
                at = np.array([sg * sa[j].bound for sg, j in zip(signs, held)])
                rhs = Gd @ theta - Gd[:, list(held)] @ at
                th_free = np.linalg.lstsq(Gd[:, free], rhs, rcond=None)[0]
                if all(abs(t) < sa[j].bound for t, j in zip(th_free, free)):
                    S = np.zeros(p)
                    for t, j in zip(th_free, free):
                        S[j] = slope(sa[j], sa[j].inverse(float(t)), sa[j].bound)
                    out.append((held, S))
                    break
    return out


def sk97_form(model: Any, g: Any, period_s: float, q_d: Sequence[float] | None) -> LinearForm:
    """SK97: SP-SDc-ga's joint loop (``sat``: slope 1) with the linear filter
    ``q̇_c = −A ϑ`` (``a = A``) and a fixed gravity estimate: no part 2 adaptation, and the
    estimate's bias (a static offset) is left out."""
    loops = tuple(JointLoop(kp, kd, a, b) for kp, kd, a, b in zip(g.K_P, g.K_D, g.A, g.B))
    return LinearForm(loops, note="sk97: the gravity estimate's bias is left out")


def l00_form(model: Any, g: Any, period_s: float, q_d: Sequence[float] | None) -> LinearForm:
    """L00: ``k_p = k_P λ + β Σ_j G_d,ij²`` (``θ̂``'s own ``−β G_dᵀ q̄`` term), ``k_d =
    k_D δ``, ``a = α k``, ``b = k``; its adaptation (driven by ϑ and q̄) is not part 2's
    form and is left out, as is the gravity its constant ``G(q_d)`` leaves uncompensated."""
    if q_d is not None:
        Gd = np.asarray(model.regressor(list(q_d)), dtype=float)
        extra = (Gd**2).sum(axis=1)
    else:
        extra = np.array([sum(b * b for b in row) for row in model.regressor_bounds])
    loops = tuple(
        JointLoop(g.k_P * g.lam + g.beta * float(x), g.k_D * g.delta, g.alpha * g.k, g.k)
        for x in extra
    )
    return LinearForm(
        loops, note="l00: its adaptation loop and the gravity stiffness at q_d are left out"
    )


def target_matrix(
    dyn: Dynamics, form: LinearForm, q_d: Sequence[float], period_s: float, timing: Timing
) -> np.ndarray:
    """Part 2's one-period map at ``q_d`` (``H(q_d)``, all joints, the adaptation)."""
    H = np.asarray(dyn.inertia(list(q_d)), dtype=float)
    k_p, k_d, a, b = (
        np.array([getattr(lp, k) for lp in form.loops]) for k in ("k_p", "k_d", "a", "b")
    )
    F = np.diag(dyn.viscous)
    return closed_loop_matrix(H, F, k_p, k_d, a, b, period_s, timing, form.adaptation)


def target_rho(
    dyn: Dynamics,
    form: LinearForm,
    q_d: Sequence[float],
    period_s: float,
    timing: Timing,
) -> float:
    """Part 2: ρ of the whole loop at ``q_d`` (``H(q_d)``, all joints, the adaptation)."""
    return spectral_radius(target_matrix(dyn, form, q_d, period_s, timing))


def oscillation_rate(M: np.ndarray, period_s: float) -> float:
    """The slowest decay rate [1/s] of ``M``'s modes that oscillate at
    :data:`OSCILLATION_HZ` or more (inf: none does)."""
    ev = np.linalg.eigvals(M)
    ev = ev[np.abs(ev) > 0]
    hz = np.abs(np.angle(ev)) / (2.0 * math.pi * period_s)
    osc = ev[hz >= OSCILLATION_HZ]
    return float(-np.log(np.abs(osc)).max() / period_s) if osc.size else math.inf


def describing_scan(
    dyn: Dynamics, form: LinearForm, q_d: Sequence[float], period_s: float, timing: Timing
) -> tuple[tuple[float, float], ...]:
    """Part 3: part 2 with every saturated term at its describing-function gain for an
    error of amplitude ``A`` on every joint, for each of :data:`AMPLITUDES`: ``(A, ρ)``."""
    if form.describing is None:
        return ()
    out = []
    for amp in AMPLITUDES:
        alpha, beta = form.describing(amp)
        out.append((amp, target_rho(dyn, form.scaled(alpha, beta), q_d, period_s, timing)))
    return tuple(out)


def target_of(
    dyn: Dynamics,
    form: LinearForm,
    q_d: Sequence[float],
    period_s: float,
    timing: Timing,
    held: tuple[int, ...] = (),
    reached: bool = False,
) -> Target:
    """Parts 2 to 4 at ``q_d``, the adaptation as ``form`` has it linearised."""
    M = target_matrix(dyn, form, q_d, period_s, timing)
    scan = describing_scan(dyn, form, q_d, period_s, timing)
    return Target(spectral_radius(M), scan, oscillation_rate(M, period_s), held, reached)


def describing_gain(s: Callable[[float], float], x: float, scale: float) -> float:
    """``N(X) / σ'(0)``: the describing function of the odd saturation ``s`` at amplitude
    ``X`` (the first Fourier coefficient of ``s(X sin t)`` over ``X``), relative to its
    slope at 0, by a 128-point rule (exact for the harmonics that matter)."""
    if x <= 0:
        return 1.0
    t = np.sin(np.linspace(0.0, 2.0 * math.pi, 129)[:-1])
    n = 2.0 * float(np.mean([s(x * v) * v for v in t])) / x
    return n / slope(s, 0.0, scale)


def regulation(
    model: Any,
    form: LinearForm,
    period_s: float,
    q_d: Sequence[float] | None,
    timing: Timing,
    reached: tuple[Sequence[float], tuple[int, ...]] | None = None,
) -> Regulation:
    """Both parts for a model (``model.dynamics()``: its ``H(q)``, or None for Property 1);
    ``reached``: the estimates where the rig's move, tried, settles, and those of them at a
    bound (:attr:`Regulation.reached`)."""
    dyn = model.dynamics()
    ranges, source = inertia_range(dyn, model.n, model.joint_ranges, model.property1)
    viscous = dyn.viscous if dyn is not None else _viscous_bound(model)
    joints = joint_margins(model.cfg.joints, form.loops, ranges, viscous, period_s, timing)
    target: Target | None = None
    rests: tuple[Target, ...] = ()
    end: Target | None = None
    if dyn is not None and q_d is not None:
        target = target_of(dyn, form, q_d, period_s, timing)
        rests = tuple(
            target_of(dyn, form.at_rest(ad), q_d, period_s, timing, held) for held, ad in form.rests
        )
        if reached is not None and form.at_estimates is not None:
            ad = form.at_estimates(reached[0])
            end = target_of(dyn, form.at_rest(ad), q_d, period_s, timing, reached[1], True)
    return Regulation(
        timing, period_s, joints, source, form.adaptation is not None, form.note, target, rests,
        end,
    )  # fmt: skip


def _viscous_bound(model: Any) -> tuple[float, ...]:
    """Without a model of friction, Property 1's smallest ``f_m``: the least damping."""
    p1 = model.property1
    return (p1.f_m,) * model.n


# --------------------------------------------------------------------------- Property 1


def printed_unit(v: float) -> float:
    """One unit of the last digit ``v`` is written with (``0.088`` → ``0.001``)."""
    text = repr(float(v))
    if "e" in text or "E" in text:
        mant, exp = text.lower().split("e")
        decimals = len(mant.split(".")[1]) if "." in mant else 0
        return 10.0 ** (int(exp) - decimals)
    return 10.0 ** -len(text.split(".")[1]) if "." in text else 1.0


def property1_of(dyn: Dynamics, n: int, ranges: Sequence[tuple[float, float]]) -> dict[str, float]:
    """``μ_m, μ_M`` (the extreme eigenvalues of ``H(q)`` over the joint ranges: sampled,
    then refined by a pattern search from the best sample) and ``f_m, f_M`` (the viscous
    friction's) that the model has."""
    key = ("property1", tuple(ranges))
    if key not in dyn.cache:
        dyn.cache[key] = _property1_of(dyn, n, ranges)
    return dict(dyn.cache[key])


def _property1_of(dyn: Dynamics, n: int, ranges: Sequence[tuple[float, float]]) -> dict[str, float]:
    from .bounds import sample_points

    pts, _ = sample_points(ranges, INERTIA_SAMPLES)

    def eig(q: Sequence[float], k: int) -> float:
        return float(np.linalg.eigvalsh(np.asarray(dyn.inertia(list(q)), dtype=float))[k])

    lo = np.array([r[0] for r in ranges])
    hi = np.array([r[1] for r in ranges])
    out = {}
    for key, k, sign in (("mu_m", 0, 1.0), ("mu_M", -1, -1.0)):
        best = min(pts, key=lambda q: sign * eig(q, k))
        x, fx = np.array(best, dtype=float), sign * eig(best, k)
        step = (hi - lo) / 20.0
        for _ in range(40):
            moved = False
            for i in range(n):
                for d in (-1.0, 1.0):
                    y = x.copy()
                    y[i] = min(max(y[i] + d * step[i], lo[i]), hi[i])
                    fy = sign * eig(y, k)
                    if fy < fx:
                        x, fx, moved = y, fy, True
            if not moved:
                step = step / 2.0
        out[key] = sign * fx
    out["f_m"], out["f_M"] = min(dyn.viscous), max(dyn.viscous)
    return out


def property1_findings(stated: Any, model: dict[str, float]) -> tuple[list[str], list[str]]:
    """``(refused, warned)``: a stated ``μ_m`` or ``f_m`` above the model's, or ``μ_M`` or
    ``f_M`` below it, is a bound that does not hold. Within half a unit of the figure's
    last written digit it is the model's value rounded (the paper's ``μ_m = 0.088`` for
    0.08775): warned; beyond, refused."""
    refused: list[str] = []
    warned: list[str] = []
    for key, lower in (("mu_m", True), ("mu_M", False), ("f_m", True), ("f_M", False)):
        s, m = float(getattr(stated, key)), model[key]
        if (s <= m) if lower else (s >= m):
            continue
        side = "above" if lower else "below"
        text = (
            f"robot.property1.{key} = {s:g} is {side} the model's {m:.6g} (from its H(q) and"
            " friction)"
        )
        (warned if abs(s - m) <= printed_unit(s) / 2 else refused).append(text)
    return refused, warned
