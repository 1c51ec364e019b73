"""The unit suite several times in a row with every core kept busy: which tests ever fail.

A test whose outcome depends on load, on chance or on where a byte boundary falls fails now
and then on a shared 2-core machine, and one such failure in CI stops a whole landing. This
runs the README's test command (``python -m pytest -q``) ``--rounds`` times while one
CPU-burner process per core (``--burners``, default ``os.cpu_count()``) spins at the
ordinary priority, then prints a table of every test that failed or errored in any round
(from each round's JUnit XML) and exits 1 if there was one, 0 if none.

    python bench/stress_suite.py [--rounds 5] [--burners N] [pytest args ...]

Arguments after the options go to pytest (``-- tests/telemetry`` runs a subset).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections import Counter
from multiprocessing.synchronize import Event
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def burn(stop: Event) -> None:
    """Spin until told to stop: floating-point work that keeps one core at 100 %."""
    x = 1.0001
    while not stop.is_set():
        for _ in range(200_000):
            x = x * 1.0000001 % 7.0 + 1.0


def failures(junit: Path) -> tuple[list[str], dict[str, int]]:
    """The ids of the failed or errored test cases in one JUnit XML, and the run's totals."""
    if not junit.exists():
        return ["<no junit xml: pytest did not finish>"], {}
    root = ET.parse(junit).getroot()
    suite = root if root.tag == "testsuite" else root.find("testsuite")
    assert suite is not None
    bad = [
        f"{case.get('classname')}::{case.get('name')}"
        for case in suite.iter("testcase")
        if case.find("failure") is not None or case.find("error") is not None
    ]
    totals = {k: int(suite.get(k, "0")) for k in ("tests", "failures", "errors", "skipped")}
    return bad, totals


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="suite runs in a row (default 5)")
    ap.add_argument("--burners", type=int, default=os.cpu_count() or 2, help="CPU-burner processes")
    args, pytest_args = ap.parse_known_args()
    if pytest_args[:1] == ["--"]:
        pytest_args = pytest_args[1:]
    if args.rounds < 1 or args.burners < 0:
        ap.error("--rounds must be at least 1 and --burners at least 0")
    stop = mp.Event()
    burners = [mp.Process(target=burn, args=(stop,), daemon=True) for _ in range(args.burners)]
    for p in burners:
        p.start()
    seen: Counter[str] = Counter()
    try:
        with tempfile.TemporaryDirectory(prefix="hil-stress-") as tmp:
            for r in range(1, args.rounds + 1):
                junit = Path(tmp) / f"round{r}.xml"
                t0 = time.monotonic()
                cmd = [
                    sys.executable,
                    "-m",
                    "pytest",
                    "-q",
                    "-p",
                    "no:cacheprovider",
                    f"--junitxml={junit}",
                    *pytest_args,
                ]
                rc = subprocess.run(cmd, cwd=ROOT, check=False).returncode
                bad, totals = failures(junit)
                seen.update(bad)
                print(
                    f"stress round {r}/{args.rounds}: rc {rc}, {totals.get('tests', 0)} tests,"
                    f" {len(bad)} failed or errored, {time.monotonic() - t0:.0f} s,"
                    f" {args.burners} burners",
                    flush=True,
                )
                for b in bad:
                    print(f"  FAILED {b}", flush=True)
    finally:
        stop.set()
        for p in burners:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
    print(
        f"\nstress: {args.rounds} rounds with {args.burners} burners; {len(seen)} tests ever failed"
    )
    for name, n in seen.most_common():
        print(f"  {n}/{args.rounds}  {name}")
    return 1 if seen else 0


if __name__ == "__main__":
    sys.exit(main())
