"""The paper's experiment without CAN: controller and plant in one sampled loop.

This is the reference the CAN stack is compared against: same controller
object, same plant, same sampling, and optionally the wire's quantization, so a
lockstep run over CAN must reproduce it exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from .config import Experiment
from .controllers import Controller, Gains, make_controller
from .model import make_model
from .plugins import PlantLike, load_simulator
from .trajectory import Trajectory

Quantizer = Callable[[float], float]


def quantizer(step: float, toward_zero: bool = False) -> Quantizer:
    """Round to a multiple of ``step`` (what an encoder count does), or, ``toward_zero``,
    truncate to one (what the wire does to a torque: never more than was asked)."""

    def q(v: float) -> float:
        return round(v / step) * step

    def t(v: float) -> float:
        return math.trunc(v / step) * step

    return t if toward_zero else q


def closed_loop(
    controller: Controller,
    plant: PlantLike,
    q0: Sequence[float],
    steps: int,
    torque_bounds: Sequence[float],
    position_quantizer: Quantizer | None = None,
    torque_quantizer: Quantizer | None = None,
    dq0: Sequence[float] | None = None,
    actuation_delay: int = 0,
    jitter: Sequence[float] | None = None,
    missed: Sequence[bool] | None = None,
    clamp: Sequence[float] | None = None,
) -> Trajectory:
    """Sample, compute, hold, integrate: ``steps`` periods from ``q0`` (at rest unless ``dq0``).

    ``actuation_delay`` periods pass between a sample and the torque computed from it
    acting: 0 is the zero-order hold from the sampling instant (the paper's simulations),
    1 what a CiA 301 synchronous RPDO does (the torque of sample ``k`` from SYNC ``k + 1``,
    zero torque before). ``tau`` records the torque acting in each period.

    Timing faults (`hil certify`): sample ``k`` taken ``jitter[k]`` (< ``T_s``) late, the
    plant running that long on the previous torque first; ``missed[k]``: the controller
    does not run, ``u`` and its states are held. ``clamp``: the host's ``safety.tau_max``,
    each torque sent cut to ``±clamp_i`` (the controller's ``u`` recorded uncut).
    """
    n, p, Ts = controller.n, controller.p, controller.period_s
    traj = Trajectory.allocate(controller.name, Ts, steps, n, p, tuple(torque_bounds))
    plant.reset(q0, dq0)
    queue = [[0.0] * n for _ in range(actuation_delay)]
    # The controller's declared state that the trajectory has a column for (the paper's).
    state = [
        (name, getattr(traj, name))
        for name, _ in controller.state_layout()
        if name in ("theta_hat", "phi_c", "q_c", "vartheta")
    ]
    u: list[float] = [0.0] * n
    for k in range(steps):
        late = jitter[k] if jitter is not None else 0.0
        if late > 0.0:
            plant.advance(late)
        q = plant.positions()
        if position_quantizer is not None:
            q = [position_quantizer(v) for v in q]
        if missed is None or not missed[k]:
            u = controller.step(q)
        sent = u if clamp is None else [max(-c, min(c, v)) for v, c in zip(u, clamp)]
        queue.append([v if torque_quantizer is None else torque_quantizer(v) for v in sent])
        plant.apply(queue.pop(0))
        traj.q[k] = q
        traj.q_d[k] = controller.q_d
        traj.u[k] = u
        traj.tau[k] = plant.tau
        for name, column in state:
            column[k] = getattr(controller, name)
        plant.advance(Ts - late)
    return traj


def run_experiment(
    exp: Experiment,
    name: str,
    gains: Gains | None = None,
    duration_s: float | None = None,
) -> Trajectory:
    """Run one controller of ``exp`` on the simulated arm."""
    model = make_model(exp.robot)
    ctrl = make_controller(model, gains or exp.controllers[name], exp.period_s, exp.q_d)
    plant = load_simulator().make_plant(exp.robot)
    steps = math.ceil((duration_s or exp.duration_s) / exp.period_s - 1e-9)
    return closed_loop(ctrl, plant, exp.q0, steps, exp.robot.torque_bounds)
