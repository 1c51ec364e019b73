"""``hil bench``: timing figures of the whole stack on this machine (printed, never asserted).

In one run: a bare timing loop (the machine's floor: the same sleep-then-spin on
absolute deadlines, doing nothing), the full stack (loop + simulated drives +
plant on the virtual bus, telemetry and recording off, then on), ``cyclictest``
when it is installed, and the lockstep real-time factor of the paper's
experiment. Jitter is each cycle's start against its absolute deadline. The floor
and the stacks take turns in rounds of about 10 s, so that they are compared over
the same stretch of a machine whose noise drifts. In the same rounds, the host's own
cycle apart from the simulated drives, and a host-only run (:mod:`hil.hostbench`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .clock import MonotonicClock
from .errors import ConfigError
from .hostbench import (
    FLOOR_WORK_US,
    HOST_SETUP_S,
    MATRIX,
    HostRun,
    host_cycle_json,
    limits_rows,
    print_host,
    run_host,
    summarize_host,
    work_floor,
)
from .inproc import handler_seconds
from .loop import percentiles
from .realtime import GcPause, RealtimeConfig, apply_process, apply_thread, rt_on
from .rig import RunReport, run
from .runconfig import RunConfig, load_run_config
from .signals import join_or_stop
from .templates import resolve


@dataclass
class Segment:
    """One timed run's raw samples (µs); the rounds of a bench are merged before percentiles."""

    lateness: Any
    missed: int
    seconds: float  # the slots' span
    late_wakes: int = 0
    overruns: int = 0
    latency: Any = ()
    compute: Any = ()
    cpu_s: float = 0.0
    stale: int = 0
    dropped: int = 0
    fault: str = ""
    host: Any = ()  # the host path alone per cycle (less the inline drives' time)
    busy_s: float = 0.0  # the cycles' work in the loop's thread, drives included


def summarize(segs: list[Segment]) -> dict[str, Any]:
    def cat(name: str) -> array:
        out = array("d")
        for sg in segs:
            out.extend(getattr(sg, name))
        return out

    lat = percentiles(cat("latency"), sum(len(sg.latency) for sg in segs))
    seconds = sum(sg.seconds for sg in segs)
    return {
        "cycles": sum(len(sg.lateness) for sg in segs),
        "jitter_us": percentiles(cat("lateness"), sum(len(sg.lateness) for sg in segs)),
        "missed": sum(sg.missed for sg in segs),
        "late_wakes": sum(sg.late_wakes for sg in segs),
        "overruns": sum(sg.overruns for sg in segs),
        "stale": sum(sg.stale for sg in segs),
        "latency_us": {"p50": lat["p50"], "p99": lat["p99"]},
        "compute_us": percentiles(cat("compute"), sum(len(sg.compute) for sg in segs)),
        "host_us": percentiles(cat("host"), sum(len(sg.host) for sg in segs)),
        "cpu_share": sum(sg.cpu_s for sg in segs) / max(seconds, 1e-9),
        "busy_share": sum(sg.busy_s for sg in segs) / max(seconds, 1e-9),
        "dropped_records": sum(sg.dropped for sg in segs),
        "fault": next((sg.fault for sg in segs if sg.fault), ""),
    }


