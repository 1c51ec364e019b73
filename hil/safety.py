"""The host's safety layer: clamp, plausibility, latched faults and the fault reaction.

Whatever the controller asks, the torque that goes on the wire is finite and
within ``τ_max,i ≤ T_i``. Stale feedback, implausible jumps, soft-limit
violations, non-finite values and drive faults latch a fault; once latched,
the configured reaction is applied and nothing moves again until
:meth:`Safety.reset` is called explicitly.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .config import MAX_SPEED_DEG_S, Vec, require
from .errors import ConfigError
from .protocols.state import DriveState

if TYPE_CHECKING:
    import numpy as np

    from .drives.base import JointIO
    from .model import RobotModel


class FaultReason(enum.IntEnum):
    NONE = 0
    FEEDBACK_LOST = 1
    NON_FINITE = 2
    POSITION_JUMP = 3
    SOFT_LIMIT = 4
    DRIVE_FAULT = 5
    DRIVE_TIMEOUT = 6
    OVERRUN = 7
    BUS_ERROR = 8
    CONTROLLER_STATE = 9
    DRIVE_STATE = 10
    SPOOFED_FEEDBACK = 11  # two different positions for one joint and cycle
    FOREIGN_MASTER = 12  # a SYNC, set-point or command this host did not send, or an RTR
    SETPOINT_MISMATCH = 13  # a drive reports applying other than this host's last set-point
    OVER_TEMPERATURE = 14  # a drive reports a temperature above safety.max_temperature_c
    DUPLICATE_FEEDBACK = 15  # a drive's replies arrive twice, request after request
    #: a joint whose transmission direction is unverified where its mirror image (the arm,
    #: were its sign wrong) is outside its soft limits
    UNVERIFIED_DIRECTION = 16
    #: the arm gained more energy than the torques sent could give it: a torque acting
    #: with the wrong sign (:class:`EnergyCheck`)
    TORQUE_SIGN = 17


class FaultReaction(enum.Enum):
    ZERO = "zero"  # zero torque, then disable
    DAMPING = "damping"  # bounded viscous braking from the measured motion, then disable


#: The longest the host may go without fresh positions before FEEDBACK_LOST latches:
#: ``stale_limit × period_s`` at most this. Blind, the arm runs on held torques: the
#: paper's arm, from rest at its torque bounds (150, 15 N m), turns up to about 77° in
#: 0.1 s (joint 2, its simulated plant), so a longer blind time is no feedback watchdog
#: any more. 100 ms is also the usual fieldbus watchdog default (EtherCAT's sync manager);
#: the fault matrix's real-time rows use 60 ms, the demo 12.5 ms.
MAX_BLIND_S = 0.1


#: The longest fault reaction (its drives enabled under zero or damping torque).
MAX_REACTION_S = 10.0


@dataclass(frozen=True)
class SafetyConfig:
    tau_max: Vec
    soft_limits_deg: tuple[tuple[float, float], ...]
    stale_limit: int = 3
    max_speed_deg_s: float = 1000.0
    fault_reaction: FaultReaction = FaultReaction.ZERO
    damping: Vec = ()
    damping_torque_max: Vec = ()
    reaction_time_s: float = 0.25
    overrun_limit: int = 0
    #: A drive reporting a higher temperature (°C, where its profile measures one) trips
    #: OVER_TEMPERATURE; 0: no host-side limit (the drive's own protection only).
    max_temperature_c: float = 0.0
    #: The energy balance (:class:`EnergyCheck`): its window, and how many joules the arm
    #: may gain beyond its slack before TORQUE_SIGN latches; 0: no check. The default, 2 J:
    #: clean runs of every shipped rig, real time beside CPU burners included, stayed at
    #: or below 0.21 J (bench/energy_peaks.py); a wrong transmission sign, which the soft
    #: limits for either sign guard, showed 1.2 to 2.1 J; a torque reversed against its
    #: encoder latches within 0.1 s, lockstep and real time (tests/test_energy_balance.py).
    energy_window_s: float = 0.1
    energy_margin_j: float = 2.0

    def __post_init__(self) -> None:
        n = len(self.tau_max)
        require(all(t > 0 for t in self.tau_max), "safety.tau_max must be all positive")
        require(len(self.soft_limits_deg) == n, f"safety.soft_limits_deg needs {n} [lo, hi] pairs")
        require(
            all(len(lim) == 2 and lim[0] < lim[1] for lim in self.soft_limits_deg),
            "safety.soft_limits_deg entries must be [lo, hi] with lo < hi",
        )
        require(self.stale_limit >= 1, "safety.stale_limit must be >= 1 cycle")
        require(self.max_speed_deg_s > 0, "safety.max_speed_deg_s must be positive")
        require(
            self.max_speed_deg_s <= MAX_SPEED_DEG_S,
            f"safety.max_speed_deg_s = {self.max_speed_deg_s:g} is beyond what an arm can move "
            f"(at most {MAX_SPEED_DEG_S:g} deg/s, 10 rev/s): the jump check would be off",
        )
        require(
            0 <= self.reaction_time_s <= MAX_REACTION_S,
            f"safety.reaction_time_s must be in [0, {MAX_REACTION_S:g}] s: through it the drives"
            " stay enabled with no controller",
        )
        require(self.overrun_limit >= 0, "safety.overrun_limit must be >= 0 (0 = count only)")
        require(0 < self.energy_window_s <= 1.0, "safety.energy_window_s must be in (0, 1] s")
        require(self.energy_margin_j >= 0, "safety.energy_margin_j must be >= 0 (0: no check)")
        require(
            0 <= self.max_temperature_c < 1000,
            "safety.max_temperature_c must be in [0, 1000) °C (0 = no host-side limit)",
        )
        if self.fault_reaction is FaultReaction.DAMPING:
            require(
                len(self.damping) == n and len(self.damping_torque_max) == n,
                f"safety.damping and safety.damping_torque_max need {n} entries for 'damping'",
            )
            require(
                all(0 < d <= t for d, t in zip(self.damping_torque_max, self.tau_max)),
                "safety.damping_torque_max must be in (0, tau_max]",
            )
            require(
                all(d >= 0 for d in self.damping),
                "safety.damping must be >= 0 N m s/rad: a negative one pushes the arm on",
            )

    def check_period(self, period_s: float) -> None:
        """Refuse a ``stale_limit`` that leaves the host blind for more than :data:`MAX_BLIND_S`."""
        blind = self.stale_limit * period_s
        require(
            blind <= MAX_BLIND_S * (1 + 1e-9),
            f"safety.stale_limit = {self.stale_limit} cycles of {period_s:g} s is {blind:.4g} s "
            f"without fresh positions, more than {MAX_BLIND_S:g} s "
            f"(at most {math.floor(MAX_BLIND_S / period_s * (1 + 1e-9))} cycles at this period)",
        )


def sign_proof_limits(
    limits_deg: Sequence[tuple[float, float]], verified: bool
) -> list[tuple[float, float]]:
    """The soft limits (degrees) that keep the arm inside its own whichever each joint's sign.

    A wrong transmission direction negates both the position read and the torque sent:
    the loop the host sees is unchanged and converges, while the arm goes to the mirror
    image ``−q`` of what the host sees (about the joint's zero; an offset measured at the
    zero pose is one for either sign). Until the directions are verified (``hil
    calibrate``) the host keeps ``q`` and ``−q`` inside ``[lo, hi]``: ``[max(lo, −hi),
    min(hi, −lo)]``, no narrower for symmetric limits. Raises :class:`ConfigError` when
    that is empty (limits that exclude the zero).
    """
    if verified:
        return [(lo, hi) for lo, hi in limits_deg]
    out = []
    for i, (lo, hi) in enumerate(limits_deg):
        a, b = max(lo, -hi), min(hi, -lo)
        if a > b:
            raise ConfigError(
                f"joint {i + 1}'s soft limits [{lo:g}, {hi:g}] deg exclude its zero: no pose "
                "is inside them for both signs of its unverified transmission direction "
                "(verify it: hil calibrate)"
            )
        out.append((a, b))
    return out


#: Where the velocities are the positions' central differences, a sample this late (a
#: fraction of the period) restarts the energy balance's window: its spans either side
#: differ by as much, and a difference over unequal spans errs in the acceleration.
LATE_SAMPLE = 0.5


def _at_limit(v: Sequence[float], limit: Sequence[float]) -> bool:
    """Whether a velocity is within 1 % of the largest its frames carry."""
    return any(abs(x) >= 0.99 * m for x, m in zip(v, limit))


class EnergyCheck:
    """The arm cannot gain more energy than the torques sent give it (passivity).

    Over the last ``window`` periods ``s..e``: ``ΔU + ΔKE ≤ W``, with ``W = Σ τ·Δq`` the
    work of the torques sent (each held over its period, acting ``delay`` periods after
    it went out), ``U = ϒ(q)θ`` the model's potential and ``KE = ½ q̇ᵀH(q)q̇`` from the
    model's inertia; friction only takes energy. The velocities: the drives' own, where
    every drive reports one with its position (MIT, moteus, ODrive, Robstride), else the
    central difference of the positions (so ``e`` is one sample old). The host does not
    know when a drive sampled, only that it was after the frame it answers went out (the
    SYNC, or a polled drive's last command) and before its reply came in: a difference
    takes the span between its two samples least favourable to the balance, the longest
    at ``e``, the shortest at ``s``. Timed by the SYNCs alone, clean real-time runs on a
    loaded machine broke the balance by up to 12 J (a polled drive samples when the last
    command arrives, up to a period before the SYNC's stamp). A torque that acts with the
    wrong sign (a drive's torque reversed against its encoder: the loop then pushes the
    arm away, into its soft limits) breaks the balance at twice the rate it pumps energy
    in. The slack: the potential's uncertainty ``Σ (θ_M − |θ|)·|Δϒ|``, a quarter of the
    kinetic energies (a difference's or a drive's estimate's error), ``Σ |τ_k −
    τ_{k−1}|·|Δq|`` (a set-point takes over when it arrives, within the period), and
    ``margin_j`` J. A wrong transmission sign (position and torque both reversed) keeps
    the host's balance, but where gravity tells the mirror image apart.
    """

    #: The kinetic energies' relative slack (a velocity's error).
    KE_SLACK = 0.25

    def __init__(
        self,
        model: RobotModel,
        inertia: Callable[[Sequence[float]], np.ndarray],
        delay: Sequence[int],
        window: int,
        margin_j: float,
    ) -> None:
        self.model, self.inertia = model, inertia
        self.n, self.p = model.n, model.p
        self.theta = list(model.theta)
        self.slack = [b - abs(t) for b, t in zip(model.cfg.theta_bound, model.theta)]
        self.delay = list(delay)
        self.window = window
        self.margin = margin_j
        self._tau = [[0.0] * self.n for _ in range(max(self.delay) + 2)]  # newest first
        size = window + 3  # s − 1 .. e + 1: the central differences at both ends
        self._q = [[0.0] * self.n for _ in range(size)]
        self._ups = [[0.0] * self.p for _ in range(size)]  # ϒ(q) of each sample
        self._w = [0.0] * size  # cumulative work at each sample
        self._dw = [0.0] * size  # cumulative bound of its error (when a torque took over)
        self._ke = [0.0] * size  # kinetic energy at each sample (once its next is in) ...
        self._ke_hi = [0.0] * size  # ... its least and its largest for the sample times
        self._t = [0.0] * size  # when each was sampled at the earliest ...
        self._tl = [0.0] * size  # ... and at the latest (its reply in)
        self._v = [0.0] * self.n
        self._len = 0  # samples since the last restart (at most size)
        #: The largest |velocity| the drives report (a joint's list; None: no bound): a
        #: sample with one at it is no sample (the arm may be faster), as a stale one.
        self.dq_limit: Sequence[float] | None = None
        self._k = 0  # the newest sample's slot in the rings
        self.peak = -math.inf  # the largest gain seen beyond the slack (J): the margin used

    def restart(self) -> None:
        """No fresh sample (or a fault): the next one starts a new window."""
        self._len = 0

    def sent(self, tau: Sequence[float]) -> None:
        ring = self._tau
        last = ring.pop()
        last[:] = tau
        ring.insert(0, last)

    def sample(
        self, q: Sequence[float], t: float, t_late: float, dq: Sequence[float] | None = None
    ) -> str:
        """Take this cycle's positions, sampled between ``t`` and ``t_late`` (s), and the
        drives' velocities measured with them where they report them (``dq``, rad/s: the
        kinetic energy then needs no sample times); what is wrong, or ''."""
        if dq is not None and self.dq_limit is not None and _at_limit(dq, self.dq_limit):
            self._len = 0
            return ""
        size, k = len(self._w), self._k
        nk = (k + 1) % size
        qn, qk = self._q[nk], self._q[k]
        qn[:] = q
        self._t[nk], self._tl[nk] = t, t_late
        self.model.potential_into(q, self._ups[nk])
        w = dw = 0.0
        if self._len:
            tau, d = self._tau, self.delay
            for i in range(self.n):
                # The torque sent d periods before this one acted, but for the time its
                # successor took to arrive: the one before it, then.
                step = q[i] - qk[i]
                held = tau[d[i]][i]
                w += held * step
                dw += abs((held - tau[d[i] + 1][i]) * step)
        self._w[nk] = self._w[k] + w if self._len else 0.0
        self._dw[nk] = self._dw[k] + dw if self._len else 0.0
        if dq is not None:
            self._ke[nk] = self._ke_hi[nk] = 0.5 * self._quadratic(q, dq)
        elif self._len >= 2:  # the previous sample's velocity, from its two neighbours
            kp = (k - 1) % size
            qp, v = self._q[kp], self._v
            shortest, longest = t - self._tl[kp], t_late - self._t[kp]
            for i in range(self.n):
                v[i] = q[i] - qp[i]
            ke = 0.5 * self._quadratic(qk, v)
            self._ke[k] = ke / (longest * longest) if longest > 0.0 else math.inf
            self._ke_hi[k] = ke / (shortest * shortest) if shortest > 0.0 else math.inf
        self._k = nk
        self._len = n = min(self._len + 1, size)
        # The newest sample with a kinetic energy (``e``) and the oldest since the restart
        # that has one, at most ``window`` periods before it (``s``).
        if dq is not None:
            e, back = nk, n - 1
        else:
            e, back = k, n - 3
        if back < 1:
            return ""
        s = (e - min(back, self.window)) % size
        us, ue = self._ups[s], self._ups[e]
        du = slack = 0.0
        for j in range(self.p):
            dy = ue[j] - us[j]
            du += dy * self.theta[j]
            slack += self.slack[j] * abs(dy)
        ke_s, ke_e = self._ke_hi[s], self._ke[e]
        slack += self.KE_SLACK * (ke_s + ke_e) + self._dw[e] - self._dw[s]
        gained = du + ke_e - ke_s - (self._w[e] - self._w[s]) - slack
        if gained > self.peak:
            self.peak = gained
        if gained <= self.margin:
            return ""
        return (
            f"the arm gained {gained:.2f} J more than the torques sent gave it in "
            f"{(e - s) % size} cycles (margin {self.margin:g} J): a torque acting with the wrong "
            "sign (a drive's torque reversed against its encoder, a wrong transmission "
            "direction?), or a push from outside"
        )

    def _quadratic(self, q: Sequence[float], v: Sequence[float]) -> float:
        """``vᵀ H(q) v``."""
        H = self.inertia(q).tolist()  # plain floats: a numpy element costs ~0.1 us
        out = 0.0
        for i in range(self.n):
            row, vi = H[i], v[i]
            for j in range(self.n):
                out += vi * row[j] * v[j]
        return out


class Safety:
    """Per-cycle checks in plain floats; the first fault wins and stays latched.

    ``directions_verified`` False: the soft limits are checked for the arm's mirror image
    too (:func:`sign_proof_limits`), a trip there is UNVERIFIED_DIRECTION.
    """

    def __init__(
        self, cfg: SafetyConfig, period_s: float, directions_verified: bool = True
    ) -> None:
        cfg.check_period(period_s)
        self.cfg = cfg
        self.n = len(cfg.tau_max)
        self.tau_max = list(cfg.tau_max)
        limits = sign_proof_limits(cfg.soft_limits_deg, directions_verified)
        self.lo = [math.radians(a) for a, _ in limits]
        self.hi = [math.radians(b) for _, b in limits]
        self.period_s = period_s
        self.max_speed = math.radians(cfg.max_speed_deg_s)
        self.reason = FaultReason.NONE
        self.faulted = False  # reason is not NONE; a plain attribute, read several times a cycle
        self.detail = ""
        self.clamp_events = 0
        self.stale_run = 0
        self.overrun_run = 0
        self.clamped = [False] * self.n
        self._q_prev: list[float] | None = None
        self._slot_prev = 0
        self._t_prev = 0.0
        self._asked_prev = math.inf  # the last fresh sample's span start (inf: none known)
        self._fault_cycles = 0
        self.energy: EnergyCheck | None = None  # set by the rig (not in a dry run)
        #: Cycles of the reaction, the trip's first: its torques act for reaction_time_s.
        self._reaction_cycles = math.ceil(cfg.reaction_time_s / period_s - 1e-9)

    def trip(self, reason: FaultReason, detail: str) -> bool:
        """Latch ``reason`` unless a fault is already latched; True when newly latched."""
        if self.faulted:
            return False
        self.reason = reason
        self.faulted = True
        self.detail = detail
        self._fault_cycles = 0
        return True

    def reset(self) -> None:
        self.reason = FaultReason.NONE
        self.faulted = False
        self.detail = ""
        self.stale_run = 0
        self.overrun_run = 0
        self._q_prev = None
        if self.energy is not None:
            self.energy.restart()

    def check_feedback(
        self,
        q: Sequence[float],
        all_fresh: bool,
        missing: str,
        slot: int,
        t_sync: float,
        sampled: tuple[float, float] | None = None,
        dq: Sequence[float] | None = None,
    ) -> None:
        """Stale data, jumps and soft limits (``missing`` names the silent joints); the
        drives sampled ``q`` within ``sampled`` (s, on a clock of its own: from its request
        out to its replies in; None: at ``t_sync``, as in lockstep), ``dq`` with it where
        they measure velocities (for :class:`EnergyCheck`).

        A jump is judged against the longest this sample and the last fresh one can be
        apart, not one period: the slots between them (skipped ones included), the time
        between their SYNCs (``t_sync``, on the loop's clock: a loop stalled after choosing
        its slot sends that slot's SYNC late, and the arm has moved on meanwhile), and in
        real time this one's ``sampled`` end minus the last one's start (one clock): a
        polled drive samples when its request reaches it, so the last one taken early in
        its span and this one late are more than a period apart. Judged by the SYNCs
        alone, a fast arm latched POSITION_JUMP when one cycle's requests were held up
        8 ms (tests/test_late_samples.py).
        """
        if not all_fresh:
            if self.energy is not None:
                self.energy.restart()
            self.stale_run += 1
            if self.stale_run >= self.cfg.stale_limit:
                self.trip(
                    FaultReason.FEEDBACK_LOST,
                    f"no fresh position from {missing} for {self.stale_run} cycles "
                    f"(limit {self.cfg.stale_limit})",
                )
            return
        apart = max((slot - self._slot_prev) * self.period_s, t_sync - self._t_prev)
        if sampled is not None and sampled[1] - self._asked_prev > apart:
            apart = sampled[1] - self._asked_prev
        span = self.max_speed * apart
        self.stale_run = 0
        prev, lo, hi, finite = self._q_prev, self.lo, self.hi, math.isfinite
        for i in range(self.n):
            v = q[i]
            if not finite(v):
                self.trip(FaultReason.NON_FINITE, f"joint {i + 1} position is {v}")
                return
            if prev is not None and abs(v - prev[i]) > span:
                self.trip(
                    FaultReason.POSITION_JUMP,
                    f"joint {i + 1} jumped {math.degrees(v - prev[i]):+.2f} deg between samples "
                    f"at most {apart * 1e3:.2f} ms apart (limit {math.degrees(span):.2f} deg)",
                )
                return
            if not lo[i] <= v <= hi[i]:
                self._limit_trip(i, v)
                return
        e = self.energy
        if e is not None and not self.faulted:
            late = dq is None and t_sync - slot * self.period_s > LATE_SAMPLE * self.period_s
            if prev is None or slot != self._slot_prev + 1 or late:
                e.restart()  # a skipped slot (no SYNC, no torque for it), a late sample
            a, b = (t_sync, t_sync) if sampled is None else sampled
            why = e.sample(q, a, b, dq)
            if why:
                self.trip(FaultReason.TORQUE_SIGN, why)
        if prev is None:
            self._q_prev = list(q)
        else:
            prev[:] = q
        self._slot_prev = slot
        self._t_prev = t_sync
        self._asked_prev = math.inf if sampled is None else sampled[0]

    def _limit_trip(self, i: int, v: float) -> None:
        a, b = self.cfg.soft_limits_deg[i]
        deg = math.degrees(v)
        if a <= deg <= b:  # inside its own limits: its mirror image is not
            self.trip(
                FaultReason.UNVERIFIED_DIRECTION,
                f"joint {i + 1} at {deg:.2f} deg: were its transmission direction wrong, the "
                f"arm would be at {-deg:.2f} deg, outside its soft limits [{a:g}, {b:g}] deg "
                "(directions unverified: hil calibrate)",
            )
        else:
            self.trip(
                FaultReason.SOFT_LIMIT,
                f"joint {i + 1} at {deg:.2f} deg is outside its soft limits [{a:g}, {b:g}] deg",
            )

    def check_io(self, io: JointIO, dry_run: bool) -> None:
        """What the drives and the bus report, as faults: the I/O-to-fault policy.

        Something on the bus that is not our drives answering us (a forged position,
        another master, a drive acknowledging other than our set-point: named first, as
        it is what a drive fault that follows would be blamed on); a drive's own FAULT or
        TIMEOUT; a drive that left ENABLED on its own (reboot, local disable: it no
        longer obeys, so the others must not go on as if the arm were controlled);
        bus-off; sends failing for ``stale_limit`` frames in a row.
        """
        if self.faulted:
            return
        b = io.bus_fault
        if b is not None:
            self.trip(b.reason, b.text)
            return
        f = io.drive_fault
        if f is not None:
            timeout = f.state is DriveState.TIMEOUT
            self.trip(FaultReason.DRIVE_TIMEOUT if timeout else FaultReason.DRIVE_FAULT, f.text)
            return
        temps, limit = io.temp_c, self.cfg.max_temperature_c
        if temps is not None and limit:
            for i, c in enumerate(temps):
                if c > limit:  # NaN (not measured) never is
                    self.trip(
                        FaultReason.OVER_TEMPERATURE,
                        f"drive of joint {i + 1} reports {c:.1f} °C, above "
                        f"safety.max_temperature_c = {limit:g} °C",
                    )
                    return
        states = io.drive_state
        if not dry_run and states.count(DriveState.ENABLED) != len(states):
            for i, st in enumerate(states):
                if st is not DriveState.ENABLED:
                    self.trip(
                        FaultReason.DRIVE_STATE,
                        f"drive of joint {i + 1} left ENABLED: it reports {st.name}",
                    )
                    return
        if io.bus_off:
            self.trip(FaultReason.BUS_ERROR, "CAN bus-off")
        elif io.send_failing >= self.cfg.stale_limit:
            self.trip(FaultReason.BUS_ERROR, f"CAN send failing for {io.send_failing} frames")

    def check_overrun(self, overrun: bool) -> None:
        self.overrun_run = self.overrun_run + 1 if overrun else 0
        limit = self.cfg.overrun_limit
        if limit and self.overrun_run >= limit:
            self.trip(FaultReason.OVERRUN, f"{self.overrun_run} overruns in a row (limit {limit})")

    def clamp_into(self, u: Sequence[float], tau: list[float]) -> None:
        """``tau = clamp(u, ±τ_max)``; a non-finite ``u`` trips a fault and gives zero."""
        clamped, tau_max, finite = self.clamped, self.tau_max, math.isfinite
        any_clamped = False
        for i in range(self.n):
            v = u[i]
            m = tau_max[i]
            if not finite(v):
                self.trip(FaultReason.NON_FINITE, f"controller output u{i + 1} is {v}")
                for k in range(self.n):
                    tau[k] = 0.0
                return
            if v > m:
                tau[i] = m
                clamped[i] = any_clamped = True
            elif v < -m:
                tau[i] = -m
                clamped[i] = any_clamped = True
            else:
                tau[i] = v
                clamped[i] = False
        if any_clamped:
            self.clamp_events += 1
        if self.energy is not None:
            self.energy.sent(tau)

    def reaction_into(self, velocity: Sequence[float] | None, tau: list[float]) -> bool:
        """The latched fault's torque; False once the reaction is over (then disable), with
        ``tau`` zero: what the loop sends after that goes to drives it is disabling."""
        self._fault_cycles += 1
        cfg = self.cfg
        active = self._fault_cycles <= self._reaction_cycles
        for i in range(self.n):
            self.clamped[i] = False
            tau[i] = 0.0
        if active and cfg.fault_reaction is FaultReaction.DAMPING and velocity is not None:
            for i in range(self.n):
                v = velocity[i]
                if math.isfinite(v):
                    lim = cfg.damping_torque_max[i]
                    t = -cfg.damping[i] * v
                    tau[i] = lim if t > lim else (-lim if t < -lim else t)
        return active
