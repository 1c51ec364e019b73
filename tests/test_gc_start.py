"""No full garbage collection between enabling the drives and the loop's first cycle.

The run freezes what start-up allocated and keeps the collector out of the loop; its one
full collection once came after the drives were enabled, when their watchdogs already
ran. In a long-lived process (a notebook, a campaign, this test session) that collection
takes longer than a drive's watchdog, and the run started with a DRIVE_TIMEOUT.
"""

from __future__ import annotations

import gc
import time

from can_helpers import demo_config

from hil.protocols.drive_states import ENABLE_GRACE_S
from hil.rig import run

WATCHDOG_S = 0.05


def _full_collection_s() -> float:
    t = time.perf_counter()
    gc.collect()
    return time.perf_counter() - t


def test_a_big_heap_does_not_time_the_drives_out_at_start():
    # A heap a full collection takes longer over than the drives' grace after ENABLE for
    # the first set-point (then their watchdog), grown until it does on this machine.
    junk: list[list[int]] = []
    while _full_collection_s() < 1.5 * ENABLE_GRACE_S:
        assert len(junk) < 20_000_000, "a full collection stays fast: nothing to test with"
        junk += [[i] for i in range(1_000_000)]
    cfg = demo_config(
        run={"lockstep": False, "duration_s": 0.3, "inline_sim": False, "period_s": 0.01,
             "rx_deadline_fraction": 0.9},
        sim={"watchdog_timeout_s": WATCHDOG_S},
        gains={"epsilon": 1.5},  # at 10 ms the paper's 3 limit-cycles: hil check refuses it
    )  # fmt: skip
    try:
        rep = run(cfg, with_sim=True, quiet=True)
    finally:
        del junk
    assert not rep.faulted, rep.stats.fault
    assert rep.stats.cycles >= 20
