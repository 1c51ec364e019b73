"""``hil tune`` over the shipped robots × periods × delays, each proposal run as a user would.

For each shipped run config on the default protocol (the paper's arm as ``hil demo`` runs
it, the 2-DOF URDF arm, the 3-DOF arm, the UR5e), at ``--periods``, with a one-period
actuation delay or none (``sim.actuation_delay_periods``, which the default protocol's
timing declares): a copy of the config at that period and delay; ``hil tune`` of it
(which reads both); ``hil check`` of the config with the proposal; its first ``hil demo
--lockstep --duration 10`` through the CAN stack (loop, default protocol, simulated
drives and arm). A row settles when tune wrote gains, check accepted them, and the run
exited 0 (no fault, no safety trip) with every joint within 1° at the end and a settle
time printed. One row per case, then the totals.

    python bench/tune_matrix.py [--configs demo.toml,ur5e.toml] [--periods 0.0025,0.01]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.config import read_toml

CONFIG = Path(__file__).resolve().parents[1] / "config"
CONFIGS = ("demo.toml", "arm2dof_urdf.toml", "arm3dof.toml", "ur5e.toml")


def rig_copy(name: str, period_s: float, delay: int, into: Path) -> Path:
    """The shipped run config at ``period_s`` and ``delay``, its controller the tuned file."""
    text = (CONFIG / name).read_text()
    run = read_toml(CONFIG / name)["run"]
    robot = (CONFIG / run["robot"]).resolve()
    text = text.replace(f'robot = "{run["robot"]}"', f'robot = "{robot}"')
    text = text.replace(f'controller = "{run["controller"]}"', 'controller = "tuned.toml"')
    text = re.sub(r"^period_s = .*$", f"period_s = {period_s}", text, count=1, flags=re.M)
    if "actuation_delay_periods" in text:
        raise SystemExit(f"{name}: already sets sim.actuation_delay_periods")
    text = text.replace("[sim]\n", f"[sim]\nactuation_delay_periods = {delay}\n", 1)
    out = into / "rig.toml"
    out.write_text(text)
    return out


def hil(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["hil", *args], cwd=cwd, capture_output=True, text=True)


def case(name: str, period_s: float, delay: int) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rig = rig_copy(name, period_s, delay, d)
        t0 = time.perf_counter()
        tune = hil("tune", str(rig), "--out", str(d / "tuned.toml"), cwd=d)
        dt = time.perf_counter() - t0
        if tune.returncode != 0:
            return f"refused by tune ({dt:.0f} s): {tune.stderr.strip().splitlines()[-1][:160]}"
        check = hil("check", str(rig), cwd=d)
        if check.returncode != 0:
            return f"REFUSED BY CHECK: {check.stderr.strip()[:160]}"
        demo = hil(
            "demo", "--config", str(rig), "--lockstep", "--no-telemetry", "--duration", "10", cwd=d
        )
        out = demo.stdout + demo.stderr
        settled = re.search(r"settled within 1 deg of q_d on every joint at t = ([\d.]+) s", out)
        final = re.search(r"final error \[deg\] (.*) at t", out)
        errs = [abs(float(v)) for v in final.group(1).split(",")] if final else [float("inf")]
        ok = demo.returncode == 0 and settled and max(errs) < 1.0
        verdict = "settles" if ok else f"DOES NOT SETTLE (exit {demo.returncode})"
        at = settled.group(1) if settled else "-"
        worst = max(errs)
        return f"{verdict}: tune {dt:.0f} s, settled at {at} s, final |error| max {worst:.3g} deg"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default=",".join(CONFIGS))
    ap.add_argument("--periods", default="0.0025,0.005,0.01")
    ap.add_argument("--delays", default="0,1")
    args = ap.parse_args()
    rows = []
    for name in args.configs.split(","):
        for p in (float(v) for v in args.periods.split(",")):
            for dl in (int(v) for v in args.delays.split(",")):
                row = case(name, p, dl)
                rows.append(row)
                print(f"{name:20s} T_s = {p * 1e3:4g} ms, delay {dl}: {row}", flush=True)
    n = len(rows)
    settle = sum(r.startswith("settles") for r in rows)
    refused = sum(r.startswith("refused by tune") for r in rows)
    print(f"{n} cases: {settle} settle on their first lockstep run, {refused} refused by tune"
          f" (naming the limit), {n - settle - refused} proposed but not settling")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
