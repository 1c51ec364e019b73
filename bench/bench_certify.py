"""Aggregate real-time factor of a `hil certify` campaign beside the scalar closed loop's.

Two campaigns of SP-SDc-ga on the paper's experiment: the config's whole ``[certify]``
uncertainty (friction with stiction, quantization, jitter, missed samples, delay), and
its plant parameters and start states alone (no friction, no timing faults). The scalar
closed loop runs the first draw of each, in the same process and run. Peak RSS is this
process's and, separately, the largest of its (reaped) worker processes'.
Prints figures; asserts nothing (the machine is shared and noisy).

Each campaign runs ``--repeat`` times: the best and median wall time and real-time
factor, the load average around them, and the CPU time (this process and its reaped
workers, every thread) per run. The **derived idle** figure is the simulated seconds
over that CPU time spread on every core, ``runs × duration / (CPU s / cores)``: what the
cores would give if nothing else ran and the campaign kept them all busy (its serial
part, drawing the runs in Python, makes the real idle figure somewhat lower). The numba
engine's compile (or cache load) is timed apart, before any campaign.
Run: python bench/bench_certify.py [--runs N] [--duration S] [--workers W] [--chunk M]
     [--repeat R] [--engine numba|numpy]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import resource
import statistics
import time
from pathlib import Path

from hil.certify import default_workers
from hil.certify.campaign import ChunkResult, Job, compiled, draws_of, execute, jobs, scalar_run
from hil.certify.spec import CertifySection, load_certify
from hil.plugins import load_simulator

ROOT = Path(__file__).resolve().parent.parent


def scalar_rtf(job: Job) -> float:
    """The scalar closed loop on the job's first draw: simulated s per wall s."""
    d = draws_of(job, [0])[0]
    plant = load_simulator().make_plant(dataclasses.replace(job.exp.robot, plant=d.plant))
    t0 = time.perf_counter()
    scalar_run(job, d, plant)
    return job.duration_s / (time.perf_counter() - t0)


def cpu_s() -> float:
    """CPU seconds of this process (every thread) and of its reaped children."""
    own, kids = (resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", type=Path, default=ROOT / "config/certify_paper.toml")
    ap.add_argument("--controller", default="spsdc-ga")
    ap.add_argument("--runs", type=int, default=10000)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--chunk", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=None, help="0: in process (default: hil's)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--engine", choices=("numba", "numpy"), default=None)
    args = ap.parse_args()
    if args.engine == "numpy":
        os.environ["HIL_CERTIFY_ENGINE"] = "numpy"  # the workers inherit it
    exp, full = load_certify(args.config)
    states: CertifySection = dataclasses.replace(
        full, coulomb_scale=(0.0, 0.0), jitter_s=0.0, missed_sample_p=0.0, delay="off"
    )
    if args.workers is None:
        args.workers = default_workers(args.runs, args.chunk)
    engine = "numba" if compiled() else "numpy"
    cores = os.cpu_count() or 1
    print(
        f"hil certify campaign ({engine} engine): {args.runs} runs x {args.duration:g} s of "
        f"{args.controller}, chunks of {args.chunk}, {args.workers or 'no'} worker processes "
        f"({cores} cores), best / median of {args.repeat}"
    )
    if engine == "numba":  # compile (or load the cache) outside the timing
        t0 = time.perf_counter()
        execute(jobs(exp, full, args.controller, 2, 2, 0, 0.01), None, 0, lambda r, n: None)
        print(f"  compile or cache load: {time.perf_counter() - t0:.1f} s (not counted)")
    sim_s = args.runs * args.duration
    for label, spec in (("whole [certify]", full), ("parameters + start states", states)):
        todo = jobs(exp, spec, args.controller, args.runs, args.chunk, 0, args.duration)
        walls, cpus, loads, worst = [], [], [], math.inf
        for _ in range(args.repeat):
            load0, c0, t0 = os.getloadavg()[0], cpu_s(), time.perf_counter()
            res = ChunkResult.concat(execute(todo, None, args.workers, lambda r, n: None))
            walls.append(time.perf_counter() - t0)
            cpus.append(cpu_s() - c0)
            loads += [load0, os.getloadavg()[0]]
            worst = float(res.min_margin.min())
        one = scalar_rtf(todo[0])
        best, med, cpu = min(walls), statistics.median(walls), statistics.median(cpus)
        print(
            f"  {label}: wall best {best:.1f} s, median {med:.1f} s -> aggregate real-time "
            f"factor best {sim_s / best:.0f}x, median {sim_s / med:.0f}x (scalar closed loop "
            f"{one:.0f}x); load average {min(loads):.1f}-{max(loads):.1f}\n"
            f"    CPU {1e3 * cpu / args.runs:.2f} ms per run -> derived idle {cores}-core "
            f"figure {sim_s / (cpu / cores):.0f}x ({sim_s / cpu:.0f}x per core); "
            f"worst margin {worst:.4f} N m"
        )
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"  peak RSS: this process {own:.0f} MB, largest worker {kids:.0f} MB")


if __name__ == "__main__":
    main()
