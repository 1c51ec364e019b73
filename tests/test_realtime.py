"""Real-time options: what they change in the OS, and that refusals are warnings, not crashes.

Each case runs in a fresh interpreter: affinity, scheduling and mlockall are process state
that must not leak into the test session.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from hil.errors import ConfigError
from hil.realtime import RealtimeConfig, rt_on

pytestmark = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity"), reason="needs Linux scheduling calls"
)


def _run(code: str) -> dict:
    r = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs two CPUs")
def test_the_loops_cpu_is_left_to_the_loop():
    out = _run(
        """
        import json, multiprocessing, os, threading
        from hil.realtime import RealtimeConfig, apply_process, apply_thread
        cpu = max(os.sched_getaffinity(0))
        warnings = apply_process(RealtimeConfig(cpu=cpu))
        seen = {}
        def loop():
            apply_thread(0, cpu, "loop")
            seen["loop"] = sorted(os.sched_getaffinity(0))
        t = threading.Thread(target=loop); t.start(); t.join()
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(1) as pool:  # a spawned child, as the telemetry recorder is
            child = pool.apply(os.sched_getaffinity, (0,))
        print(json.dumps({"cpu": cpu, "main": sorted(os.sched_getaffinity(0)),
                          "loop": seen["loop"], "child": sorted(child), "warnings": warnings}))
        """
    )
    assert out["warnings"] == []
    assert out["loop"] == [out["cpu"]]
    assert out["cpu"] not in out["main"] and out["main"]
    assert out["cpu"] not in out["child"]


@pytest.mark.skipif(
    not os.access("/dev/cpu_dma_latency", os.R_OK | os.W_OK), reason="needs /dev/cpu_dma_latency"
)
def test_cpu_latency_request_is_held_while_the_process_lives():
    # The kernel's PM QoS value is the smallest open request: ours, 7 µs, while we hold it.
    out = _run(
        """
        import json, os, sys
        from hil.realtime import RealtimeConfig, apply_process
        def now():
            fd = os.open("/dev/cpu_dma_latency", os.O_RDONLY)
            try:
                return int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True)
            finally:
                os.close(fd)
        before = now()
        w = apply_process(RealtimeConfig(cpu_dma_latency_us=7))
        w += apply_process(RealtimeConfig(cpu_dma_latency_us=7))  # idempotent: one request
        print(json.dumps({"before": before, "held": now(), "warnings": w}))
        """
    )
    assert out["warnings"] == []
    assert out["held"] == min(7, out["before"])


def test_refused_options_degrade_to_warnings():
    # Without the privilege (RLIMIT_RTPRIO 0, RLIMIT_MEMLOCK tiny, for a non-root user) or
    # for a CPU that does not exist, each option says what it could not get and the run goes on.
    out = _run(
        """
        import json, os, resource
        from hil.realtime import RealtimeConfig, apply_process, apply_thread
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        if os.geteuid() == 0:
            os.setuid(65534)  # nobody: SCHED_FIFO and mlockall need a privilege nobody lacks
        w = apply_process(RealtimeConfig(mlockall=True, cpu_dma_latency_us=0))
        w += apply_thread(80, 4095, "loop thread")
        print(json.dumps(w))
        """
    )
    text = " | ".join(out)
    assert "mlockall refused" in text
    assert "cannot pin to CPU 4095" in text
    assert "SCHED_FIFO 80 refused" in text
    assert "cannot hold /dev/cpu_dma_latency at 0 us" in text


def test_rt_on_keeps_explicit_choices_and_fills_the_rest():
    rt = rt_on(RealtimeConfig(priority=60, cpu=0))
    assert (rt.priority, rt.cpu, rt.mlockall, rt.gc_freeze) == (60, 0, True, True)
    assert rt.sim_priority == 70 and rt.switch_interval_s == 0.0005
    assert rt.cpu_dma_latency_us == 0
    assert rt_on(RealtimeConfig(cpu_dma_latency_us=20)).cpu_dma_latency_us == 20


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"priority": 100}, "realtime.priority"),
        ({"cpu": -1}, "realtime.cpu"),
        ({"switch_interval_s": 1.0}, "realtime.switch_interval_s"),
    ],
)
def test_bad_realtime_values_are_refused(kwargs, text):
    with pytest.raises(ConfigError, match=text):
        RealtimeConfig(**kwargs)
