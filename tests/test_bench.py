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
            "--json",
            "--no-cyclictest",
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
    assert out["rate_hz"] == 400 and out["duration_s"] == 0.5
    assert out["lockstep_rtf"] > 1.0  # faster than real time at all: a functional check
    assert set(out["stacks"]) == {"off", "on"}
