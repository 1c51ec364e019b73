"""`hil certify`: a Monte Carlo campaign of the closed loop over a rig's stated uncertainty.

The paper proves ``|u_i| < T_i`` and regulation for every parameter within its bounds
and every start; a campaign shows what the user's rig does with what the proof leaves
out (friction with stiction, quantization, late, missed or delayed samples), run by
run, in the batched loop of :mod:`hil.batch` (or, for what it has no form of, a URDF arm
or a plug-in controller, run by run on the scalar loop). The certificates of `hil check` are
checked first: a refused controller is not run unless ``no_check`` (``--no-check``),
and its report then says ``"certificate": "refused: ..."``.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import ConfigError, TuningError
from ..regulation import Timing
from ..tuning import check
from .campaign import ChunkResult, ProgressLine, batchable, compiled, execute, jobs
from .report import plot, summarize, worst_cases, write_json
from .spec import CertifySection, load_certify

__all__ = ["CertifySection", "Options", "certify", "load_certify"]


@dataclass(frozen=True)
class Options:
    runs: int
    duration_s: float | None = None
    seed: int = 0
    out: Path = Path("out/certify")
    scheduler: str | None = None
    chunk: int | None = None  # None: 1000 runs batched, else about four per core per task
    workers: int | None = None  # None: in process up to two chunks, else a local cluster
    no_check: bool = False
    quiet: bool = False
    dashboard: bool = False  # the local cluster's Dask dashboard on 127.0.0.1
    controllers: tuple[str, ...] = ()  # overrides certify.controllers


def default_chunk(runs: int, batched: bool) -> int:
    """1000 runs per batch; runs one by one (no batched form) in tasks of about a quarter
    of a core's share, so that every core has work to the end."""
    if batched:
        return 1000
    return max(1, min(50, math.ceil(runs / (4 * (os.cpu_count() or 1)))))


#: Below this many simulated seconds a campaign run by run stays in process: a local
#: cluster's start-up (Pinocchio imported in each worker) takes ~15 s on a loaded 2 cores.
SCALAR_CLUSTER_S = 300.0


def default_workers(runs: int, chunk: int, batched: bool = True, duration_s: float = 0.0) -> int:
    """In process without Dask, up to two chunks (measured on 2 cores: 400 runs x 2 s in
    chunks of 200, 26 s in process, 33 s on a local cluster of two, its start-up included)
    or with the compiled engine (its samples already run on every core), else a local
    cluster of one single-threaded process per core (10,000 runs: 1.7x one process's rate).
    Runs one by one (no batched form) go on the local cluster from two chunks and
    :data:`SCALAR_CLUSTER_S` simulated seconds on.
    """
    if importlib.util.find_spec("distributed") is None:
        return 0
    if batched and (runs <= 2 * chunk or compiled()):
        return 0
    if not batched and (runs <= chunk or runs * duration_s < SCALAR_CLUSTER_S):
        return 0
    return max(1, min(os.cpu_count() or 1, math.ceil(runs / chunk)))


