"""Run the injected-fault matrix (tests/fault_cases.py) and print its table.

Columns (docs/faults.md): the fault; the designed outcome; detected after (cycles the
loop ran from the injection's onset to the cycle that latched the fault, inclusive; the
time in brackets); the reaction seen; max |tau| per joint over every torque frame on the
wire (with tau_max), and over every integration step of the simulated arm (what acted on
it); the true arm's largest excursion beyond its soft limits, degrees (0: none); records
lost (cycles run minus rows in the MCAP log); the verdict against the design (ok, FAIL
with the reasons below the table, or "known bug").
Asserts nothing; prints figures.

Run: python bench/fault_matrix.py [--only NAME ...] [--no-zenoh]
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from fault_cases import CASES, problems, run_case, status_probe  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run these cases only")
    ap.add_argument("--no-zenoh", action="store_true", help="skip the Zenoh status checks")
    args = ap.parse_args()
    cases = [c for c in CASES if not args.only or c.name in args.only]
    if not cases:
        print(f"no such case; known: {', '.join(c.name for c in CASES)}", file=sys.stderr)
        return 2
    head = (
        f"{'fault':26} {'designed':22} {'detected after':16} {'reaction':42} "
        f"{'|tau| wire':12} {'|tau| arm':12} {'beyond':>6} {'lost':>4}  verdict"
    )
    print(head)
    print("-" * len(head))
    notes: list[str] = []
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        probe = None if args.no_zenoh else stack.enter_context(status_probe())
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fault-matrix-")))
        for case in cases:
            o = run_case(case, tmp, probe)
            bad = problems(o)
            if args.no_zenoh:
                bad = [b for b in bad if "Zenoh" not in b]
            designed = (
                f"{case.expect.name} <= {case.within}" if case.expect is not None else "no fault"
            )
            detected = f"{o.detect} ({o.detect_s:.3f} s)" if o.detect is not None else "-"
            tau = "/".join(f"{v:.1f}" for v in o.max_tau)
            applied = "/".join(f"{v:.1f}" for v in o.max_applied)
            beyond = beyond_soft_limits(o.arm_deg, o.soft_limits)
            if case.bug:
                verdict = "known bug" if bad else "FIXED? (xpass)"
                notes.append(f"{case.name}: known bug: {case.bug}")
            elif bad:
                verdict = "FAIL"
                notes += [f"{case.name}: {b}" for b in bad]
            else:
                verdict = "ok"
            if o.attempts > 1:
                verdict += f" (attempt {o.attempts})"
            print(
                f"{case.name:26} {designed:22} {detected:16} {o.reaction()[:42]:42} "
                f"{tau:12} {applied:12} {beyond:6.2f} {o.records_lost:>4}  {verdict}",
                flush=True,
            )
    print(f"\n{len(cases)} cases in {time.perf_counter() - t0:.1f} s; tau_max = 150/15 N m")
    for n in notes:
        print(f"  {n}")
    return 0


def beyond_soft_limits(
    arm_deg: list[tuple[float, float]], soft: tuple[tuple[float, float], ...]
) -> float:
    """The true arm's largest excursion past a soft limit over the run, degrees."""
    return max(
        (max(lim_lo - lo, hi - lim_hi, 0.0) for (lo, hi), (lim_lo, lim_hi) in zip(arm_deg, soft)),
        default=0.0,
    )


if __name__ == "__main__":
    sys.exit(main())
