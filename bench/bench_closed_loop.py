"""Real-time factor of the CAN-free closed loop (controller + plant) on the paper's experiment.

Prints figures; asserts nothing (the machine is shared and noisy).
Run: python bench/bench_closed_loop.py [--duration S] [--repeat N]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
import timeit
from pathlib import Path

from hil.controllers import make_controller
from hil.experiment import run_experiment
from hil.loaders import load_experiment
from hil.model import make_model

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    exp = load_experiment(ROOT / "config/experiment_paper.toml")
    print(
        f"closed loop, {args.duration:g} s simulated at T_s = {exp.period_s * 1e3:g} ms, "
        f"best/median of {args.repeat}"
    )
    for name in exp.controllers:
        walls = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            run_experiment(exp, name, duration_s=args.duration)
            walls.append(time.perf_counter() - t0)
        best, med = min(walls), statistics.median(walls)
        per_step = best / (args.duration / exp.period_s) * 1e6
        print(
            f"  {name:<9} real-time factor best {args.duration / best:7.0f}x  "
            f"median {args.duration / med:7.0f}x  ({per_step:.1f} us per period)"
        )
    print("controller step alone (the loop's hot path), best of 5 x 20000 steps:")
    model = make_model(exp.robot)
    q = [0.3, -0.2]
    for name, gains in exp.controllers.items():
        ctrl = make_controller(model, gains, exp.period_s, exp.q_d)
        best = min(timeit.repeat(lambda c=ctrl: c.step(q), number=20000, repeat=5)) / 20000
        gc0 = gc.get_count()[0]
        gc.disable()
        for _ in range(1000):
            ctrl.step(q)
        tracked = gc.get_count()[0] - gc0
        gc.enable()
        print(
            f"  {name:<9} {best * 1e6:6.2f} us per step; GC-tracked allocations per step "
            f"{max(tracked, 0) / 1000:.3f}"
        )


if __name__ == "__main__":
    main()
