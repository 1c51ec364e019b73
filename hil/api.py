"""The Python API: what the ``hil`` commands do, for scripts (re-exported by ``hil``).

::

    import hil

    cfg = hil.load("config/sim_cia402.toml", run={"lockstep": True, "duration_s": 5.0})
    result = hil.simulate(cfg)            # hil demo: the loop and the simulated drives here
    print(result.summary["settle_time_s"], result.trajectory.q[-1])

    with hil.serve_sim(cfg) as sim:       # hil sim: the simulated drives alone, in threads
        hil.reset_drives(cfg)             # hil reset
        result = hil.run(cfg)             # hil run: the loop against the drives on the bus

    log = hil.read_log(result.log_path)   # hil replay: a recorded run's trajectory, figures

Every function raises a :class:`~hil.errors.HilError` subclass (the CLI's exit codes)
for what the CLI would report as an error; a run that ends in a latched fault returns
normally, with ``result.faulted`` and ``result.fault``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ConfigError

if TYPE_CHECKING:
    from .loop import ControlLoop
    from .rig import RunReport
    from .runconfig import RunConfig
    from .telemetry.mcap_io import LogData
    from .trajectory import Trajectory

#: The paper's settling band (degrees), as ``hil paper`` and ``hil replay`` use it.
SETTLE_BAND_DEG = 1.0


@dataclass
class Result:
    """One run: the rig's report, every cycle's signals, and their summary."""

    report: RunReport
    trajectory: Trajectory
    summary: dict[str, Any]
    log_path: Path | None = None

    @property
    def faulted(self) -> bool:
        return self.report.faulted

    @property
    def fault(self) -> str:
        """The latched fault's text ('' if none)."""
        return self.report.stats.fault


@dataclass
class RunLog:
    """A recorded run (MCAP log): its trajectory, summary, events and the raw log."""

    data: LogData
    trajectory: Trajectory
    summary: dict[str, Any]
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        """False for a log cut short by a crash (read up to its last complete chunk)."""
        return self.data.complete


def load(path: str | Path, **tables: dict[str, Any]) -> RunConfig:
    """A run config, validated, with some tables' fields overridden (``run={...}``)."""
    from .runconfig import load_run_config

    cfg = load_run_config(Path(path))
    try:
        return cfg.with_overrides(**tables)  # a ConfigError names the file, table and key
    except (TypeError, AttributeError) as exc:
        raise ConfigError(f"{path}: cannot override {', '.join(tables)}: {exc}") from None


def simulate(
    cfg: RunConfig,
    *,
    quiet: bool = True,
    sim_hook: Callable[[Any], None] | None = None,
    on_loop: Callable[[ControlLoop], None] | None = None,
) -> Result:
    """The rig with its simulated drives and arm in this process (``hil demo``).

    ``sim_hook(node)`` sees each simulated drive node before the run starts (fault
    injection in tests); ``on_loop(loop)`` the control loop.
    """
    return _run(cfg, with_sim=True, quiet=quiet, sim_hook=sim_hook, on_loop=on_loop)


def run(
    cfg: RunConfig, *, quiet: bool = True, on_loop: Callable[[ControlLoop], None] | None = None
) -> Result:
    """The control loop against the drives on ``cfg``'s bus (``hil run``)."""
    return _run(cfg, with_sim=False, quiet=quiet, on_loop=on_loop)


def _run(cfg: RunConfig, with_sim: bool, **kw: Any) -> Result:
    """Every cycle comes back: from the log if one is written, else from a ring in memory
    big enough for the whole run (so an endless run needs a log)."""
    from .controllers import make_controller
    from .model import make_model
    from .record import RecordLayout, RecordRing
    from .rig import run as run_rig
    from .telemetry.mcap_io import read_log as read_mcap
    from .telemetry.mcap_io import to_trajectory
    from .trajectory import summarize

    logged = cfg.log.enabled
    ring = None
    if not logged:
        if cfg.run.duration_s <= 0:
            raise ConfigError(
                f"{cfg.path}: a run until stopped (run.duration_s = 0) keeps its cycles only "
                "in a log: set log.enabled = true or a duration"
            )
        model = make_model(cfg.robot)
        ctrl = make_controller(model, cfg.gains, cfg.run.period_s, cfg.q_d)
        cycles = round(cfg.run.duration_s / cfg.run.period_s)
        ring = RecordRing(RecordLayout(model.n, model.p, ctrl.state_layout()), cycles + 16)
    try:
        report = run_rig(cfg, with_sim=with_sim, ring=ring, **kw)
        if ring is not None:
            traj = _ring_trajectory(ring, cfg)
        else:
            assert report.log_path is not None
            traj = to_trajectory(read_mcap(report.log_path))
    finally:
        if ring is not None:
            ring.close()
    return Result(report, traj, summarize(traj, SETTLE_BAND_DEG), report.log_path)


