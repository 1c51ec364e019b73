"""Chunks of runs through the batched loop, in this process or on a Dask cluster.

A chunk is runs ``[start, stop)`` of one controller, simulated as one batch; chunks are
independent (each run draws from its own seed, :mod:`hil.certify.spec`), and their
results are put back in chunk order, so the campaign's result does not depend on how
many workers ran it or in which order they finished.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import batch
from ..config import Experiment, RobotConfig
from ..controllers import make_controller
from ..controllers.base import PaperController
from ..errors import ConfigError, HilError
from ..experiment import closed_loop, quantizer
from ..model import make_model
from ..plugins import PlantLike, load_simulator
from ..trajectory import Trajectory
from .spec import CertifySection, Draw, draw, steps_of, theta_of


class SchedulerError(HilError, OSError):
    """The Dask scheduler cannot be reached (or Dask is not installed)."""

    exit_code = 5


@dataclass(frozen=True)
class Job:
    exp: Experiment
    spec: CertifySection
    controller: str
    seed: int
    start: int
    stop: int
    duration_s: float


@dataclass
class ChunkResult:
    """Per run of a chunk (the run axis last, as in :class:`hil.batch.BatchResult`)."""

    start: int
    min_margin: np.ndarray  # 2×b
    min_margin_step: np.ndarray  # 2×b
    settle_step: np.ndarray  # b: first step from which on all |q̄_i| <= band; -1: not settled
    final_error: np.ndarray  # 2×b
    finite: np.ndarray  # b
    theta: np.ndarray  # 2×b, the drawn arm's true θ
    motion: batch.Motion | None = None

    @staticmethod
    def concat(parts: Sequence[ChunkResult]) -> ChunkResult:
        parts = sorted(parts, key=lambda c: c.start)
        cat = {
            f: np.concatenate([getattr(c, f) for c in parts], axis=-1)
            for f in ("min_margin", "min_margin_step", "settle_step", "final_error")
        }
        ms = [c.motion for c in parts if c.motion is not None]
        motion = batch.Motion.joined(ms) if len(ms) == len(parts) else None
        return ChunkResult(
            0,
            **cat,
            finite=np.concatenate([c.finite for c in parts]),
            theta=np.concatenate([c.theta for c in parts], axis=-1),
            motion=motion,
        )


def batchable(exp: Experiment, controller: str) -> bool:
    """Whether the batched engines run it: the 2-DOF arm (eq. 14) and a paper controller.
    Anything else (a URDF arm, a plug-in controller) runs sample by sample."""
    ctrl = make_controller(
        make_model(exp.robot), exp.controllers[controller], exp.period_s, exp.q_d
    )
    return exp.robot.model == "arm2dof" and type(ctrl) in batch.BATCHED


def simulate(job: Job, draws: Sequence[Draw], record: bool = False) -> batch.BatchResult:
    """The draws as one batch, on the job's controller."""
    exp = job.exp
    if not batchable(exp, job.controller):
        return scalar_runs(job, draws, record)
    sim = load_simulator()
    plants = [sim.make_plant(_robot_with(exp, d.plant)) for d in draws]
    arm = batch.ArmBatch.of(plants, exp.robot.torque_bounds)
    ctrl = make_controller(
        make_model(exp.robot), exp.controllers[job.controller], exp.period_s, exp.q_d
    )
    steps = steps_of(job.duration_s, exp.period_s)
    inputs = batch.Draws(
        q0=np.radians(np.array([d.q0_deg for d in draws]).T),
        dq0=np.radians(np.array([d.dq0_deg_s for d in draws]).T),
        q_c0=np.array([d.q_c0 for d in draws]).T,
        phi_c0=np.array([d.phi_c0 for d in draws]).T,
        encoder_counts=np.array([d.encoder_counts for d in draws], dtype=np.int64),
        torque_lsb=np.array([d.torque_lsb for d in draws]),
        delay=np.array([d.delay for d in draws]),
        jitter=_per_period([d.jitter for d in draws], steps, 0.0),
        missed=_per_period([d.missed for d in draws], steps, False),
    )
    bc = batch.batch_controller(ctrl, len(draws))
    band = math.radians(exp.settle_band_deg)
    if not record and compiled():
        from .. import batch_numba

        return batch_numba.closed_loop(bc, arm, inputs, steps, band, tail_steps(job))
    return batch.closed_loop(bc, arm, inputs, steps, band, record, tail_steps(job))


#: The shortest window [s] a run's end is judged over for a limit cycle.
TAIL_S = 1.0


def tail_steps(job: Job) -> int:
    """The periods at a run's end its swing is measured over: ``converged_for_s``, at least
    :data:`TAIL_S`, at most the run."""
    steps = steps_of(job.duration_s, job.exp.period_s)
    hold = max(job.spec.converged_for_s, TAIL_S)
    return max(2, min(steps, round(hold / job.exp.period_s)))


