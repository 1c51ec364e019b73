"""The live status printer: every event shown once, a lateness p99 over recent cycles only."""

from __future__ import annotations

import io

import numpy as np
from can_helpers import demo_config

from hil.rig import StatusPrinter, run


def _run_with(on_loop, out=None):
    loops = []

    def hook(loop):
        loops.append(loop)
        on_loop(loop)

    run(demo_config(run={"duration_s": 0.5}), with_sim=True, quiet=out is None, record=False,
        on_loop=hook, out=out)  # fmt: skip
    return loops[0]


def test_events_beyond_the_buffer_do_not_silence_the_printer():
    # 1500 events before the loop starts overflow the loop's 1024-event deque; the run's
    # own start and stop events come after and must still be printed, each once.
    out = io.StringIO()

    def flood(loop):
        for k in range(1500):
            loop.event(0.0, "info", "flood", f"event {k}")

    _run_with(flood, out)
    text = out.getvalue()
    assert "event 1499" in text and "event 0\n" not in text
    assert text.count("loop started at") == 1
    assert text.count("stopped after") == 1
    assert text.count("event 1499") == 1


def test_late_p99_covers_the_last_second_across_the_ring_wrap():
    loop = _run_with(lambda loop: None)
    s = loop.stats
    hist = loop.history
    cycles = hist + 300  # wrapped: the newest 300 samples sit at the ring's start
    s.cycles = cycles
    value = np.arange(cycles, dtype=float) % 997  # sample of cycle c is c mod 997
    for c in range(cycles - hist, cycles):
        s.lateness_us[c % hist] = value[c]
    printer = StatusPrinter(loop, io.StringIO(), quiet=True)
    window = round(1.0 / loop.timing.period_s)  # 400 cycles at 400 Hz
    recent = np.sort(value[cycles - window :])
    assert printer._late_p99() == recent[int(0.99 * window)]
