"""Real-time options for the loop: SCHED_FIFO, CPU affinity, locked memory, no GC pauses.

Each option degrades to a warning where the OS refuses it (no privilege, no such CPU,
another OS): a run on a laptop still runs, it just says what it could not get.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
from dataclasses import dataclass

from .config import require

_MCL_CURRENT = 1
_MCL_FUTURE = 2


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: all off by default; ``hil run/demo/bench --rt`` turns on :data:`RT_ON`."""

    priority: int = 0  # SCHED_FIFO priority of the loop thread, 1..99; 0 = normal scheduling
    sim_priority: int = 0  # the same for an in-process simulated drive node
    cpu: int | None = None  # pin the loop thread to this CPU
    sim_cpu: int | None = None
    mlockall: bool = False  # lock all pages: no page fault in the loop
    gc_freeze: bool = True  # freeze start-up objects and disable the GC during the run
    switch_interval_s: float | None = None  # sys.setswitchinterval: shorter GIL hand-offs
    # Hold /dev/cpu_dma_latency at this many µs (as cyclictest does): idle CPUs stay out of
    # deep sleep, or poll, so the loop wakes on warm caches. None: leave it to the OS.
    cpu_dma_latency_us: int | None = None

    def __post_init__(self) -> None:
        require(0 <= self.priority <= 99, "realtime.priority must be 0 (off) or 1..99")
        require(0 <= self.sim_priority <= 99, "realtime.sim_priority must be 0 (off) or 1..99")
        for name in ("cpu", "sim_cpu"):
            v = getattr(self, name)
            require(v is None or v >= 0, f"realtime.{name} must be a CPU number >= 0")
        require(
            self.switch_interval_s is None or 1e-6 <= self.switch_interval_s <= 0.1,
            "realtime.switch_interval_s must be in [1e-6, 0.1] s",
        )
        require(
            self.cpu_dma_latency_us is None or 0 <= self.cpu_dma_latency_us <= 10_000,
            "realtime.cpu_dma_latency_us must be in [0, 10000] us",
        )


def rt_on(cfg: RealtimeConfig) -> RealtimeConfig:
    """What ``--rt`` asks for: FIFO 80 (drive node 70), the last CPU for the loop, mlockall,
    CPU latency 0 (idle CPUs poll)."""
    ncpu = os.cpu_count() or 1
    return RealtimeConfig(
        priority=cfg.priority or 80,
        sim_priority=cfg.sim_priority or 70,
        cpu=cfg.cpu if cfg.cpu is not None else ncpu - 1,
        sim_cpu=cfg.sim_cpu if cfg.sim_cpu is not None else (0 if ncpu > 1 else None),
        mlockall=True,
        gc_freeze=True,
        switch_interval_s=cfg.switch_interval_s or 0.0005,
        cpu_dma_latency_us=0 if cfg.cpu_dma_latency_us is None else cfg.cpu_dma_latency_us,
    )


_CPU_LATENCY = "/dev/cpu_dma_latency"
_latency_fd: dict[int, int] = {}  # the open request, per value; the kernel drops it at exit


def _hold_cpu_latency(us: int) -> str | None:
    """Keep a PM QoS CPU latency request open for the rest of the process."""
    if us in _latency_fd:
        return None
    try:
        fd = os.open(_CPU_LATENCY, os.O_WRONLY)
        os.write(fd, us.to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        return f"cannot hold {_CPU_LATENCY} at {us} us ({exc.strerror}); CPUs may sleep deeply"
    for old in _latency_fd.values():
        os.close(old)
    _latency_fd.clear()
    _latency_fd[us] = fd
    return None


def apply_process(cfg: RealtimeConfig) -> list[str]:
    """Process-wide options, before the loop starts; returns warnings."""
    warnings: list[str] = []
    if cfg.mlockall:
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                warnings.append(f"mlockall refused ({os.strerror(err)}); pages may fault")
        except (OSError, AttributeError) as exc:
            warnings.append(f"mlockall unavailable ({exc})")
    if cfg.switch_interval_s is not None:
        sys.setswitchinterval(cfg.switch_interval_s)
    if cfg.cpu_dma_latency_us is not None:
        w = _hold_cpu_latency(cfg.cpu_dma_latency_us)
        if w:
            warnings.append(w)
    if cfg.cpu is not None:
        # The calling (main) thread leaves the loop's CPU to the loop: threads it starts and
        # processes it spawns (the telemetry recorder) inherit that, the loop pins itself back.
        try:
            others = os.sched_getaffinity(0) - {cfg.cpu}
            if others:
                os.sched_setaffinity(0, others)
        except (OSError, AttributeError) as exc:
            warnings.append(f"cannot keep other threads off CPU {cfg.cpu} ({exc})")
    return warnings


def apply_thread(priority: int, cpu: int | None, what: str) -> list[str]:
    """Scheduling of the calling thread (Linux: pid 0 is the calling thread)."""
    warnings: list[str] = []
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, AttributeError, ValueError) as exc:
            warnings.append(f"{what}: cannot pin to CPU {cpu} ({exc})")
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, AttributeError) as exc:
            warnings.append(f"{what}: SCHED_FIFO {priority} refused ({exc}); normal scheduling")
    return warnings


class GcPause:
    """Freeze what start-up allocated and keep the collector out of the run."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self._was_enabled = gc.isenabled()

    def __enter__(self) -> GcPause:
        if self.enabled:
            gc.collect()
            gc.freeze()
            gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.enabled:
            gc.unfreeze()
            if self._was_enabled:
                gc.enable()