def certify(config: Path, opts: Options) -> dict[str, Any]:
    """Run the campaign of ``config`` for each of its controllers; write the report."""
    exp, spec = load_certify(config)
    duration = opts.duration_s if opts.duration_s is not None else spec.duration_s or exp.duration_s
    names = list(opts.controllers or spec.controllers or exp.controllers)
    for name in names:
        if name not in exp.controllers:
            raise ConfigError(
                f"--controller {name}: not one of {config}'s ({', '.join(exp.controllers)})"
            )
    certs: dict[str, str] = {}
    bounds: dict[str, list[float] | None] = {}
    # the regulation condition at the campaign's worst timing: its delayed runs' one period
    d = 0 if spec.delay == "off" else 1
    timing = Timing.uniform(exp.robot.n, d, 0, f"[certify] delay = {spec.delay!r}")
    for name in names:
        try:
            tuning = check(exp.robot, exp.controllers[name], exp.period_s, exp.q_d, timing)
        except TuningError as exc:
            if not opts.no_check:
                raise TuningError(
                    f"{exc} (hil certify --no-check runs it anyway, as an uncertified config)"
                ) from None
            certs[name], bounds[name] = f"refused: {exc}", None
        else:
            certs[name] = "ok"
            ib = tuning.input_bound
            bounds[name] = list(ib) if ib is not None else None
    batched = all(batchable(exp, name) for name in names)
    chunk = opts.chunk or default_chunk(opts.runs, batched)
    workers = (
        opts.workers
        if opts.workers is not None
        else default_workers(opts.runs, chunk, batched, duration)
    )
    if opts.dashboard and (opts.scheduler is not None or workers == 0):
        raise ConfigError(
            "--dashboard shows the local cluster's: it has none with --scheduler or in "
            "process (--workers 0, or a campaign this small); give --workers N"
        )
    out = opts.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        from ..errors import LogError

        raise LogError(f"{out}: cannot create the output folder: {exc.strerror or exc}") from None
    report: dict[str, Any] = {"config": str(config), "controllers": {}}
    traces: dict[str, list[Any]] = {}
    for name in names:
        todo = jobs(exp, spec, name, opts.runs, chunk, opts.seed, duration)
        line = ProgressLine(name, opts.runs) if not opts.quiet else (lambda res, n: None)
        done = [0]

        def progress(res: ChunkResult, n: int, done: list[int] = done, line: Any = line) -> None:
            done[0] += n
            line(res, n)

        t0 = time.perf_counter()
        try:
            res = ChunkResult.concat(
                execute(todo, opts.scheduler, workers, progress, opts.dashboard)
            )
        except KeyboardInterrupt as exc:  # the workers are shut down on the way out
            print(
                f"certify {name}: stopped by {exc or 'a signal'} after {done[0]} of "
                f"{opts.runs} runs: no verdict, no report written",
                file=sys.stderr,
                flush=True,
            )
            raise
        wall = time.perf_counter() - t0
        rep = summarize(todo[0], res, opts.runs)
        rep["certificate"] = certs[name]
        rep["certified_input_bound_Nm"] = bounds[name]
        rep["wall_s"] = wall
        rep["real_time_factor"] = opts.runs * duration / wall
        rep["workers"] = workers if opts.scheduler is None else opts.scheduler
        rep["engine"] = ("numba" if compiled() else "numpy") if batchable(exp, name) else "scalar"
        rep["worst_cases"], traces[name] = worst_cases(todo[0], res, out)
        report["controllers"][name] = rep
    write_json(report, out / "report.json")
    plot(report["controllers"], traces, exp.robot.torque_bounds, exp.period_s, out / "report.png")
    return report


def lines(report: dict[str, Any]) -> list[str]:
    """The campaign in a few lines, one block per controller."""
    out = []
    for name, r in report["controllers"].items():
        cert = "" if r["certificate"] == "ok" else " [UNCERTIFIED: hil check refused it]"
        st = r["settle_time_s"]
        p = ", ".join(f"{k} {v:.2f} s" for k, v in st.items() if v is not None and k != "mean")
        out += [
            f"{name}{cert}: {r['runs']} runs x {r['duration_s']:g} s in {r['wall_s']:.1f} s "
            f"({r['real_time_factor']:.0f}x real time)",
            f"  worst margin min(T_i - |u_i|) = {r['worst_margin_Nm']:.4f} N m (joint "
            f"{r['worst_margin_joint']}, run {r['worst_margin_run']}, t = "
            f"{r['worst_margin_time_s']:.3f} s); runs beyond T_i: {r['runs_beyond_T']} "
            f"(per joint {r['runs_beyond_T_per_joint']})",
            f"  within {r['settle_band_deg']:g} deg by {r['settle_by_s']:g} s: "
            f"{100 * r['share_settled_by']:.1f} %; settle time {p or 'none settled'}; "
            f"not converged: {r['non_converged']} (non-finite {r['non_finite']})",
        ]
        out += [f"  worst case: {c['config']} ({c['margin_Nm']:.4f} N m)" for c in r["worst_cases"]]
        for c in r.get("limit_cycle_runs", [])[:3]:
            amp = ", ".join(f"{v:.3g}" for v in c["amplitude_deg"])
            hz = ", ".join(f"{v:.3g}" for v in c["frequency_hz"])
            out.append(f"  limit cycle: run {c['run']}, amplitude ({amp}) deg at ({hz}) Hz")
        if "safety_trips" in r:
            trips = ", ".join(f"{k} {v}" for k, v in r["safety_trips"].items())
            tm = ", ".join(f"{v:.4g}" for v in r["worst_margin_tau_max_Nm"])
            dl = r["worst_margin_drive_limit_Nm"]
            dm = ", ".join("?" if v is None else f"{v:.4g}" for v in dl)
            out.append(
                f"  rig safety: runs that would trip it: {trips}; margin to tau_max ({tm}) N m,"
                f" to the drives' own limits ({dm}) N m"
            )
        verdict = "PASS" if r["verdict"] == "pass" else "FAIL: " + "; ".join(r["failures"])
        out.append(f"  verdict: {verdict}")
    return out
