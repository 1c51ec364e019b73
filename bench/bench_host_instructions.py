"""Instructions per cycle of the host path, counted by valgrind (callgrind): a figure the
machine's load does not move, for comparing two versions of the host's code.

Runs the host bench's synthetic rig (:func:`hil.hostbench.run_host`, drives answered by
the replay stub) flat out on a manual clock for ``--cycles`` and for three times as
many, each under ``valgrind --tool=callgrind``, and prints the difference over the extra
cycles: start-up, warm-up and shutdown cancel out (the rig's clock is the manual one, so
warm-up and heartbeats come by cycle, the same in both). The count includes the replay's few
instructions per frame and the loop's own timing. Needs valgrind (``apt-get install
valgrind``); takes a minute or two per configuration.

    python bench/bench_host_instructions.py [--cycles N] [PROFILE:JOINTS:BUSES ...]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def _run(profile: str, n: int, buses: int, cycles: int) -> None:
    import time

    import hil.hostbench as hb
    from hil.clock import ManualClock
    from hil.runconfig import load_run_config
    from hil.templates import resolve

    clock = ManualClock()

    class _Time:
        """The rig's time on the loop's manual clock: the warm-up and the replayed heartbeats
        come by cycle, not at valgrind's pace, so two runs count the same frames."""

        monotonic = staticmethod(clock.now)
        monotonic_ns = staticmethod(time.monotonic_ns)
        perf_counter = staticmethod(time.perf_counter)
        sleep = staticmethod(clock.advance)

    hb.time = _Time  # type: ignore[assignment]
    hb.MonotonicClock = lambda spin_s: clock  # type: ignore[assignment,misc]
    cfg = load_run_config(resolve(Path("demo.toml")))
    hb.run_host(cfg, profile, n, buses, 1000.0, cycles / 1000.0)


def _instructions(spec: str, cycles: int) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "callgrind.out"
        r = subprocess.run(
            ["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
             __file__, "--inner", spec, "--cycles", str(cycles)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
    m = re.search(r"Collected : (\d+)", r.stderr)
    if m is None:
        raise SystemExit(f"no instruction count from valgrind:\n{r.stderr[-2000:]}")
    return int(m.group(1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("specs", nargs="*", default=["hil:2:1", "hil:7:2"])
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--inner", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.inner:
        profile, n, buses = args.inner.split(":")
        _run(profile, int(n), int(buses), args.cycles)
        return 0
    if shutil.which("valgrind") is None:
        print("valgrind not found (apt-get install valgrind)", file=sys.stderr)
        return 2
    for spec in args.specs:
        a = _instructions(spec, args.cycles)
        b = _instructions(spec, 3 * args.cycles)
        print(f"{spec:14} {(b - a) / (2 * args.cycles):10.0f} instructions per cycle")
    return 0


if __name__ == "__main__":
    sys.exit(main())
