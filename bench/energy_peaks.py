"""The energy balance's largest gain beyond its slack over clean real-time runs of every
shipped simulated rig, with CPU burners beside them: what ``safety.energy_margin_j``
must stay clear of (a clean run must never trip TORQUE_SIGN).

Each rig runs ``--runs`` times from rest to its target in real time (its drives in a
thread of their own, as ``hil demo`` runs them), at its own period and, for the 2-DOF
rigs, at 10 ms (with gains that regulate there behind a period of delay), the balance
on with a margin no run reaches; a run that latched a load-caused timing fault
(FEEDBACK_LOST, POSITION_JUMP...) is counted, its peak until then kept. Prints per rig
and period the peak's maximum and median (J), and the worst against the default margin.
Asserts nothing.

Run: python bench/energy_peaks.py [--runs 5] [--burners 2] [--duration 2] [CONFIG ...]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import statistics
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "bench")]

from can_helpers import rig_config  # noqa: E402
from stress_suite import burn  # noqa: E402

from hil.rig import run  # noqa: E402
from hil.safety import SafetyConfig  # noqa: E402

RIGS = [
    "config/demo.toml", "config/sim_mit.toml", "config/sim_moteus.toml",
    "config/sim_odrive.toml", "config/sim_robstride.toml", "config/sim_cia402.toml",
    "config/sim_mixed.toml", "config/sim_two_buses.toml", "config/arm2dof_urdf.toml",
    "config/arm3dof.toml", "config/ur5e.toml",
]  # fmt: skip
#: 10 ms: the fault matrix's real time (tests/test_duplicate_replies.py for the 2-DOF gains).
SLOW = {
    "run": {"period_s": 0.01, "rx_deadline_fraction": 0.9},
    "gains": {"epsilon": 1.5},
    "sim": {"watchdog_timeout_s": 0.25},
    "safety": {"stale_limit": 6},
}
SLOW_2DOF_KP = [525.0, 56.25]
NEVER = 1e9  # a margin no run reaches: the peak is measured, nothing trips on it


def one(path: str, slow: bool, duration: float) -> tuple[float, str]:
    """One clean real-time run: its peak (J) and the fault it latched ('' for none)."""
    ov: dict[str, dict[str, Any]] = {
        "run": {"lockstep": False, "inline_sim": False, "duration_s": duration},
        "safety": {"energy_margin_j": NEVER},
    }
    if slow:
        for k, v in SLOW.items():
            ov.setdefault(k, {}).update(v)
    cfg = rig_config(path, **ov)
    if slow:
        cfg = cfg.with_overrides(gains={"K_P": SLOW_2DOF_KP})
    box: dict[str, Any] = {}
    rep = run(cfg, with_sim=True, quiet=True, record=False, on_loop=lambda lp: box.update(lp=lp))
    energy = box["lp"].safety.energy
    peak = energy.peak if energy is not None else -math.inf
    return peak, rep.stats.fault_reason.name if rep.stats.fault else ""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5, help="runs per rig and period")
    ap.add_argument("--burners", type=int, default=2, help="CPU-burner processes beside them")
    ap.add_argument("--duration", type=float, default=2.0, help="seconds per run")
    ap.add_argument("configs", nargs="*", default=RIGS)
    args = ap.parse_args()
    default = SafetyConfig(tau_max=(1.0,), soft_limits_deg=((-1.0, 1.0),)).energy_margin_j
    stop = mp.Event()
    burners = [mp.Process(target=burn, args=(stop,), daemon=True) for _ in range(args.burners)]
    for b in burners:
        b.start()
    worst = -math.inf
    try:
        print(f"{'rig':28} {'period':>7} {'max J':>8} {'median J':>9}  faults")
        for path in args.configs:
            for slow in (False, True)[: 2 if rig_config(path).robot.n == 2 else 1]:
                peaks, faults = [], []
                for _ in range(args.runs):
                    peak, fault = one(path, slow, args.duration)
                    peaks.append(peak)
                    if fault:
                        faults.append(fault)
                top = max(peaks)
                worst = max(worst, top)
                period = "10 ms" if slow else "own"
                print(
                    f"{path:28} {period:>7} {top:8.3f} {statistics.median(peaks):9.3f}  "
                    + (", ".join(faults) or "-"),
                    flush=True,
                )
    finally:
        stop.set()
        for b in burners:
            b.join(5.0)
    print(
        f"worst {worst:.3f} J beyond the slack; default margin {default:g} J "
        f"({default / worst if worst > 0 else math.inf:.1f}x)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
