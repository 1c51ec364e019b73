"""Does ``hil check``'s regulation condition tell gains that settle from gains that do not?

Random SP-SDc-ga gain sets around the shipped ones (per entry, log-uniform: K_P ×0.3–3,
K_D ×0.2–50, A and B ×0.3–3, Γ ×0.1–10; ε in 0.3–30), each checked and run at every
period and actuation delay asked for. A run is the project's CAN-free closed loop for
12 s from the experiment's start to its target (:mod:`hil.batch` for the paper's 2-DOF
arm, every set of one period in one batch, tested equal to the scalar loop; the scalar
loop run by run on every core for the 3-DOF URDF arm, ``--arm arm3dof``); it
**settles** when every joint ends within 1° of its target and swings by at most 0.2°
peak to peak over the last 2 s. The verdict is :func:`hil.tuning.check` at that period
and delay: refused (a :class:`TuningError`), warned (a ``regulation:`` warning) or
accepted. Prints, per period and delay, how many sets the torque-bound conditions alone
accept, and of those: accepted and settled, accepted and not settled, refused though
settled, refused and not settled; then the totals with the two rates the issue bounds
(accepted but not settled ≤ 5 %, settled but refused ≤ 15 %), and the ρ of the worst
accepted run that did not settle. Exits 1 when a bound is broken.

    python bench/regulation_campaign.py [--sets 200] [--seed 1] [--periods 2.5,5,10]
                                        [--delays 0,1] [--duration 12] [--arm arm3dof]
                                        [--held]

``--held`` runs the accepted cases again on the scalar loop and follows their estimates:
how many that settle still hold one at its bound at the end, how many that do not had
one leave its bound late in the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil import batch, trial
from hil.config import Experiment
from hil.controllers import make_controller
from hil.errors import TuningError
from hil.loaders import load_experiment
from hil.model import make_model
from hil.plugins import controllers, load_simulator
from hil.regulation import Timing
from hil.tuning import check

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENT = ROOT / "config" / "experiment_paper.toml"
SETTLE_DEG, SWING_DEG, TAIL_S = 1.0, 0.2, 2.0
#: The draw of the issue: per-entry factor ranges (log-uniform) and ε's own range.
FACTORS = {"K_P": (0.3, 3.0), "K_D": (0.2, 50.0), "A": (0.3, 3.0), "B": (0.3, 3.0)}
GAMMA, EPSILON = (0.1, 10.0), (0.3, 30.0)


def draw(base: object, rng: np.random.Generator) -> object:
    def scaled(v: Sequence[float], lo_hi: tuple[float, float]) -> tuple[float, ...]:
        lo, hi = np.log(lo_hi[0]), np.log(lo_hi[1])
        return tuple(float(x * np.exp(rng.uniform(lo, hi))) for x in v)

    fields = {k: scaled(getattr(base, k), r) for k, r in FACTORS.items()}
    fields["Gamma"] = scaled(base.Gamma, GAMMA)
    fields["epsilon"] = float(np.exp(rng.uniform(np.log(EPSILON[0]), np.log(EPSILON[1]))))
    return dataclasses.replace(base, **fields)  # type: ignore[type-var]


@dataclass(frozen=True)
class Case:
    period_s: float
    delay: int
    torque_ok: bool  # the torque-bound conditions (the controller's own check) accept it
    verdict: str  # "accept", "warn", "slow", "refuse" (hil.tuning.check at this period and delay)
    rho: float  # the worst ρ check computed (nan: it refused before the condition)
    settled: bool
    final_deg: float
    swing_deg: float
    set_index: int = -1  # which drawn set (campaign order)


def verdict(
    exp: Experiment, g: object, period_s: float, delay: int, move_s: float = 0.0
) -> tuple[bool, str, float]:
    """Whether the torque-bound conditions accept ``g``, and hil check's verdict and ρ;
    with ``move_s``, check is given the move tried for that long on the nominal model, as
    ``hil check`` of a run config does (binding, no ``[safety]`` limits)."""
    try:
        controllers.get("spsdc-ga").check(exp.robot, g, period_s, exp.q_d)
    except TuningError:
        return False, "refuse", math.nan
    timing = Timing.uniform(exp.robot.n, delay)
    move = None
    if move_s > 0:
        t = trial.run(exp.robot, g, period_s, exp.q0, exp.q_d, delay, move_s, SETTLE_DEG)  # type: ignore[arg-type]
        move = trial.Move(t, SETTLE_DEG, tuple(math.degrees(v) for v in exp.q0), timing.text())
    try:
        rep = check(exp.robot, g, period_s, exp.q_d, timing, move)  # type: ignore[arg-type]
    except TuningError as exc:
        rho = float(str(exc).split("rho = ")[1].split()[0]) if "rho = " in str(exc) else math.nan
        return True, "refuse", rho
    assert rep.regulation is not None
    rho = rep.regulation.worst()[1]
    if any(w.startswith("regulation: too slow") for w in rep.warnings):
        return True, "slow", rho
    warned = any(w.startswith("regulation:") for w in rep.warnings)
    return True, "warn" if warned else "accept", rho


def perturbed(exp: Experiment, rng: np.random.Generator, frac: float) -> Experiment:
    """The 2-DOF arm's ``[robot.plant]`` off its model: masses, inertias and the centres of
    mass each × U(1 − frac, 1 + frac), viscous friction × U(1 − 2 frac, 1 + 2 frac)."""
    pl = exp.robot.plant

    def u(k: float = 1.0) -> float:
        return float(rng.uniform(1.0 - k * frac, 1.0 + k * frac))

    plant = dataclasses.replace(
        pl, m1=pl.m1 * u(), m2=pl.m2 * u(), I1=pl.I1 * u(), I2=pl.I2 * u(), lc1=pl.lc1 * u(),
        lc2=pl.lc2 * u(), viscous=tuple(v * u(2.0) for v in pl.viscous),
    )  # fmt: skip
    return dataclasses.replace(exp, robot=dataclasses.replace(exp.robot, plant=plant))


def simulate(
    exp: Experiment,
    sets: Sequence[object],
    period_s: float,
    delays: Sequence[int],
    dur: float,
    rigs: Sequence[Experiment] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Every set at every delay in one batch: final |error| and swing (deg), set × delay ×
    joint; ``rigs``: each set's arm where it is not the model's (``--perturb``)."""
    model = make_model(exp.robot)
    cs = [make_controller(model, g, period_s, exp.q_d) for d in delays for g in sets]
    size = len(cs)
    sim = load_simulator()
    robots = [(rigs[s] if rigs else exp).robot for s in range(len(sets))]
    arms = [sim.make_plant(r) for _ in delays for r in robots]
    arm = batch.ArmBatch.of(arms, exp.robot.torque_bounds)
    bc = batch.BatchSpsdcGa(cs[0], size, cs)  # type: ignore[arg-type]
    if any(d not in (0, 1) for d in delays):
        raise SystemExit("the batched loop models a delay of 0 or 1 period")
    z = np.zeros((exp.robot.n, size))
    q0 = np.repeat(np.asarray(exp.q0, dtype=float)[:, None], size, axis=1)
    inputs = batch.Draws(
        q0=q0,
        dq0=z.copy(),
        q_c0=z.copy(),
        phi_c0=z.copy(),
        encoder_counts=np.zeros(size, dtype=np.int64),
        torque_lsb=np.zeros(size),
        delay=np.array([d == 1 for d in delays for _ in sets]),
    )
    steps = round(dur / period_s)
    res = batch.closed_loop(bc, arm, inputs, steps, math.radians(SETTLE_DEG), record=True)
    assert res.q is not None
    tail = res.q[-round(TAIL_S / period_s) :] - np.asarray(exp.q_d)[None, :, None]
    swing = np.degrees(tail.max(axis=0) - tail.min(axis=0))  # joint × sample
    final = np.degrees(np.abs(res.final_error))
    bad = ~res.finite
    swing[:, bad], final[:, bad] = np.inf, np.inf
    shape = (exp.robot.n, len(delays), len(sets))
    return final.reshape(shape).transpose(2, 1, 0), swing.reshape(shape).transpose(2, 1, 0)