def bare_loop(
    rate_hz: float, duration_s: float, rt: RealtimeConfig, spin_s: float
) -> tuple[Segment, list[str]]:
    """The floor: a thread that only wakes on absolute deadlines, with the loop's options."""
    period = 1.0 / rate_hz
    n = round(duration_s * rate_hz)
    lateness = array("d", bytes(8 * n))
    missed, wakes, late_wakes = [0], [0], [0]
    warnings: list[str] = []
    stop = threading.Event()

    def body() -> None:
        warnings.extend(apply_thread(rt.priority, rt.cpu, "bare loop"))
        clock = MonotonicClock(spin_s)
        t0 = clock.now()
        slot = k = 0
        while slot < n and not stop.is_set():  # the stack's slots: skipped ones not made up
            target = t0 + slot * period
            clock.sleep_until(target)
            late = clock.now() - target
            skipped = int(late // period)  # the control loop's skip rule and count
            missed[0] += skipped
            late_wakes[0] += skipped > 0
            slot += skipped
            lateness[k] = (late - skipped * period) * 1e6
            slot += 1
            k += 1
        wakes[0] = k

    th = threading.Thread(target=body, name="bare-loop")
    with GcPause(rt.gc_freeze):
        th.start()
        join_or_stop(th, stop.set)
    return Segment(lateness[: wakes[0]], missed[0], n * period, late_wakes[0]), warnings


def cyclictest(rate_hz: float, duration_s: float, rt: RealtimeConfig) -> dict | None:
    """``cyclictest`` from rt-tests, if installed: the kernel's own floor, in µs.

    Its histogram spans ten periods (at most 0.1 s); a percentile beyond it is reported as
    the maximum (an upper bound). ``late_wakes`` counts wakes a period or more late,
    ``missed`` the slots they cover, as the control loop counts the slots it skips.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    interval = round(1e6 / rate_hz)
    loops = round(duration_s * rate_hz)
    hist_us = min(max(1000, 10 * interval), 100_000)  # one output line per µs
    cmd = [exe, "-q", f"-i{interval}", f"-l{loops}", f"-h{hist_us}"]
    if rt.mlockall:
        cmd.append("-m")
    if rt.priority:
        cmd.append(f"-p{rt.priority}")
    if rt.cpu is not None:
        cmd.append(f"-a{rt.cpu}")
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s + 30).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return parse_cyclictest(out, interval, hist_us, duration_s)


def parse_cyclictest(out: str, interval_us: int, hist_us: int, duration_s: float) -> dict | None:
    """Percentiles from cyclictest's ``-h`` histogram: "latency count" lines, then
    "# Histogram Overflows: 00003" and "# Max Latencies: 00042" (one thread)."""
    counts: list[tuple[int, int]] = []
    for line in out.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)", line)
        if m:
            counts.append((int(m.group(1)), int(m.group(2))))
    mx = re.search(r"# Max Latencies:\s+(\d+)", out)
    ov = re.search(r"# Histogram Overflows:\s+(\d+)", out)
    if not counts or mx is None:
        return None
    overflows = int(ov.group(1)) if ov else 0
    total = sum(c for _, c in counts) + overflows
    worst = float(mx.group(1))

    def q(p: float) -> float:
        acc = 0
        for lat, c in counts:
            acc += c
            if acc >= p * total:
                return float(lat)
        return worst

    return {
        "jitter_us": {"p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": worst},
        # Slots a skipping loop would have missed; an overflow, late by the histogram's span
        # or more, counts as that span, so with overflows this is a lower bound.
        "missed": sum(c * (lat // interval_us) for lat, c in counts)
        + overflows * max(1, hist_us // interval_us),
        "overflows": overflows,
        "late_wakes": sum(c for lat, c in counts if lat >= interval_us) + overflows,
        "duration_s": duration_s,
    }


def bench_realtime(cfg: RunConfig, rate_hz: float, duration_s: float, record: bool) -> Segment:
    period = 1.0 / rate_hz
    cfg = cfg.with_overrides(
        run={"period_s": period, "duration_s": duration_s, "lockstep": False},
        log={"enabled": record},
        telemetry={"enabled": record},
        bus={"channel": f"hil-bench-{time.monotonic_ns()}"},
    )
    history = round(duration_s * rate_hz) + 16

    def grow(loop: Any) -> None:
        loop.history = history
        for name in ("lateness_us", "latency_us", "compute_us", "host_us"):
            setattr(loop.stats, name, array("d", bytes(8 * history)))
        loop.drive_seconds = handler_seconds

    with open(os.devnull, "w") as quiet:
        report = run(cfg, with_sim=True, quiet=True, record=record, on_loop=grow, out=quiet)
    _raise_if_interrupted(report)
    s = report.stats
    n = s.cycles
    return Segment(
        s.lateness_us[:n],
        s.missed,
        round(duration_s * rate_hz) * period,
        s.late_wakes,
        s.overruns,
        latency=s.latency_us[:n],
        compute=s.compute_us[:n],
        host=s.host_us[:n],
        busy_s=s.busy_s,
        cpu_s=s.cpu_s,
        stale=s.stale_cycles,
        dropped=int(report.telemetry.get("dropped", 0)) if record else 0,
        fault=s.fault,
    )


def bench_lockstep(cfg: RunConfig, duration_s: float = 10.0, repeat: int = 3) -> dict[str, float]:
    """Real-time factor of ``repeat`` lockstep runs: the best (least disturbed) and the median."""
    cfg = cfg.with_overrides(
        run={"lockstep": True, "duration_s": duration_s},
        log={"enabled": False},
        telemetry={"enabled": False},
        bus={"channel": f"hil-bench-lockstep-{time.monotonic_ns()}"},
    )
    rtf = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        with open(os.devnull, "w") as quiet:
            _raise_if_interrupted(run(cfg, with_sim=True, quiet=True, record=False, out=quiet))
        rtf.append(duration_s / (time.perf_counter() - t0))
    rtf.sort()
    return {"best": rtf[-1], "median": rtf[len(rtf) // 2]}


def _raise_if_interrupted(report: RunReport) -> None:
    """A stop signal the run took (it stopped, shut down and recorded it) ends the bench too:
    a bench that went on measuring ignored SIGTERM for a minute."""
    if report.interrupted:
        raise KeyboardInterrupt(report.interrupted)


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def cmd_bench(args: argparse.Namespace) -> int:
    if not 1.0 <= args.rate <= 10000.0:
        raise ConfigError(f"--rate must be in [1, 10000] Hz, got {args.rate:g}")
    if not 0.0 < args.duration <= 3600.0:
        raise ConfigError(f"--duration must be in (0, 3600] s, got {args.duration:g}")
    if not 0 <= args.rounds <= 1000:
        raise ConfigError(f"--rounds must be in [0, 1000] (0: one per 10 s), got {args.rounds}")
    if not 0.0 < args.host_s <= 3600.0:
        raise ConfigError(f"--host-s must be in (0, 3600] s, got {args.host_s:g}")
    cfg = load_run_config(resolve(args.config))
    if args.rt:
        cfg = dataclasses.replace(cfg, realtime=rt_on(cfg.realtime))
    rt = cfg.realtime
    warnings = apply_process(rt)
    modes = (
        {"off": False, "on": True} if args.record == "both" else {args.record: args.record == "on"}
    )
    # Interleaved rounds: a shared machine's floor drifts over minutes, and the floor and
    # the stacks must be measured over the same stretch of it to be compared.
    rounds = args.rounds or max(1, math.ceil(args.duration / 10.0))
    seg_s = args.duration / rounds
    run_cyclictest = not args.no_cyclictest and shutil.which("cyclictest") is not None
    host_s = min(seg_s, args.host_s)
    total_s = args.duration * (1 + len(modes)) + (min(args.duration, 30.0) if run_cyclictest else 0)
    if not args.no_host:  # the host-only run, and each host-path configuration with its start
        total_s += args.duration + rounds * (len(MATRIX) * (host_s + HOST_SETUP_S) + host_s)
    print(  # the figures come at the end; say so now rather than sit silent
        f"hil bench: measuring for about {total_s:.0f} s plus a lockstep run...",
        file=sys.stderr,
        flush=True,
    )
    bare_segs: list[Segment] = []
    stack_segs: dict[str, list[Segment]] = {name: [] for name in modes}
    host_only: list[HostRun] = []
    floor = array("d")
    matrix: dict[tuple[str, int, int], list[HostRun]] = {k: [] for k in MATRIX}
    stage = ""
    try:
        for k in range(rounds):
            stage = f"in round {k + 1} of {rounds}"
            sg, floor_warnings = bare_loop(args.rate, seg_s, rt, cfg.run.spin_s)
            bare_segs.append(sg)
            warnings += [x for x in floor_warnings if x not in warnings]
            for name, rec in modes.items():
                print(f"hil bench: round {k + 1} of {rounds}: the full stack, telemetry+log "
                      f"{name}", file=sys.stderr, flush=True)  # fmt: skip
                stack_segs[name].append(bench_realtime(cfg, args.rate, seg_s, rec))
            if not args.no_host:
                host_only.append(run_host(cfg, "hil", 2, 1, args.rate, seg_s))
                for key, runs in matrix.items():
                    runs.append(run_host(cfg, *key, args.rate, host_s))
                floor.extend(work_floor(args.rate, host_s, rt, cfg.run.spin_s))
        stage = "in the lockstep run"
        lockstep = bench_lockstep(cfg)
    except KeyboardInterrupt as exc:
        print(  # figures of some rounds would compare the floor and stacks unequally
            f"hil bench: stopped by {exc or 'a signal'} {stage}: no figures",
            file=sys.stderr,
            flush=True,
        )
        raise
    bare = summarize(bare_segs)
    stacks = {name: summarize(segs) for name, segs in stack_segs.items()}
    main = stacks.get("on") or stacks["off"]
    result: dict[str, Any] = {
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "rounds": rounds,
        **{k: main[k] for k in ("jitter_us", "missed", "latency_us", "cpu_share", "busy_share")},
        "lockstep_rtf": lockstep["best"],
        "lockstep_rtf_median": lockstep["median"],
        "bare_jitter_us": bare["jitter_us"],
        "bare_missed": bare["missed"],
        "bare_late_wakes": bare["late_wakes"],
        "recording": "on" if "on" in stacks else "off",
        "stacks": stacks,
        "rt": args.rt,
        "warnings": warnings,
    }
    if not args.no_host:
        table = {key: summarize_host(runs) for key, runs in matrix.items()}
        result["host_cycle_us"] = host_cycle_json(table)
        hs = summarize_host(host_only)
        result["host_only"] = {
            "missed": hs["missed"],
            "bare_missed": bare["missed"],
            "jitter_us": hs["jitter_us"],
            "late_wakes": hs["late_wakes"],
            "overruns": hs["overruns"],
            "stale": hs["stale"],
            "cpu_share": hs["cpu_share"],
            "busy_share": hs["busy_share"],
            "host_us": {"p50": hs["p50"], "p99": hs["p99"]},
            "slowed_share": hs["slowed_share"],
            "drive_us": hs["drive_us"],
            "duration_s": args.duration,
        }
        result["limits"] = limits_rows(cfg, args.rate, table)
        wf = percentiles(floor, len(floor))
        result["work_floor_us"] = {"work_us": FLOOR_WORK_US, **wf}
        result["host_s"] = host_s * rounds
    ct = cyclictest(args.rate, min(args.duration, 30.0), rt) if run_cyclictest else None
    if ct is None:
        why = "--no-cyclictest" if args.no_cyclictest else "not installed (rt-tests)"
        warnings.append(
            f"cyclictest skipped ({why}): no kernel floor to compare with"
            if args.no_cyclictest or not run_cyclictest
            else "cyclictest gave no figures: no kernel floor to compare with"
        )
    if ct is not None:
        result["cyclictest_us"] = ct["jitter_us"]
        result["cyclictest_missed"] = ct["missed"]
        result["cyclictest_late_wakes"] = ct["late_wakes"]
    if args.json:
        print(json.dumps(result))
        return 0
    print(
        f"{args.rate:g} Hz for {args.duration:g} s each ({rounds} interleaved "
        f"round{'s' if rounds != 1 else ''}) on "
        f"{os.cpu_count()} CPUs{' with --rt' if args.rt else ''}; jitter = cycle start minus "
        "its deadline, in us"
    )
    for w in warnings:
        print(f"  warning: {w}")
    head = (
        f"  {'':34} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8} {'missed':>7} {'stalls':>6}"
        f" {'overrun':>7}  p99/bare"
    )
    print(head)
    bp99 = bare["jitter_us"]["p99"]

    def row(label: str, j: dict[str, float], missed: Any, stalls: Any, over: Any) -> None:
        r = _ratio(j["p99"], bp99)
        print(
            f"  {label:34} {j['p50']:8.1f} {j['p99']:8.1f} {j['p999']:8.1f} {j['max']:8.1f} "
            f"{missed!s:>7} {stalls!s:>6} {over!s:>7}  {'' if r is None else f'{r:6.2f}x'}"
        )

    if ct is not None:
        ct_missed = f"{'>=' if ct['overflows'] else ''}{ct['missed']}"
        label = f"cyclictest, {ct['duration_s']:g} s (kernel floor)"
        row(label, ct["jitter_us"], ct_missed, ct["late_wakes"], "-")
    row("bare timing loop (floor)", bare["jitter_us"], bare["missed"], bare["late_wakes"], "-")
    for name, st in stacks.items():
        row(
            f"full stack, telemetry+log {name}",
            st["jitter_us"],
            st["missed"],
            st["late_wakes"],
            st["overruns"],
        )
    ho: dict[str, Any] | None = result.get("host_only")
    if ho is not None:
        row(
            "host-only (2 joints, stub drives)",
            ho["jitter_us"],
            ho["missed"],
            ho["late_wakes"],
            ho["overruns"],
        )
    for name, st in stacks.items():
        lt, hp = st["latency_us"], st["host_us"]
        print(
            f"  telemetry+log {name}: SYNC-to-torque p50 {lt['p50']:.1f} p99 {lt['p99']:.1f} us;"
            f" host path p50 {hp['p50']:.1f} p99 {hp['p99']:.1f} us;"
            f" loop thread busy {100 * st['busy_share']:.1f} % of the period (CPU with the"
            f" spin-wait {100 * st['cpu_share']:.1f} %); stale {st['stale']}; "
            f"dropped records {st['dropped_records']}"
            + (f"; FAULT {st['fault']}" if st["fault"] else "")
        )
    if "off" in stacks and "on" in stacks:
        r = _ratio(stacks["on"]["jitter_us"]["p99"], stacks["off"]["jitter_us"]["p99"])
        if r is not None:
            print(f"  p99 jitter with telemetry+log on / off: {r:.2f}x")
    print(
        f"  lockstep: {result['lockstep_rtf']:.1f}x real time, best of 3 (median "
        f"{result['lockstep_rtf_median']:.1f}x): the paper's experiment through the whole CAN stack"
    )
    if ho is not None:
        r = _ratio(ho["missed"], bare["missed"])
        print(
            f"  host-only: missed {ho['missed']} vs bare {bare['missed']}"
            f"{'' if r is None else f' ({r:.2f}x)'}; loop thread busy"
            f" {100 * ho['busy_share']:.1f} % of the period; host path p50"
            f" {ho['host_us']['p50']:.1f} p99 {ho['host_us']['p99']:.1f} us"
            f" ({100 * ho['slowed_share']:.1f} % of cycles in slowed windows);"
            f" the stub drives p50 {ho['drive_us']['p50']:.1f} us a cycle"
        )
        print_host(result, args.rate)
    return 0


def add_bench_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help="timing figures of the loop on this machine")
    p.add_argument(
        "--config",
        type=Path,
        default=Path("demo.toml"),
        help="run config, a file or a shipped config's name (default: shipped demo.toml)",
    )
    p.add_argument("--rate", type=float, default=400.0, help="loop rate in Hz (default: 400)")
    p.add_argument(
        "--duration", type=float, default=10.0, help="seconds per measurement (default: 10)"
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument(
        "--record",
        choices=("off", "on", "both"),
        default="both",
        help="telemetry and MCAP recording (default: both, one after the other)",
    )
    p.add_argument("--rt", action="store_true", help="real-time options on (see [realtime])")
    p.add_argument(
        "--no-cyclictest",
        action="store_true",
        help="skip the cyclictest reference (it is skipped, and said so, when not installed)",
    )
    p.add_argument(
        "--no-host", action="store_true", help="skip the host-path table and host-only run"
    )
    p.add_argument(
        "--host-s",
        type=float,
        default=2.0,
        help="seconds per round of each host-path configuration (default 2, at most a round)",
    )
    p.add_argument(
        "--rounds",
        type=int,
        default=0,
        help="interleave floor and stacks in this many rounds (default: one per 10 s)",
    )
    p.set_defaults(func=cmd_bench)
