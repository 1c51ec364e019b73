"""The paper's tuning conditions, checked before anything runs.

(3a) ``θ_j < M_aj`` against the robot's stated bound of θ (Remark 1: only a bound is
known); (3b) ``B^Ma_gi < T_i``; (5) ``M_Pi + M_Di < T_i − B^Ma_gi``, with ``B^Ma_gi =
Σ_j B_Gij M_aj`` on regressor bounds checked against ``sup |G_ij|`` (:mod:`hil.bounds`):
together they make ``|u_i| < T_i`` hold always, so they refuse a config. So do the
discrete-time conditions of the Euler-discretised auxiliary dynamics at the sample
period (:mod:`hil.discrete`), warned near their edge. (8) ``ε < ε_M`` is only
sufficient (the experiment uses ε = 3 ≫ ε_M, Remark 1), so it warns; so does a target
where Corollary 1's ``G(q_d)ᵀG(q_d)`` is singular or ill-conditioned.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from .bounds import regressor_sup
from .config import RobotConfig
from .discrete import Margin, margins_l00, margins_sk97, margins_spsdc_ga, verdict
from .errors import ConfigError, TuningError
from .model import RobotModel, make_model
from .regulation import (
    RHO_REFUSE,
    SETTLE_RATE,
    Regulation,
    Timing,
    property1_findings,
    property1_of,
    regulation,
)
from .saturation import make_saturation
from .trial import Move

if TYPE_CHECKING:
    from .controllers.base import Gains
    from .controllers.l00 import L00Gains
    from .controllers.sk97 import Sk97Gains
    from .controllers.spsdc_ga import SpsdcGaGains

COND_LIMIT = 1e3  # cond(G(q_d)ᵀG(q_d)) above which Corollary 1 is reported as not expected


@dataclass(frozen=True)
class TuningReport:
    controller: str
    input_bound: tuple[float, ...] | None  # guaranteed bound of |u_i|, None if there is none
    torque_bounds: tuple[float, ...]
    gravity_bound: tuple[float, ...] = ()  # B^Ma_gi
    epsilon: float | None = None
    epsilon_max: float | None = None  # ε_M of (8)
    epsilon_parts: dict[str, float] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    joints: tuple[str, ...] = ()
    regressor_bounds: tuple[tuple[float, ...], ...] = ()  # the B_Gij certified with
    regressor_bounds_source: str = ""
    theta_bound: tuple[float, ...] = ()  # the known bound (3a) was checked against
    theta_bound_source: str = ""
    adaptation_bounds: tuple[float, ...] = ()  # M_a
    period_s: float | None = None
    discrete: tuple[Margin, ...] = ()
    gram_condition: float | None = None  # cond(G(q_d)ᵀG(q_d)) of Corollary 1
    robot_notes: tuple[str, ...] = ()  # how the robot model obtained what it computed
    regulation: Regulation | None = None  # the sampled-data conditions (hil.regulation)
    move: Move | None = None  # the rig's move tried (hil.trial), where check was given it

    def lines(self) -> list[str]:
        out = [f"{self.controller}: torque bounds T = {_fmt(self.torque_bounds)} N m"]
        out.extend(f"  robot: {note}" for note in self.robot_notes)
        if self.regressor_bounds:
            rb = "(" + ", ".join(_fmt(r) for r in self.regressor_bounds) + ")"
            out.append(f"  B_G = {rb}: {self.regressor_bounds_source}")
        if self.theta_bound:
            out.append(
                f"  (3a) theta bound {_fmt(self.theta_bound)} N m ({self.theta_bound_source})"
                f" < M_a = {_fmt(self.adaptation_bounds)} N m"
            )
        if self.input_bound is None:
            out.append("  |u| has no a-priori bound (parameter estimate unbounded)")
        else:
            adaptive = self.controller == "spsdc-ga"
            label = "B^Ma_g" if adaptive else "B_g(theta_e)"
            held = "; (3b), (5) hold: |u| < T always" if adaptive else ""
            out.append(f"  per joint [N m]: {label}, |u| bound, T, margin T - |u| bound{held}")
            heads = [f"joint {i + 1} ({name}):" for i, name in enumerate(self.joints)]
            w = max(map(len, heads), default=0)
            for h, b, u, t in zip(heads, self.gravity_bound, self.input_bound, self.torque_bounds):
                out.append(f"  {h:<{w}} {b:>8.4g} {u:>8.4g} {t:>8.4g} {t - u:>8.4g}")
        if self.discrete and self.period_s is not None:
            out.append(
                f"  discrete time at T_s = {self.period_s * 1e3:g} ms (explicit Euler: stable for"
                " T_s lambda < 2):"
            )
            out.extend(f"    {m.line()}, rate {m.rate:.4g} 1/s" for m in self.discrete)
        if self.regulation is not None:
            out.extend(self.regulation.lines())
        if self.move is not None:
            out.append(self.move.line())
        if self.gram_condition is not None:
            out.append(
                f"  Corollary 1: cond(G(q_d)^T G(q_d)) = {self.gram_condition:.3g}"
                f" (theta_hat -> theta expected below {COND_LIMIT:g})"
            )
        if self.epsilon_max is not None:
            parts = ", ".join(f"{k} = {v:.3g}" for k, v in self.epsilon_parts.items())
            out.append(f"  eps = {self.epsilon:g}, eps_M = {self.epsilon_max:.3g} ({parts})")
        out.extend(f"  warning: {w}" for w in self.warnings)
        return out


def clamp_warnings(report: TuningReport, tau_max: Sequence[float]) -> list[str]:
    """Joints whose guaranteed |u| bound is above the host's ``safety.tau_max``: allowed (a
    low limit is how a rig is commissioned), but there the host clamp may cut ``u``, and
    the certificate's premise that the arm gets the torque the law asks for is gone."""
    if report.input_bound is None:
        return []
    return [
        f"safety.tau_max[{i}] = {tm:g} N m is below joint {i + 1}'s guaranteed |u| bound "
        f"{u:.4g} N m: the host clamp may cut u there, and the certificate assumes it does not"
        for i, (u, tm) in enumerate(zip(report.input_bound, tau_max))
        if u > tm
    ]