def scalar_run(job: Job, d: Draw, plant: PlantLike | None = None) -> Trajectory:
    """One draw on the scalar closed loop (the batch's reference,
    :func:`hil.experiment.closed_loop`); ``plant``: one made for ``d.plant`` already."""
    exp = job.exp
    if plant is None:
        plant = load_simulator().make_plant(_robot_with(exp, d.plant))
    ctrl = make_controller(
        make_model(exp.robot), exp.controllers[job.controller], exp.period_s, exp.q_d
    )
    if isinstance(ctrl, PaperController):
        ctrl.reset(d.q_c0, d.phi_c0)
    return closed_loop(
        ctrl,
        plant,
        [math.radians(v) for v in d.q0_deg],
        steps_of(job.duration_s, exp.period_s),
        exp.robot.torque_bounds,
        quantizer(2 * math.pi / d.encoder_counts) if d.encoder_counts else None,
        quantizer(d.torque_lsb, toward_zero=True) if d.torque_lsb else None,
        [math.radians(v) for v in d.dq0_deg_s],
        int(d.delay),
        None if d.jitter is None else d.jitter.tolist(),
        None if d.missed is None else d.missed.tolist(),
    )


def scalar_runs(job: Job, draws: Sequence[Draw], record: bool = False) -> batch.BatchResult:
    """:func:`simulate` one draw at a time on :func:`scalar_run`, for what has no batched
    form (a URDF arm, a plug-in controller)."""
    exp = job.exp
    sim = load_simulator()
    T = np.array(exp.robot.torque_bounds)
    q_d = np.array(exp.q_d)
    band = math.radians(exp.settle_band_deg)
    cols: dict[str, list[Any]] = {
        k: [] for k in ("m", "ms", "last", "err", "fin", "q", "u", "t", "mo")
    }
    tail = tail_steps(job)
    plant, made_for = None, None
    for d in draws:
        if d.plant is not made_for:  # a URDF arm's plant is not drawn: made once
            plant, made_for = sim.make_plant(_robot_with(exp, d.plant)), d.plant
        tr = scalar_run(job, d, plant)
        margin = T - np.abs(tr.u)
        out = np.flatnonzero(np.any(np.abs(tr.q - q_d) > band, axis=1))
        cols["m"].append(margin.min(axis=0))
        cols["ms"].append(margin.argmin(axis=0))
        cols["last"].append(int(out[-1]) if out.size else -1)
        cols["err"].append(tr.q[-1] - q_d)
        cols["fin"].append(bool(np.isfinite(tr.q).all() and np.isfinite(tr.u).all()))
        cols["mo"].append(batch.Motion.of(tr.q, tr.u, exp.period_s, tail))
        if record:
            for k, v in (("q", tr.q), ("u", tr.u), ("t", tr.tau)):
                cols[k].append(v)
    rec = {k: np.stack(cols[k], axis=-1) if record else None for k in ("q", "u", "t")}
    return batch.BatchResult(
        np.array(cols["m"]).T,
        np.array(cols["ms"], dtype=np.int64).T,
        np.array(cols["last"], dtype=np.int64),
        np.array(cols["err"]).T,
        np.array(cols["fin"], dtype=bool),
        q=rec["q"],
        u=rec["u"],
        tau=rec["t"],
        motion=batch.Motion.joined(cols["mo"], stack=True),
    )


def compiled() -> bool:
    """Whether the compiled engine (numba, the ``fast`` extra) is installed and not refused
    (``HIL_CERTIFY_ENGINE=numpy``)."""
    import importlib.util
    import os

    if os.environ.get("HIL_CERTIFY_ENGINE", "") == "numpy":
        return False
    return importlib.util.find_spec("numba") is not None


def _per_period(cols: list[np.ndarray | None], steps: int, off: object) -> np.ndarray | None:
    if all(c is None for c in cols):
        return None
    return np.stack([np.full(steps, off) if c is None else c for c in cols], axis=1)


def _robot_with(exp: Experiment, plant: object) -> RobotConfig:
    return dataclasses.replace(exp.robot, plant=plant)


def draws_of(job: Job, runs: Sequence[int]) -> list[Draw]:
    steps = steps_of(job.duration_s, job.exp.period_s)
    return [draw(job.exp, job.spec, job.seed, r, steps) for r in runs]


def run_chunk(job: Job) -> ChunkResult:
    """One chunk: draw, simulate, keep per-run figures only (what the report needs)."""
    draws = draws_of(job, range(job.start, job.stop))
    res = simulate(job, draws)
    steps = steps_of(job.duration_s, job.exp.period_s)
    settled = (res.last_outside < steps - 1) & res.finite
    return ChunkResult(
        job.start,
        res.min_margin,
        res.min_margin_step,
        np.where(settled, res.last_outside + 1, -1),
        res.final_error,
        res.finite,
        np.array([theta_of(job.exp, d.plant) for d in draws]).T,
        res.motion,
    )


def jobs(
    exp: Experiment, spec: CertifySection, controller: str, runs: int, chunk: int,
    seed: int, duration_s: float,
) -> list[Job]:  # fmt: skip
    return [
        Job(exp, spec, controller, seed, s, min(s + chunk, runs), duration_s)
        for s in range(0, runs, chunk)
    ]


Progress = Callable[[ChunkResult, int], None]