def _ring_trajectory(ring: Any, cfg: RunConfig) -> Trajectory:
    """The rows the loop recorded, as the log's reader would give them back."""
    from .trajectory import Trajectory

    layout = ring.layout
    rows = np.array([list(r) for r in ring.drain()], dtype=float)
    k = len(rows)

    def column(name: str, width: int) -> np.ndarray:
        where = layout.offsets.get(name)
        if where is None:  # a state this controller does not declare reads as zeros
            return np.zeros((k, width))
        off, w = where
        return rows[:, off : off + w] if k else np.zeros((0, w))

    n, p = layout.n, layout.p
    return Trajectory(
        controller=cfg.gains.kind,
        period_s=cfg.run.period_s,
        t=column("t", 1)[:, 0],
        q=column("q", n),
        q_d=column("q_d", n),
        u=column("u", n),
        tau=column("tau", n),
        theta_hat=column("theta_hat", p),
        phi_c=column("phi_c", p),
        q_c=column("q_c", n),
        vartheta=column("vartheta", n),
        torque_bounds=tuple(cfg.robot.torque_bounds),
        meta={"cycles": column("cycle", 1)[:, 0].astype(np.int64)},
    )


class SimDrives:
    """The simulated drive nodes :func:`serve_sim` runs, one thread each."""

    def __init__(self, nodes: list[Any]) -> None:
        self.nodes = nodes
        self.errors: list[BaseException] = []
        self._threads = [
            threading.Thread(target=self._serve, args=(n,), name="firmware-sim", daemon=True)
            for n in nodes
        ]

    def _serve(self, node: Any) -> None:
        try:
            node.run()
        except BaseException as exc:  # one node down is the rig down: re-raised at the end
            self.errors.append(exc)
            self.stop()

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def running(self) -> bool:
        return all(t.is_alive() for t in self._threads)

    def stop(self) -> None:
        for node in self.nodes:
            node.stop()

    def join(self, timeout_s: float = 2.0) -> None:
        for t in self._threads:
            if t.is_alive():
                t.join(timeout_s)


@contextmanager
def serve_sim(cfg: RunConfig, lockstep: bool | None = None) -> Iterator[SimDrives]:
    """The simulated drives of ``cfg`` on its bus, each node in a thread (``hil sim``).

    ``lockstep`` None: the ``[sim]`` table's ``time_mode``. The nodes stop and their
    buses close when the block ends; an exception a node raised is raised then.
    """
    from .bus import open_bus
    from .plugins import load_simulator

    buses = [open_bus(cfg.bus_of(g)) for g in cfg.groups]
    sim = SimDrives([])
    try:
        sim = SimDrives(load_simulator().make_nodes(cfg, buses, lockstep=lockstep))
        sim.start()
        yield sim
    finally:
        sim.stop()
        sim.join()
        for b in buses:
            b.shutdown()
    if sim.errors:
        raise sim.errors[0]


def reset_drives(cfg: RunConfig) -> list[str]:
    """Clear the drives' latched faults (``hil reset``); each joint's state after it."""
    from .bus import open_bus
    from .rig import make_io

    buses = [open_bus(cfg.bus_of(g)) for g in cfg.groups]
    try:
        io = make_io(cfg, buses)
        # Heartbeats tell each drive's state early; a drive in lockstep beats only while
        # SYNCs advance its time, so this is no more than a short look.
        io.wait_until(lambda: all(io.heard), min(cfg.run.startup_timeout_s, 0.5))
        io.reset(cfg.run.startup_timeout_s)
        return [s.name for s in io.drive_state]
    finally:
        for b in buses:
            b.shutdown()


def read_log(path: str | Path) -> RunLog:
    """A run's MCAP log (complete, or cut short by a crash): what ``hil replay`` reports."""
    from .telemetry.mcap_io import read_log as read_mcap
    from .telemetry.mcap_io import to_trajectory
    from .telemetry.messages import EVENTS
    from .trajectory import summarize

    data = read_mcap(Path(path))
    traj = to_trajectory(data)
    return RunLog(data, traj, summarize(traj, SETTLE_BAND_DEG), list(data.messages(EVENTS)))
