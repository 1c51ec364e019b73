"""Controller step time with a URDF robot's regressor (n = 2, 3, 6, 7), and the lockstep
real-time factor of the 6-DOF demo through the whole CAN stack.

Targets (issue 15): a step ≤ 30 µs at n = 7 (so 1 kHz leaves room), the UR5e lockstep
demo ≥ 10× real time. Prints figures; asserts nothing (the machine is shared and noisy).
n = 7 is a made-up chain written to a temporary folder (alternating pitch and roll axes,
links of 0.3 m and 1–4 kg); 2, 3 and 6 are the shipped robots.
Run: python bench/bench_models.py [--calls N] [--duration S] [--rounds N]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from functools import partial
from pathlib import Path

import hil
from hil.bench import bench_lockstep
from hil.controllers import make_controller
from hil.loaders import load_robot
from hil.model import make_model
from hil.tune import propose

ROOT = Path(__file__).resolve().parent.parent


def chain7(folder: Path) -> Path:
    """A 7-DOF URDF (axes y, x, y, x, ...), and its robot file."""
    links, joints = ['<link name="l0"/>'], []
    for k in range(1, 8):
        m = 4.0 - 0.45 * k
        links.append(
            f'<link name="l{k}"><inertial><origin xyz="0.01 0 0.15"/><mass value="{m:g}"/>'
            f'<inertia ixx="0.03" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.03"/></inertial>'
            "</link>"
        )
        axis = "0 1 0" if k % 2 else "1 0 0"
        joints.append(
            f'<joint name="j{k}" type="revolute"><parent link="l{k - 1}"/><child link="l{k}"/>'
            f'<origin xyz="0 0 {0.3 if k > 1 else 0}"/><axis xyz="{axis}"/>'
            f'<limit lower="-2.9" upper="2.9" effort="200" velocity="3"/>'
            '<dynamics damping="1.0"/></joint>'
        )
    (folder / "chain7.urdf").write_text(
        '<?xml version="1.0"?><robot name="chain7">' + "".join(links + joints) + "</robot>"
    )
    names = ", ".join(f'"j{k}"' for k in range(1, 8))
    (folder / "chain7.toml").write_text(
        f'[robot]\nmodel = "urdf"\njoints = [{names}]\ntheta_uncertainty = 0.2\n'
        '[robot.params]\nurdf = "chain7.urdf"\n'
    )
    return folder / "chain7.toml"


BATCH = 200  # calls per timed batch: a few ms, shorter than a shared machine's time slice


def per_call_us(fn: object, arg: object, calls: int) -> float:
    """The best batch of :data:`BATCH` calls over ``calls`` calls: on a loaded machine a
    preemption then spoils a few batches, not every one."""
    best = []
    for _ in range(max(5, calls // BATCH)):
        t0 = time.perf_counter()
        for _ in range(BATCH):
            fn(arg)  # type: ignore[operator]
        best.append((time.perf_counter() - t0) / BATCH * 1e6)
    return min(best)


def steps(calls: int) -> None:
    print(
        f"controller step (SP-SDc-ga, gains from hil tune), µs per call: the best batch of"
        f" {BATCH} calls over {calls} calls"
    )
    print("  regressor and step: the path the controller takes; loops / numpy: each forced")
    print(
        f"{'robot':<14} {'n':>2} {'p':>3} {'regressor':>10} {'potential':>10} {'step':>8}"
        f" {'loops':>8} {'numpy':>8}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        files = [ROOT / f"config/robots/{r}.toml" for r in ("arm2dof_urdf", "arm3dof", "ur5e")]
        for path in [*files, chain7(Path(tmp))]:
            robot = load_robot(path)
            model = make_model(robot)
            q = [0.1 * (i + 1) for i in range(robot.n)]
            ctrl = make_controller(model, propose(robot, 0.0025, q).gains, 0.0025, q)
            G, Y = model.regressor(q), model.potential(q)
            # the regressor as the controller's path reads it: an array, or into lists
            reg = per_call_us(
                model.regressor_array if ctrl.vectorized else partial(model.regressor_into, out=G),
                q,
                calls,
            )
            pot = per_call_us(partial(model.potential_into, out=Y), q, calls)
            step = per_call_us(ctrl.step, q, calls)
            chosen, forced = ctrl.vectorized, []
            for vectorized in (False, True):
                ctrl.vectorized = vectorized
                forced.append(per_call_us(ctrl.step, q, calls))
            ctrl.vectorized = chosen
            row = f"{path.stem:<14} {robot.n:>2} {robot.p:>3} {reg:>10.2f} {pot:>10.2f}"
            print(f"{row} {step:>8.2f} {forced[0]:>8.2f} {forced[1]:>8.2f}")


def lockstep(duration: float, rounds: int) -> None:
    print(
        f"\nlockstep demo through the CAN stack (telemetry and log off, as hil bench),"
        f" {duration:g} s simulated, {rounds} rounds"
    )
    print("  (CPU: simulated time over the process's CPU time, what a core to itself would give)")
    for name in ("demo", "ur5e"):
        cfg = hil.load(ROOT / f"config/{name}.toml")
        wall, cpu = [], []
        for _ in range(rounds):
            c0 = time.process_time()
            wall.append(bench_lockstep(cfg, duration, 1)["best"])
            cpu.append(duration / (time.process_time() - c0))
        wall.sort()
        cpu.sort()
        print(
            f"  {name:<6} n = {cfg.robot.n}: real-time factor best {wall[-1]:.1f}x,"
            f" median {wall[len(wall) // 2]:.1f}x; CPU best {cpu[-1]:.1f}x,"
            f" median {cpu[len(cpu) // 2]:.1f}x"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    steps(args.calls)
    lockstep(args.duration, args.rounds)


if __name__ == "__main__":
    main()
