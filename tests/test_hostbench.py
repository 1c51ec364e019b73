"""The host path timed apart from the simulated drives, and the stub drives of the
host-only run (figures are the bench's, never asserted here)."""

from __future__ import annotations

import time

import can
import pytest
from can_helpers import ROOT

from hil.hostbench import PROFILES, HostRun, slowed_share
from hil.inproc import handler_seconds
from hil.runconfig import load_run_config


def test_handler_time_is_counted_apart_from_the_senders():
    # The loop subtracts handler_seconds() across a cycle: it must hold the whole span of
    # an inline handler (here a 2 ms busy wait) and nothing of a queued receiver's frames.
    channel = f"test-handler-time-{time.monotonic_ns()}"
    host, sim, other = (can.Bus(interface="hil_inproc", channel=channel) for _ in range(3))
    try:

        def slow(msg: can.Message) -> None:
            end = time.perf_counter() + 0.002
            while time.perf_counter() < end:
                pass

        sim.handler = slow  # type: ignore[attr-defined]
        h0, t0 = handler_seconds(), time.perf_counter()
        host.send(can.Message(arbitration_id=0x10, data=b"\x00\x00\x00\x00", is_extended_id=False))
        spent, outer = handler_seconds() - h0, time.perf_counter() - t0
        assert 0.002 <= spent <= outer
        assert other.recv(0.1) is not None  # the queued peer got the frame, at no handler time
    finally:
        for b in (host, sim, other):
            b.shutdown()


@pytest.mark.parametrize("profile", PROFILES)
def test_stub_drives_answer_every_cycle(profile):
    # The host path table and the host-only run replace the simulated drives by replays
    # of their answers; the host's checks (cycle echo and acknowledgement, statusword,
    # heartbeat consumer, each motor's reply to its own command) must accept them for a
    # whole run on two buses, every cycle fresh.
    from hil.hostbench import run_host

    cfg = load_run_config(ROOT / "config/demo.toml")
    r = run_host(cfg, profile, 3, 2, 200.0, 0.8)  # past the 0.5 s heartbeat limit
    assert r.fault == ""
    assert r.stale == 0 and len(r.host_us) > 0
    assert len(r.host_us) + r.missed >= 160


def test_nested_handlers_are_counted_once():
    # Two inline nodes on one channel (a mixed bus): one's handler sends, the other's
    # handler runs inside it. Its 2 ms must be counted once, not once per level.
    channel = f"test-handler-nested-{time.monotonic_ns()}"
    host, a, b = (can.Bus(interface="hil_inproc", channel=channel) for _ in range(3))
    try:

        def relay(msg: can.Message) -> None:
            if msg.arbitration_id == 0x10:
                a.send(can.Message(arbitration_id=0x20, is_extended_id=False))

        def slow(msg: can.Message) -> None:
            if msg.arbitration_id == 0x20:
                end = time.perf_counter() + 0.002
                while time.perf_counter() < end:
                    pass

        a.handler, b.handler = relay, slow  # type: ignore[attr-defined]
        h0, t0 = handler_seconds(), time.perf_counter()
        host.send(can.Message(arbitration_id=0x10, is_extended_id=False))
        spent, outer = handler_seconds() - h0, time.perf_counter() - t0
        assert 0.002 <= spent <= outer
    finally:
        for bus in (host, a, b):
            bus.shutdown()


def _run(host_us: list[float], seconds: float) -> HostRun:
    from array import array

    return HostRun(array("d", host_us), array("d"), array("d"), array("d"), 0, 0, 0, 0,
                   0.0, 0.0, seconds, "")  # fmt: skip


def test_slowed_windows_are_whole_stretches_not_single_cycles():
    """A neighbour slowing the machine for 0.2 s shows; as many slow cycles spread one by
    one (each cycle's own variation) do not."""
    base = [40.0 + (k % 7) for k in range(3000)]  # 3 s at 1 kHz, p50 43
    burst = base[:1000] + [2.0 * v for v in base[1000:1200]] + base[1200:]
    spread = [2.0 * v if k % 15 == 0 else v for k, v in enumerate(base)]  # 200 slow cycles
    assert slowed_share([_run(burst, 3.0)], 43.0) == pytest.approx(200 / 3000)
    assert slowed_share([_run(spread, 3.0)], 43.0) == 0.0
    # two rounds: windows never straddle two runs; a run shorter than a window is one
    two = [_run(base[:1050], 1.05), _run([90.0] * 50, 0.05)]
    assert slowed_share(two, 43.0) == pytest.approx(50 / 1100)