def _fmt(v: Sequence[float]) -> str:
    return "(" + ", ".join(f"{x:.4g}" for x in v) + ")"


def _regressor_source(robot: RobotConfig, model: RobotModel) -> str:
    if robot.regressor_bounds is not None:
        return "robot.regressor_bounds, checked >= sup |G_ij(q)|"
    sup = regressor_sup(model)
    where = "robot.joint_ranges_deg" if robot.joint_ranges_deg is not None else "all angles"
    how = "exact" if sup.exact else f"sampled + {100 * sup.margin:g} % margin"
    return f"computed sup |G_ij(q)| over {where} ({how})"


def _discrete(
    model: RobotModel,
    gains: Any,
    period_s: float | None,
    q_d: Sequence[float] | None,
    margins: Any,
) -> tuple[tuple[Margin, ...], tuple[str, ...]]:
    if period_s is None:
        return (), ()
    found = margins(model, gains, period_s, q_d)
    return tuple(found), verdict(gains.kind, found, period_s)


def _corollary_1(model: RobotModel, q_d: Sequence[float]) -> tuple[float, tuple[str, ...]]:
    """cond(G(q_d)ᵀG(q_d)), and a warning where θ̂ → θ cannot be expected (footnote 9)."""
    Gd = np.array(model.regressor(q_d))
    sv = np.linalg.svd(Gd, compute_uv=False)
    rank_deficient = model.p > model.n or sv.min() <= sv.max() * 1e-12
    cond = math.inf if rank_deficient else float((sv.max() / sv.min()) ** 2)
    if cond <= COND_LIMIT:
        return cond, ()
    at = ", ".join(f"{math.degrees(v):.4g}" for v in q_d)
    kind = "singular" if math.isinf(cond) else f"ill-conditioned (cond = {cond:.3g})"
    return cond, (
        f"Corollary 1: G(q_d)^T G(q_d) is {kind} at q_d = ({at}) deg: theta_hat -> theta cannot"
        " be expected there (q_bar -> 0 still holds)",
    )


