"""A stand-in control loop for the SIGKILL test: records forever, reports what it wrote.

Run as ``python tel_producer.py LOG``; prints ``consumer PID`` once, then ``wrote K`` after
each hundred rows (cycles 0..K all published to the ring). The test SIGKILLs it.
"""

from __future__ import annotations

import sys
import time

from tel_helpers import LAYOUT, feed, run_meta, synthetic

from hil.telemetry.config import LogConfig, TelemetryConfig
from hil.telemetry.process import TelemetryProcess


def main() -> None:
    tp = TelemetryProcess(
        LAYOUT,
        LogConfig(path=sys.argv[1], flush_period_s=0.2),
        TelemetryConfig(enabled=False),
        run_meta(),
        {"robot.toml": b"[robot]\n"},
    )
    tp.start()
    tp.event(0.0, "info", "START", "producer up")
    print(f"consumer {tp.pid}", flush=True)
    k = 0
    while True:
        feed(tp.ring, (synthetic(k + i) for i in range(100)))
        k += 100
        print(f"wrote {k - 1}", flush=True)
        time.sleep(0.05)


if __name__ == "__main__":
    main()
