"""`hil bench` runs and reports every figure it promises (values are not judged here)."""

from __future__ import annotations

import json
import subprocess
import sys

from can_helpers import ROOT


def test_bench_json_has_the_promised_keys():
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hil.cli",
            "bench",
            "--rate",
            "400",
            "--duration",
            "0.5",
            "--rounds",
            "2",
            "--json",
            "--no-cyclictest",
            "--host-s",
            "0.1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in (
        "rate_hz",
        "duration_s",
        "jitter_us",
        "missed",
        "latency_us",
        "cpu_share",
        "lockstep_rtf",
        "lockstep_rtf_median",
        "bare_jitter_us",
    ):
        assert key in out, key
    for key in ("p50", "p99", "p999", "max"):
        assert out["jitter_us"][key] >= 0 and out["bare_jitter_us"][key] >= 0
    assert set(out["latency_us"]) == {"p50", "p99"}
    assert out["rate_hz"] == 400 and out["duration_s"] == 0.5 and out["rounds"] == 2
    for st in out["stacks"].values():  # two rounds of 0.25 s: every slot is run or missed
        assert st["cycles"] <= 200 <= st["cycles"] + st["missed"]
        assert st["missed"] >= st["late_wakes"] + st["overruns"]  # a late wake skips >= 1 slot
    assert out["lockstep_rtf"] > 1.0  # faster than real time at all: a functional check
    assert set(out["stacks"]) == {"off", "on"}
    # The host path per profile and joint count (one bus at the top, both under "buses").
    assert set(out["host_cycle_us"]) == {"hil", "cia402", "mit", "odrive", "moteus", "robstride"}
    for per_n in out["host_cycle_us"].values():
        assert set(per_n) == {"2", "6", "7"}
        for h in per_n.values():
            assert set(h["buses"]) == {"1", "2"} and h["buses"]["1"]["p50"] == h["p50"]
            assert 0 < h["p50"] <= h["p99"]
            assert all(0.0 <= b["slowed_share"] <= 1.0 for b in h["buses"].values())
    ho = out["host_only"]
    assert {"missed", "bare_missed", "jitter_us", "slowed_share"} <= set(ho)
    assert ho["bare_missed"] == out["bare_missed"] and ho["missed"] >= 0
    assert set(ho["jitter_us"]) == {"p50", "p99", "p999", "max"}
    # The work floor: the same work every cycle, timed on the loop's deadlines.
    wf = out["work_floor_us"]
    assert wf["work_us"] > 0 and 0 < wf["p50"] <= wf["p99"] <= wf["p999"] <= wf["max"]
    # CPU beside wire: a row per configuration, naming the limit that binds.
    assert len(out["limits"]) == 6 * 3 * 2
    for row in out["limits"]:
        assert row["binds"] == ("CPU" if row["cpu_max_hz"] < row["wire_max_hz"] else "wire")
        assert row["wire_us"] > 0
    assert "measuring for about" in r.stderr  # not silent while it measures
    assert any("cyclictest skipped (--no-cyclictest)" in w for w in out["warnings"])


def test_bench_text_names_one_round_in_the_singular():
    r = subprocess.run(
        [sys.executable, "-m", "hil.cli", "bench", "--duration", "0.3", "--rounds", "1",
         "--record", "off", "--no-cyclictest", "--no-host"],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "(1 interleaved round)" in r.stdout
    assert "warning: cyclictest skipped (--no-cyclictest)" in r.stdout


def test_cyclictest_histogram_counts_its_overflows():
    # cyclictest -h prints only in-range buckets; 5 of 1000 wakes beyond the 4000 us range
    # are "Histogram Overflows". They belong in every percentile's denominator, and the
    # percentiles that fall among them can only be bounded by the maximum.
    from hil.bench import parse_cyclictest

    hist = {10: 900, 50: 85, 1000: 6, 3999: 4}
    out = "# /dev/cpu_dma_latency set to 0us\n# Histogram\n"
    out += "".join(f"{lat:06d} {hist.get(lat, 0):06d}\n" for lat in range(4000))
    out += "# Total: 000000995\n# Max Latencies: 25174\n# Histogram Overflows: 00005\n"
    out += "# Thread 0: 00017 00018 00019\n"
    r = parse_cyclictest(out, 1000, 4000, 1.0)
    assert r is not None
    # 1000 wakes: the 500th is at 10 us, the 990th at 1000 us, the 999th beyond the range.
    assert r["jitter_us"] == {"p50": 10.0, "p99": 1000.0, "p999": 25174.0, "max": 25174.0}
    # Slots covered by late wakes: 1000 us and 3999 us cover 1 and 3 periods; each overflow,
    # late by the 4000 us range or more, at least 4.
    assert r["missed"] == 6 * 1 + 4 * 3 + 5 * 4 and r["overflows"] == 5
    assert r["late_wakes"] == 6 + 4 + 5
    assert parse_cyclictest("cyclictest: command failed\n", 1000, 4000, 1.0) is None
