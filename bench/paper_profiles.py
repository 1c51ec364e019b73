"""The paper's experiment through the whole CAN stack in lockstep, per drive profile.

SP-SDc-ga from the paper's start for ``--duration`` simulated seconds (20, as in the
README's table of ``hil paper``) on the default protocol (``config/demo.toml``), on
CiA 402 drives as CiA 301 specifies (a synchronous RPDO acts at the next SYNC: one period
of delay), on CiA 402 drives acting on receipt (``[sim] rpdo_actuation``), and on the
request/response profiles (MIT, moteus, Robstride: the reply to command k is cycle k+1's
position, one period of delay). Prints the ``hil paper`` figures of each run; asserts
nothing. Uses only the Python API::

    python bench/paper_profiles.py [--duration 20]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import hil

ROOT = Path(__file__).resolve().parent.parent
RUNS = (
    ("default protocol (on receipt)", "demo.toml", {}),
    ("CiA 402, next SYNC (CiA 301)", "sim_cia402.toml", {}),
    ("CiA 402, on receipt", "sim_cia402.toml", {"sim": {"rpdo_actuation": "on_receipt"}}),
    ("Robstride (request/response)", "sim_robstride.toml", {}),
    ("MIT (request/response)", "sim_mit.toml", {}),
    ("moteus CAN-FD (request/response)", "sim_moteus.toml", {}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    args = ap.parse_args()
    print(f"{'profile':<32} {'settles [s]':>11} {'final error [deg]':>18} {'max |u| [N m]':>15}")
    for name, config, extra in RUNS:
        cfg = hil.load(
            ROOT / "config" / config,
            run={"lockstep": True, "duration_s": args.duration},
            bus={"channel": f"paper-{config}-{len(extra)}"},
            log={"enabled": False},
            telemetry={"enabled": False},
            **extra,
        )
        t0 = time.perf_counter()
        res = hil.simulate(cfg)
        wall = time.perf_counter() - t0
        s = res.summary
        settle = "never" if s["settle_time_s"] is None else f"{s['settle_time_s']:.4g}"
        err = ", ".join(f"{v:+.3f}" for v in s["final_error_deg"])
        umax = ", ".join(f"{v:.1f}" for v in s["max_abs_u"])
        fault = f"  FAULT {res.fault}" if res.faulted else ""
        print(f"{name:<32} {settle:>11} {err:>18} {umax:>15}  ({wall:.1f} s wall){fault}")


if __name__ == "__main__":
    main()
