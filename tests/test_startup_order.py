"""A drive that comes up after the host: ``hil run`` started before the motors' power (or
``hil sim`` started a moment after ``hil run``, as a user at two terminals does). Every
profile waits its ``startup_timeout_s`` for the drives, then enables them.

A request/response drive (MIT, moteus, Robstride) hears nothing before it is up, and only
answers frames, so a host that sends its start-up frame once waits its whole
``startup_timeout_s`` for an answer that never comes: ``hil run`` then fails "no feedback
within 90 s", every motor silent, and the twin's report shows it heard no frame at all
(the vcan guest: a Robstride rig whose twin took longer to start than the host). The host
asks again while a drive is silent; each drive then answers, and the run enables. CiA 402
waited one heartbeat timeout and an SDO answer (0.7 s), whatever the start-up timeout.
"""

from __future__ import annotations

import threading
import time

import can
import pytest
from can_helpers import rig_config

from hil.drives.polled import ASK_AGAIN_S
from hil.protocols.state import DriveState

REQUEST_RESPONSE = ("mit", "moteus", "robstride")
CONFIGS = {p: f"config/sim_{p}.toml" for p in ("cia402", "odrive", *REQUEST_RESPONSE)}
CONFIGS["hil"] = "config/demo.toml"
LATE_S = 3 * ASK_AGAIN_S  # the twin starts after the host's first frames, and two more


@pytest.mark.parametrize("profile", list(CONFIGS))
def test_drives_powered_after_the_host_are_waited_for(profile):
    from hil.drives.polled import RequestIO
    from hil.plugins import load_simulator

    cfg = rig_config(CONFIGS[profile], run={"lockstep": False})
    ((prof, ctx),) = cfg.contexts()
    fd = cfg.bus.fd
    host_bus, twin_bus = (
        can.Bus(interface="virtual", channel=cfg.bus.channel, fd=fd) for _ in range(2)
    )
    plant = load_simulator().make_plant(cfg.robot)
    plant.reset([0.0] * cfg.robot.n)
    io = prof.open_io(ctx, host_bus)
    node = prof.sim_factory()(ctx, twin_bus, plant, False)
    threads: list[threading.Thread] = []
    power_on = threading.Timer(LATE_S, lambda: threads.append(node.start_thread()))
    try:
        power_on.start()
        t0 = time.monotonic()
        io.startup(10 * LATE_S, enable=True)
        waited = time.monotonic() - t0
        assert io.drive_state == [DriveState.ENABLED] * len(ctx.joints), io.drive_state
        assert waited >= LATE_S  # it was answered by the twin, not by something before it
        assert io.bus_fault is None and io.drive_fault is None
        if isinstance(io, RequestIO):  # asked again: the asks before the twin was up given up
            assert io.counters.extra["lost_replies"] >= len(ctx.joints), io.counters.extra
        io.disable(1.0)
        assert io.bus_fault is None, io.bus_fault
    finally:
        power_on.cancel()
        node.stop()
        for t in threads:
            t.join(2)
        host_bus.shutdown()
        twin_bus.shutdown()


def test_a_drive_that_never_comes_is_still_named_after_the_timeout():
    """Asking again does not stretch the timeout, nor hide which drive is silent."""
    from hil.errors import StartupError

    cfg = rig_config("config/sim_mit.toml", run={"lockstep": False})
    ((prof, ctx),) = cfg.contexts()
    bus = can.Bus(interface="virtual", channel=cfg.bus.channel)
    tap = can.Bus(interface="virtual", channel=cfg.bus.channel)
    try:
        io = prof.open_io(ctx, bus)
        t0 = time.monotonic()
        with pytest.raises(StartupError, match=r"joint 1 \(motor \d+\): silent"):
            io.startup(4 * ASK_AGAIN_S, enable=True)
        assert time.monotonic() - t0 < 4 * ASK_AGAIN_S + 0.5
        sent = []
        while (m := tap.recv(0.0)) is not None:
            sent.append(m)
        # one rest frame per drive per ask: four asks in the timeout
        assert len(sent) == 4 * len(ctx.joints), [hex(m.arbitration_id) for m in sent]
    finally:
        bus.shutdown()
        tap.shutdown()
