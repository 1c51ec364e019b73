"""``hil bench``: timing figures of the whole stack on this machine (printed, never asserted).

Real-time: the demo rig (loop + simulated drives + plant, virtual bus) at a
given rate, measuring each cycle's start against its absolute deadline
(jitter), SYNC-to-last-torque-frame latency, missed deadlines and the loop
thread's CPU share. Lockstep: the paper's experiment through the same stack
as fast as it goes (real-time factor).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

from .rig import run
from .runconfig import RunConfig, load_run_config


def percentiles(values: Any, n: int) -> dict[str, float]:
    data = sorted(abs(v) for v in values[:n]) or [0.0]

    def q(p: float) -> float:
        return float(data[min(len(data) - 1, int(p * len(data)))])

    return {"p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": float(data[-1])}


def bench_realtime(
    cfg: RunConfig, rate_hz: float, duration_s: float, record: bool
) -> dict[str, Any]:
    period = 1.0 / rate_hz
    cfg = cfg.with_overrides(
        run={"period_s": period, "duration_s": duration_s, "lockstep": False},
        log={"enabled": record},
        telemetry={"enabled": record},
    )
    history = round(duration_s * rate_hz) + 16
    captured: dict[str, Any] = {}

    def grow(loop: Any) -> None:
        from array import array

        loop.history = history
        for name in ("lateness_us", "latency_us", "compute_us"):
            setattr(loop.stats, name, array("d", bytes(8 * history)))
        captured["loop"] = loop

    with open(os.devnull, "w") as quiet:
        report = run(cfg, with_sim=True, quiet=True, record=record, on_loop=grow, out=quiet)
    s = report.stats
    n = s.cycles
    lat = percentiles(s.latency_us, n)
    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "cycles": n,
        "jitter_us": percentiles(s.lateness_us, n),
        "missed": s.missed,
        "stale": s.stale_cycles,
        "latency_us": {"p50": lat["p50"], "p99": lat["p99"]},
        "compute_us": percentiles(s.compute_us, n),
        "cpu_share": s.cpu_s / max(duration_s, 1e-9),
        "dropped_records": int(report.telemetry.get("dropped", 0)) if record else 0,
        "fault": s.fault,
    }


def bench_lockstep(cfg: RunConfig, duration_s: float = 10.0) -> float:
    cfg = cfg.with_overrides(
        run={"lockstep": True, "duration_s": duration_s},
        log={"enabled": False},
        telemetry={"enabled": False},
    )
    t0 = time.perf_counter()
    with open(os.devnull, "w") as quiet:
        run(cfg, with_sim=True, quiet=True, record=False, out=quiet)
    return duration_s / (time.perf_counter() - t0)


def cmd_bench(args: argparse.Namespace) -> int:
    cfg = load_run_config(args.config)
    cfg = cfg.with_overrides(bus={"channel": f"hil-bench-{time.monotonic_ns()}"})
    result = bench_realtime(cfg, args.rate, args.duration, record=args.record)
    result["lockstep_rtf"] = bench_lockstep(cfg)
    if args.json:
        print(json.dumps(result))
        return 0
    j, lt = result["jitter_us"], result["latency_us"]
    print(
        f"real time on the virtual bus with the plant, {args.rate:g} Hz for {args.duration:g} s"
        f" (telemetry and recording {'on' if args.record else 'off'}):"
    )
    print(
        f"  period jitter   p50 {j['p50']:8.1f}  p99 {j['p99']:8.1f}  p99.9 {j['p999']:8.1f}  "
        f"max {j['max']:8.1f} us"
    )
    print(
        f"  missed deadlines {result['missed']} of {result['cycles']} cycles; "
        f"stale {result['stale']}"
    )
    print(f"  SYNC-to-torque  p50 {lt['p50']:8.1f}  p99 {lt['p99']:8.1f} us")
    print(f"  loop CPU share  {100 * result['cpu_share']:.1f} % of one core")
    print(
        f"lockstep: {result['lockstep_rtf']:.1f}x real time (paper's experiment, whole CAN stack)"
    )
    return 0


def add_bench_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help="timing figures of the loop on this machine")
    p.add_argument("--config", type=Path, default=Path("config/demo.toml"))
    p.add_argument("--rate", type=float, default=400.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--record", action="store_true", help="telemetry and MCAP recording on")
    p.set_defaults(func=cmd_bench)