def _one_scalar(args: tuple[Experiment, object, float, int, float]) -> tuple[float, float]:
    """One set, period and delay on the scalar closed loop (an arm with no batched form)."""
    from hil.experiment import closed_loop

    exp, g, period_s, delay, dur = args
    ctrl = make_controller(make_model(exp.robot), g, period_s, exp.q_d)
    plant = load_simulator().make_plant(exp.robot)
    steps = round(dur / period_s)
    tr = closed_loop(ctrl, plant, exp.q0, steps, exp.robot.torque_bounds, actuation_delay=delay)
    err = np.degrees(tr.q - np.asarray(exp.q_d))
    if not np.isfinite(err).all():
        return math.inf, math.inf
    tail = err[-round(TAIL_S / period_s) :]
    return float(np.abs(err[-1]).max()), float((tail.max(axis=0) - tail.min(axis=0)).max())


def simulate_scalar(
    exp: Experiment,
    sets: Sequence[object],
    period_s: float,
    delays: Sequence[int],
    dur: float,
    rigs: Sequence[Experiment] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simulate` run by run on every core: final |error| and swing, set × delay."""
    from multiprocessing import get_context

    if rigs:
        raise SystemExit("--perturb: the 2-DOF arm's plant only")
    jobs = [(exp, g, period_s, d, dur) for g in sets for d in delays]
    with get_context("spawn").Pool() as pool:
        got = pool.map(_one_scalar, jobs, chunksize=4)
    arr = np.array(got).reshape(len(sets), len(delays), 2)
    return arr[:, :, :1], arr[:, :, 1:]


def load_arm(name: str) -> Experiment:
    """``arm2dof``: the paper's experiment; ``arm3dof``: the shipped 3-DOF URDF rig's
    robot, gains, start and target (``config/arm3dof.toml``)."""
    if name == "arm2dof":
        return load_experiment(EXPERIMENT)
    from hil.runconfig import load_run_config

    cfg = load_run_config(ROOT / "config" / f"{name}.toml")
    return Experiment(
        path=cfg.path,
        robot=cfg.robot,
        controllers={"spsdc-ga": cfg.gains},
        q_d=cfg.q_d,
        q0=cfg.q0,
        duration_s=12.0,
        period_s=cfg.run.period_s,
        settle_band_deg=1.0,
    )


def _verdict_job(args: tuple[Experiment, object, float, int, float]) -> tuple[bool, str, float]:
    return verdict(*args)


def campaign(
    n_sets: int,
    seed: int,
    periods_s: Sequence[float],
    delays: Sequence[int],
    duration_s: float,
    arm: str = "arm2dof",
    move: bool = True,
    perturb: float = 0.0,
    pool: bool = False,
) -> list[Case]:
    """Every set at every period and delay: checked (with the move tried, unless not
    ``move``) and run; with ``perturb``, each set run on an arm off its model by that much
    (:func:`perturbed`), what check tries still the model. ``pool``: the checks on every
    core (the script's; a module loaded by path cannot be imported by the workers)."""
    from multiprocessing import get_context

    exp = load_arm(arm)
    rng = np.random.default_rng(seed)
    sets = [draw(exp.controllers["spsdc-ga"], rng) for _ in range(n_sets)]
    rig_rng = np.random.default_rng([seed, 2])
    rigs = [perturbed(exp, rig_rng, perturb) for _ in sets] if perturb > 0 else None
    run = simulate if arm == "arm2dof" else simulate_scalar
    move_s = duration_s if move else 0.0
    jobs = [(exp, g, T, d, move_s) for T in periods_s for g in sets for d in delays]
    if pool:
        with get_context("spawn").Pool() as workers:
            verdicts = iter(workers.map(_verdict_job, jobs, chunksize=4))
    else:
        verdicts = iter(map(_verdict_job, jobs))
    out = []
    for T in periods_s:
        final, swing = run(exp, sets, T, delays, duration_s, rigs)
        for s, _g in enumerate(sets):
            for k, d in enumerate(delays):
                ok, v, rho = next(verdicts)
                fin, sw = float(final[s, k].max()), float(swing[s, k].max())
                settled = fin <= SETTLE_DEG and sw <= SWING_DEG
                out.append(Case(T, d, ok, v, rho, settled, fin, sw, s))
    return out


@dataclass(frozen=True)
class Tally:
    """The verdicts against the runs. Accepted: no refusal and no "too slow" (with or
    without another warning); "too slow to settle" counts with the refused in both rates
    (check says the set will not settle within a run)."""

    considered: int  # accepted by the torque-bound conditions
    acc_settled: int
    acc_unsettled: int
    ref_settled: int
    ref_unsettled: int
    slow_settled: int
    slow_unsettled: int
    warned: int
    warned_unsettled: int

    @classmethod
    def of(cls, cases: Sequence[Case]) -> Tally:
        c = [x for x in cases if x.torque_ok]

        def count(verdicts: tuple[str, ...], settled: bool) -> int:
            return sum(x.verdict in verdicts and x.settled == settled for x in c)

        return cls(
            len(c),
            count(("accept", "warn"), True),
            count(("accept", "warn"), False),
            count(("refuse",), True),
            count(("refuse",), False),
            count(("slow",), True),
            count(("slow",), False),
            sum(x.verdict == "warn" for x in c),
            count(("warn",), False),
        )

    @property
    def unsettled_among_accepted(self) -> float:
        n = self.acc_settled + self.acc_unsettled
        return self.acc_unsettled / n if n else 0.0

    @property
    def unsettled_among_unwarned(self) -> float:
        n = self.acc_settled + self.acc_unsettled - self.warned
        return (self.acc_unsettled - self.warned_unsettled) / n if n else 0.0

    @property
    def refused_among_settled(self) -> float:
        n = self.acc_settled + self.ref_settled + self.slow_settled
        return (self.ref_settled + self.slow_settled) / n if n else 0.0

    def row(self, label: str) -> str:
        return (
            f"| {label} | {self.considered} | {self.acc_settled} | {self.acc_unsettled} |"
            f" {self.ref_settled} | {self.ref_unsettled} |"
            f" {self.slow_settled + self.slow_unsettled} ({self.slow_unsettled}) |"
            f" {self.warned} ({self.warned_unsettled}) |"
            f" {100 * self.unsettled_among_accepted:.1f} % |"
            f" {100 * self.unsettled_among_unwarned:.1f} % |"
            f" {100 * self.refused_among_settled:.1f} % |"
        )


HEAD = (
    "| T_s, delay | torque-bound ok | accepted, settled | accepted, not settled |"
    " refused, settled | refused, not settled | too slow (not settled) |"
    " accepted with a warning (not settled) | not settled / accepted |"
    " not settled / accepted unwarned | refused or too slow / settled |"
    "\n|---|---|---|---|---|---|---|---|---|---|---|"
)


def _tail_times(args: tuple[Experiment, object, float, int, float]) -> tuple[bool, float]:
    """Whether an estimate ends the run at its bound (in ``σ_a``'s tail, past halfway from
    ``L_a`` to ``M_a``), and the last time before the end one was there (-1: never)."""
    from hil.experiment import closed_loop

    exp, g, period_s, delay, dur = args
    ctrl = make_controller(make_model(exp.robot), g, period_s, exp.q_d)
    plant = load_simulator().make_plant(exp.robot)
    tr = closed_loop(
        ctrl, plant, exp.q0, round(dur / period_s), exp.robot.torque_bounds, actuation_delay=delay
    )
    M = np.asarray(g.M_a)  # type: ignore[attr-defined]
    L = M * g.L_a_fraction  # type: ignore[attr-defined]
    tail = np.abs(np.asarray(tr.theta_hat)) > L + 0.5 * (M - L)
    held_at_end = bool(tail[-1].any())
    left = [k for k in range(len(tail) - 1) if tail[k].any() and not tail[k + 1].any()]
    return held_at_end, (left[-1] + 1) * period_s if left else -1.0


def held(exp: Experiment, sets: Sequence[object], cases: Sequence[Case], dur: float) -> list[str]:
    """The accepted cases run again on the scalar loop, their estimates followed: how many
    that settle still hold one at its bound at the end (settled only in that the offset it
    holds is inside the band), and how many that do not had one leave its bound late."""
    from multiprocessing import get_context

    acc = [c for c in cases if c.torque_ok and c.verdict in ("accept", "warn")]
    jobs = [(exp, sets[c.set_index], c.period_s, c.delay, dur) for c in acc]
    with get_context("spawn").Pool() as pool:
        got = pool.map(_tail_times, jobs, chunksize=4)
    ok = [(c, g) for c, g in zip(acc, got) if c.settled]
    bad = [(c, g) for c, g in zip(acc, got) if not c.settled]
    held_ok = [c for c, (h, _) in ok if h]
    fin = sorted(c.final_deg for c in held_ok)
    late = [c for c, (_, t) in bad if t >= dur / 3]
    return [
        f"accepted and settled: {len(ok)}, of which {len(held_ok)} end with an estimate at its"
        f" bound (final error median {fin[len(fin) // 2] if fin else 0:.2f} deg, max"
        f" {fin[-1] if fin else 0:.2f} deg)",
        f"accepted, not settled: {len(bad)}, of which {len(late)} had an estimate leave its bound"
        f" after {dur / 3:g} s",
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--periods", default="2.5,5,10", help="ms, comma-separated")
    ap.add_argument("--delays", default="0,1", help="periods, comma-separated")
    ap.add_argument("--duration", type=float, default=12.0)
    ap.add_argument("--arm", choices=("arm2dof", "arm3dof"), default="arm2dof")
    ap.add_argument(
        "--held", action="store_true", help="follow the accepted runs' estimates (their bounds)"
    )
    ap.add_argument(
        "--no-move", action="store_true", help="check without the move tried (the conditions alone)"
    )
    ap.add_argument(
        "--perturb", type=float, default=0.0, help="run each set on an arm this far off its model"
    )
    a = ap.parse_args()
    periods = [float(v) / 1e3 for v in a.periods.split(",")]
    delays = [int(v) for v in a.delays.split(",")]
    t0 = time.perf_counter()
    cases = campaign(
        a.sets, a.seed, periods, delays, a.duration, a.arm, not a.no_move, a.perturb, pool=True
    )
    what = "the paper's 2-DOF arm" if a.arm == "arm2dof" else "the 3-DOF URDF arm"
    how = "conditions alone" if a.no_move else "conditions and the move tried"
    off = f", runs on arms off the model by {a.perturb:g}" if a.perturb else ""
    print(f"{a.sets} gain sets, seed {a.seed}, {a.duration:g} s runs, {what}, {how}{off}")
    print(HEAD)
    for T in periods:
        for d in delays:
            sel = [c for c in cases if c.period_s == T and c.delay == d]
            print(Tally.of(sel).row(f"{T * 1e3:g} ms, {d}"))
    total = Tally.of(cases)
    print(total.row("all"))
    bad = [c for c in cases if c.torque_ok and c.verdict in ("accept", "warn") and not c.settled]
    if bad:
        w = max(bad, key=lambda c: c.rho)
        print(
            f"accepted, not settled: worst rho {w.rho:.5f} at {w.period_s * 1e3:g} ms delay"
            f" {w.delay} (final {w.final_deg:.3g} deg, swing {w.swing_deg:.3g} deg)"
        )
    ok_rhos = sorted(c.rho for c in cases if c.settled and not math.isnan(c.rho))
    if ok_rhos:
        print(f"settled runs: largest rho {ok_rhos[-1]:.5f}")
    if a.held:
        exp = load_arm(a.arm)
        rng = np.random.default_rng(a.seed)
        sets = [draw(exp.controllers["spsdc-ga"], rng) for _ in range(a.sets)]
        for line in held(exp, sets, cases, a.duration):
            print(line)
    print(f"{time.perf_counter() - t0:.0f} s")
    broken = total.unsettled_among_accepted > 0.05 or total.refused_among_settled > 0.15
    return 1 if broken else 0


if __name__ == "__main__":
    sys.exit(main())