def execute(
    todo: Sequence[Job],
    scheduler: str | None,
    workers: int,
    progress: Progress,
    dashboard: bool = False,
) -> list[ChunkResult]:
    """Every job, in this process (``workers`` 0, no scheduler) or on Dask; chunk order."""
    if scheduler is None and workers == 0:
        out = []
        for j in todo:
            out.append(run_chunk(j))
            progress(out[-1], j.stop - j.start)
        return out
    with _client(scheduler, workers, dashboard) as client:
        from distributed import as_completed

        futures = client.map(run_chunk, list(todo), pure=False)
        sizes = {f.key: j.stop - j.start for f, j in zip(futures, todo)}
        done = []
        for fut in as_completed(futures):
            res = fut.result()
            done.append(res)
            progress(res, sizes[fut.key])
        return sorted(done, key=lambda c: c.start)


#: Without ``--dashboard`` the HTTP servers a Dask scheduler and its workers always start
#: serve nothing (every path 404), the scheduler's on a free port rather than 8787.
_NO_HTTP: dict[str, list[str]] = {
    "distributed.scheduler.http.routes": [],
    "distributed.worker.http.routes": [],
}


class _client:
    """A Dask client: of ``scheduler``, or of a local cluster of ``workers`` processes.

    A scheduler runs the pickled code it is sent, and its workers run it: the local cluster
    speaks TLS on 127.0.0.1 with credentials made for it alone (``Security.temporary()``:
    a throw-away CA and certificate, in memory, given to its workers only), so another
    local process can neither submit a task nor read one.
    """

    def __init__(self, scheduler: str | None, workers: int, dashboard: bool = False) -> None:
        self.scheduler, self.workers, self.dashboard = scheduler, workers, dashboard
        self.cluster: object | None = None

    def __enter__(self) -> Any:
        try:
            import dask
            from distributed import Client, LocalCluster
            from distributed.security import Security
        except ImportError:
            raise SchedulerError(
                "Dask is not installed: pip install 'hil-spsdc[certify]' (or --workers 0)"
            ) from None
        if self.scheduler is None:
            try:
                security = Security.temporary()
            except ImportError:
                raise SchedulerError(
                    "the local cluster's TLS needs the cryptography package: "
                    "pip install 'hil-spsdc[certify]' (or --workers 0)"
                ) from None
            with dask.config.set({} if self.dashboard else _NO_HTTP):
                self.cluster = LocalCluster(
                    n_workers=self.workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",
                    protocol="tls://",
                    security=security,
                    dashboard_address="127.0.0.1:8787" if self.dashboard else "127.0.0.1:0",
                    scheduler_kwargs={"dashboard": self.dashboard},
                )
            self.client = Client(self.cluster, security=security)
            if self.dashboard:
                link = self.cluster.dashboard_link
                print(f"certify: Dask dashboard on {link}", file=sys.stderr, flush=True)
        else:
            # tls://: the credentials from Dask's config (distributed.comm.tls.*)
            tls = self.scheduler.startswith("tls://")
            security = Security(require_encryption=tls)
            creds = (
                getattr(security, "tls_ca_file", None),
                getattr(security, "tls_client_cert", None),
            )
            if tls and None in creds:
                raise ConfigError(
                    f"--scheduler {self.scheduler}: no TLS credentials in Dask's config: set "
                    "distributed.comm.tls.ca-file, .client.cert and .client.key (or "
                    "DASK_DISTRIBUTED__COMM__TLS__CA_FILE, ...__CLIENT__CERT, ...__CLIENT__KEY)"
                )
            try:
                self.client = Client(self.scheduler, timeout=5, security=security)
            except (OSError, TimeoutError, ValueError, TypeError) as exc:
                raise SchedulerError(
                    f"--scheduler {self.scheduler}: cannot reach the Dask scheduler ({exc})"
                ) from None
        return self.client

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None:  # stopped (Ctrl-C): the cancelled tasks are no news
            import logging

            logging.getLogger("distributed").setLevel(logging.ERROR)
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()  # type: ignore[attr-defined]


class ProgressLine:
    """``runs done, worst margin so far, ETA`` on stderr, redrawn in place on a terminal."""

    def __init__(self, label: str, total: int, stream: object = None) -> None:
        self.label, self.total = label, total
        self.stream = stream or sys.stderr
        self.done = 0
        self.worst = math.inf
        self.t0 = time.perf_counter()

    def __call__(self, res: ChunkResult, n: int) -> None:
        self.done += n
        if res.min_margin.size:
            self.worst = min(self.worst, float(np.nanmin(res.min_margin)))
        wall = time.perf_counter() - self.t0
        eta = wall / self.done * (self.total - self.done)
        tty = getattr(self.stream, "isatty", lambda: False)()
        end = "\r" if tty and self.done < self.total else "\n"
        print(
            f"certify {self.label}: {self.done}/{self.total} runs, worst margin "
            f"{self.worst:.3f} N m, {wall:.1f} s, ETA {eta:.0f} s",
            end=end,
            file=self.stream,  # type: ignore[arg-type]
            flush=True,
        )