def check_spsdc_ga(
    robot: RobotConfig,
    g: SpsdcGaGains,
    period_s: float | None = None,
    q_d: Sequence[float] | None = None,
) -> TuningReport:
    model = make_model(robot)
    T = robot.torque_bounds
    theta_bound = robot.theta_bound
    for j, (th, ma) in enumerate(zip(theta_bound, g.M_a)):
        if not th < ma:
            raise TuningError(
                f"spsdc-ga parameter {j + 1}: (3a) theta_{j + 1} < M_a{j + 1} fails: "
                f"|theta_{j + 1}| may reach {th:.4g} ({robot.theta_bound_source}) "
                f">= M_a{j + 1} = {ma:g}"
            )
    bg = model.gravity_bound(g.M_a)
    for i, (name, b, t) in enumerate(zip(robot.joints, bg, T)):
        if not b < t:
            raise TuningError(
                f"spsdc-ga joint {i + 1} ({name}): (3b) B^Ma_g{i + 1} < T_{i + 1} fails: "
                f"B^Ma_g = {b:g} >= T = {t:g} N m"
            )
    for i, (name, mp, md, b, t) in enumerate(zip(robot.joints, g.M_P, g.M_D, bg, T)):
        if not mp + md < t - b:
            raise TuningError(
                f"spsdc-ga joint {i + 1} ({name}): (5) M_P + M_D < T - B^Ma_g fails: "
                f"{mp:g} + {md:g} = {mp + md:g} >= {t:g} - {b:g} = {t - b:g} N m"
            )
    discrete, warnings = _discrete(model, g, period_s, q_d, margins_spsdc_ga)
    p1 = robot.property1
    if p1 is None:
        raise TuningError("robot.property1: missing (needed for (8))")
    dP = [make_saturation(g.sat_P, m).dmax for m in g.M_P]
    beta_P = max(d * k for d, k in zip(dP, g.K_P))
    B_P = math.sqrt(sum(m * m for m in g.M_P))
    beta_M = p1.k_c * B_P + p1.mu_M * beta_P
    beta_m = min(a / (b * kd) for a, b, kd in zip(g.A, g.B, g.K_D))
    parts = {
        "eps0": math.sqrt(p1.mu_m / (beta_P * p1.mu_M**2)),
        "eps1": p1.f_m / (beta_M + p1.f_M**2 / 2.0),
        "eps2": 2.0 * beta_m,
    }
    eps_max = min(parts.values())
    if not g.epsilon < eps_max:
        warnings += (
            f"(8) eps < eps_M does not hold (eps = {g.epsilon:g} >= eps_M = {eps_max:.3g}); "
            "it is sufficient, not necessary (paper Remark 1), so this is allowed",
        )
    cond = None
    if q_d is not None:
        cond, more = _corollary_1(model, q_d)
        warnings += more
    return TuningReport(
        "spsdc-ga",
        tuple(mp + md + b for mp, md, b in zip(g.M_P, g.M_D, bg)),
        T,
        tuple(bg),
        g.epsilon,
        eps_max,
        parts,
        warnings,
        joints=robot.joints,
        regressor_bounds=model.regressor_bounds,
        regressor_bounds_source=_regressor_source(robot, model),
        theta_bound=theta_bound,
        theta_bound_source=robot.theta_bound_source,
        adaptation_bounds=g.M_a,
        period_s=period_s,
        discrete=discrete,
        gram_condition=cond,
        robot_notes=robot.notes,
    )


def check_sk97(
    robot: RobotConfig,
    g: Sk97Gains,
    period_s: float | None = None,
    q_d: Sequence[float] | None = None,
) -> TuningReport:
    model = make_model(robot)
    theta_e = [g.theta_bias * t for t in robot.theta]
    bg = model.gravity_bound(theta_e)
    bound = tuple(mp + md + b for mp, md, b in zip(g.M_P, g.M_D, bg))
    discrete, warnings = _discrete(model, g, period_s, q_d, margins_sk97)
    warnings += tuple(
        f"joint {i + 1}: |u| may reach {b:g} >= T = {t:g} N m (the actuator will saturate)"
        for i, (b, t) in enumerate(zip(bound, robot.torque_bounds))
        if not b < t
    )
    return TuningReport(
        "sk97",
        bound,
        robot.torque_bounds,
        tuple(bg),
        warnings=warnings,
        joints=robot.joints,
        period_s=period_s,
        discrete=discrete,
    )


def check_l00(
    robot: RobotConfig,
    gains: L00Gains,
    period_s: float | None = None,
    q_d: Sequence[float] | None = None,
) -> TuningReport:
    discrete, warnings = _discrete(make_model(robot), gains, period_s, q_d, margins_l00)
    return TuningReport(
        "l00",
        None,
        robot.torque_bounds,
        warnings=(
            *warnings,
            "L00's estimate is unbounded, so is u: the actuator bound may be reached",
        ),
        joints=robot.joints,
        period_s=period_s,
        discrete=discrete,
    )


