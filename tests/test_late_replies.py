"""Replies held up for more than a period, on the profiles whose replies carry no cycle
(MIT, ODrive, moteus, Robstride): late, not another node's.

A drive or a bus held up (a slow guest, a loaded bus at a high rate) delivers a reply
after the next request went out; the host gives that request up (``lost_replies``), takes
the first reply after the new request for its answer and expects the given-up one's
(``late_replies``). Before, the late reply was taken for the new request's answer and the
new request's own, a moment later, was "a second, different reply": every such run
latched SPOOFED_FEEDBACK (on a KVM-less guest, MIT, moteus and Robstride within 25 cycles).

The drives' side holds every frame it sends for ``HOLD_S`` over a few cycles (``[faults]``
``delay_s``; what the drives send after waits behind it, in order, as a held-up node's
frames would): each run must end without a fault, the held-up replies counted, every
position taken a reply its drive sent, no older than the hold explains (outside it, the
reply to that cycle's request), the true arm inside its soft limits.
"""

from __future__ import annotations

import bisect
import math
from typing import Any

import pytest
from can_helpers import REALTIME, rig_config
from fault_cases import POLLED, TIMING
from test_duplicate_replies import Pairing, paired_run

from hil.rig import summary_lines

ONSET = 100  # 1 s at 100 Hz
#: Longer than a period and the collect's deadline (0.9 T): each held-up reply arrives
#: after the next request went out.
HOLD_S = 0.025
PERIOD_S = 0.01


def lags(pairing: Pairing) -> list[tuple[int, int, int | None]]:
    """For each position taken: joint, request, and how many replies its drive had sent
    after the one taken when the request went out (0: the request's own answer; None:
    not a reply the drive sent). The replies are paired by their bytes, the nearest
    before the request's first."""
    out = []
    for j, req, arb, data in pairing.taken:
        replies = pairing.replies[j]
        k = bisect.bisect_right([s for s, _, _ in replies], req)
        lag = None
        for i in range(min(k, len(replies) - 1), -1, -1):
            if (replies[i][1], replies[i][2]) == (arb, data):
                lag = k - i
                break
        out.append((j, req, lag))
    return out


def held_up_run(profile: str, cycles: int, hold_s: float) -> tuple[Any, Pairing, dict, Any]:
    ov: dict[str, dict[str, Any]] = {"run": {"duration_s": 2.0, "exit_on_fault": True}}
    for k, v in REALTIME.items():
        ov.setdefault(k, {}).update(v)
    held = {"side": "sim", "frames": ("all",), "delay_s": hold_s, "from_cycle": ONSET,
            "until_cycle": ONSET + cycles - 1}  # fmt: skip
    cfg = rig_config(f"config/sim_{profile}.toml", **ov).with_overrides(faults=held)
    return (*paired_run(cfg, profile), cfg)


#: Five periods and a half: five requests given up before the first held-up reply comes,
#: more than polled.LATE_REQUESTS (4) and fewer than the run's stale_limit (6). A fixed
#: four expected made the fifth reply of the backlog "a second, different one" (the vcan
#: guest, stalled that long, latched SPOOFED_FEEDBACK on moteus).
LONG_HOLD_S = 0.055


@pytest.mark.parametrize(
    ("cycles", "hold_s"),
    [(1, HOLD_S), (5, HOLD_S), (10, LONG_HOLD_S)],
    ids=["one-cycle", "five-cycles", "five-periods-late"],
)
@pytest.mark.parametrize("profile", POLLED)
def test_replies_held_up_are_late_not_another_nodes(profile, cycles, hold_s):
    for _ in range(3):
        rep, pairing, arm, run_cfg = held_up_run(profile, cycles, hold_s)
        s = rep.stats
        # A timing fault is the machine's load (the hold leaves at most 3 cycles without a
        # position, stale_limit is 6): run again.
        if not (s.fault and s.fault_reason in TIMING):
            break
    else:
        pytest.skip(f"three real-time runs spoiled by the machine's load: {s.fault}")
    s, c = rep.stats, rep.io_counters
    assert not s.fault, s.fault
    assert c.extra["lost_replies"] >= 1, c  # the hold reached past a request
    assert c.extra["late_replies"] >= 1, c  # and its replies came, late
    (line,) = [x for x in summary_lines(run_cfg, rep) if x.startswith("drive counters:")]
    for key in ("lost_replies", "late_replies"):
        assert f"{key} {c.extra[key]}" in line, line
    ages = lags(pairing)
    assert ages and all(lag is not None for _, _, lag in ages)
    worst = math.ceil(hold_s / PERIOD_S) + 1  # replies sent during the hold, at most
    assert max(lag for _, _, lag in ages) <= worst, ages  # type: ignore[type-var]
    cfg = rig_config(f"config/sim_{profile}.toml")
    for j, (lo, hi) in enumerate(cfg.safety.soft_limits_deg):
        assert lo <= arm["lo"][j] <= arm["hi"][j] <= hi, (j, arm)
    assert all(math.isfinite(v) for v in arm["lo"] + arm["hi"])
