"""Real-time factor of the CAN-free closed loop (controller + plant) on the paper's experiment.

Prints figures; asserts nothing (the machine is shared and noisy).
Run: python bench/bench_closed_loop.py [--duration S] [--repeat N]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from hil.config import load_experiment
from hil.experiment import run_experiment

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    exp = load_experiment(ROOT / "config/experiment_paper.toml")
    print(f"closed loop, {args.duration:g} s simulated at T_s = {exp.period_s * 1e3:g} ms, "
          f"best/median of {args.repeat}")
    for name in exp.controllers:
        walls = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            run_experiment(exp, name, duration_s=args.duration)
            walls.append(time.perf_counter() - t0)
        best, med = min(walls), statistics.median(walls)
        per_step = best / (args.duration / exp.period_s) * 1e6
        print(f"  {name:<9} real-time factor best {args.duration / best:7.0f}x  "
              f"median {args.duration / med:7.0f}x  ({per_step:.1f} us per period)")


if __name__ == "__main__":
    main()