def check(
    robot: RobotConfig,
    gains: Gains,
    period_s: float | None = None,
    q_d: Sequence[float] | None = None,
    timing: Timing | None = None,
    move: Move | None = None,
) -> TuningReport:
    """Refuse a config that breaks a guarantee; report bounds, margins and warnings otherwise.

    Each controller plug-in brings its own check (``ControllerPlugin.check``). ``period_s``
    enables the discrete-time conditions, ``q_d`` the target-dependent ones (Corollary 1,
    the adaptation loop at the target rather than its bound for any target). With a
    period, the sampled-data conditions of :mod:`hil.regulation` follow, at the rig's
    ``timing`` (its drive profiles' delays, :meth:`hil.runconfig.RunConfig.loop_timing`;
    None: the CAN-free loop's, no delay). With the rig's ``move`` tried (:mod:`hil.trial`),
    a move that does not settle or trips ``[safety]`` refuses, and the conditions are
    judged at the equilibrium it settles at.
    """
    from .plugins import controllers

    plugin = controllers.get(gains.kind)
    report = plugin.check(robot, gains, period_s, q_d)
    model = make_model(robot)
    report = replace(report, warnings=(*report.warnings, *_property1(model)))
    if period_s is None:
        return report
    if plugin.linear is None:
        return replace(
            report,
            warnings=(
                *report.warnings,
                f"controller {gains.kind!r} gives no linear form (ControllerPlugin.linear):"
                " regulation at the sampling period and delay is not checked",
            ),
        )
    timing = timing or Timing.uniform(robot.n, 0, 0, "no drive profile: the CAN-free loop")
    if model.dynamics() is None and model.property1 is None:
        return replace(
            report,
            warnings=(
                *report.warnings,
                "regulation at the sampling period and delay is not checked: the robot model"
                " has no H(q) and the robot file no [robot.property1]",
            ),
        )
    reached = None
    if move is not None and move.trial.settled and move.trial.theta_hat_end:
        reached = (move.trial.theta_hat_end, move.trial.held)
    form = plugin.linear(model, gains, period_s, q_d)
    reg = regulation(model, form, period_s, q_d, timing, reached)
    warned = judge(reg, move)
    return replace(report, regulation=reg, move=move, warnings=(*report.warnings, *warned))


def _property1(model: RobotModel) -> tuple[str, ...]:
    """The stated Property 1 against the model's ``H(q)`` and friction, where it has them
    (as stated regressor bounds are checked): a wrong bound refuses, a rounded one warns."""
    dyn, stated = model.dynamics(), model.property1
    if dyn is None or stated is None:
        return ()
    refused, warned = property1_findings(stated, property1_of(dyn, model.n, model.joint_ranges))
    if refused:
        raise ConfigError(f"{refused[0]}: a Property 1 bound must hold for the model")
    return tuple(f"{w}: rounded, within half its last digit" for w in warned)


def judge(reg: Regulation, move: Move | None = None) -> tuple[str, ...]:
    """Refuse (:class:`TuningError`) what :meth:`Regulation.judged` refuses (at the
    equilibrium the tried move settles at, if it does), or a ``move`` that does not settle
    or trips the rig's ``[safety]``; warnings for the rest flagged, a loop too slow to settle among
    them (``regulation: too slow``; where the move settles, only a warning that a
    disturbance would settle slowly)."""
    refused, warned, slow = reg.judged()
    at = f"T_s = {reg.period_s * 1e3:g} ms, {reg.timing.text()}"
    moved = move.findings() if move is not None else []
    if refused:
        what, rho, _ = max(refused, key=lambda c: c[1])
        agrees = f"; the simulated move agrees: {moved[0]}" if moved else ""
        if move is not None and move.trial.settled:
            agrees = "; the simulated move settles within its run, but does not stay there"
        raise TuningError(
            f"regulation: {what} has rho = {rho:.4f} >= {RHO_REFUSE:g} at {at}: the sampled loop"
            " is unstable at its equilibrium and cannot settle there (it limit-cycles); lower"
            f" K_D or K_P, or sample faster{agrees}"
        )
    if moved and move is not None and move.binding:
        raise TuningError(f"regulation: the move at {at}: {moved[0]}")
    settles = move is not None and move.trial.settled
    return (
        *(f"regulation: the move at {at}: {m}" for m in moved),
        *(
            f"regulation: {w} has rho = {rho:.4f} >= {RHO_REFUSE:g} at {at}: {why}"
            for w, rho, why in warned
        ),
        *(
            f"regulation: {w} decays at {rate:.3g} 1/s < {SETTLE_RATE:g} at {at}: the move"
            " settles, but an oscillation a disturbance excites there settles slowly"
            if settles
            else f"regulation: too slow: {w} decays at {rate:.3g} 1/s < {SETTLE_RATE:g} at {at}:"
            f" {why}"
            for w, rate, why in slow
        ),
    )
