"""The fault-injection layer itself: [faults], --inject, FaultyBus, the refusals."""

from __future__ import annotations

import io
import itertools
import re
import time

import can
import pytest
from can_helpers import DROPPY, demo_config, rig_config

from hil.cli import main
from hil.errors import ConfigError
from hil.faults import CAN_ERR_BUSOFF, FaultConfig, FaultyBus, apply_injections
from hil.protocols.default import Codec, WireConfig
from hil.rig import run

CODEC = Codec(WireConfig())
_CH = itertools.count()


def pair(**faults):
    """A FaultyBus (host side) and a plain receiver on a fresh virtual channel."""
    ch = f"faults-unit-{next(_CH)}"
    inner = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    fb = FaultyBus(inner, FaultConfig(**faults), CODEC, 0.0025, "host")
    return fb, rx


SYNC_ID = 0x010  # the default protocol's SYNC


def sync(k):
    return can.Message(arbitration_id=SYNC_ID, data=CODEC.encode_sync(k), is_extended_id=False)


def torque(node, k, tau=1.0):
    return can.Message(
        arbitration_id=CODEC.torque_id(node),
        data=CODEC.encode_torque(node, tau, k),
        is_extended_id=False,
    )


def received(rx, timeout=0.05):
    out = []
    while (m := rx.recv(timeout)) is not None:
        out.append(m)
    return out


def test_defaults_are_all_off():
    f = FaultConfig()
    assert not f.active and not f.frame_faults and not f.sim_faults and not f.loop_faults
    cfg = demo_config()
    assert cfg.faults == f
    assert "faults" in cfg.resolved()  # recorded in every log


@pytest.mark.parametrize(
    ("kwargs", "expected"),
    [
        ({"drop_rate": 1.5}, "drop_rate must be in [0, 1]"),
        ({"drop_count": 3}, "needs both drop_count > 0 and drop_at_cycle"),
        ({"node_dies_at_cycle": 0}, "cycle >= 1"),
        ({"frames": ("state", "bogus")}, "'bogus' is not one of"),
        ({"delay_s": 2.0}, "delay_s must be in [0, 1] s"),
        ({"babble_id": 0x800}, "11-bit CAN id"),
        ({"loop_stall_s": 0.1}, "loop_stall_at_cycle"),
        ({"from_cycle": 0}, "from_cycle must be >= 1"),
    ],
)
def test_bad_fault_config_is_one_config_error(kwargs, expected):
    with pytest.raises(ConfigError, match=expected.replace("[", r"\[").replace("(", r"\(")) as e:
        FaultConfig(**kwargs)
    assert "\n" not in str(e.value)


def test_inject_names_values_and_times():
    cfg = demo_config()
    got = apply_injections(
        cfg, ["node_dies", "drop_rate=0.01", "side=host", "frames=sync,torque", "drive_fault=2s"]
    ).faults
    assert got.node_dies_at_cycle == 400  # 1 s into the run at 400 Hz
    assert got.drive_fault_at_cycle == 800
    assert got.drop_rate == 0.01 and got.side == "host" and got.frames == ("sync", "torque")
    for bad, msg in [
        (["nope"], "unknown fault 'nope'"),
        (["drop_rate"], "needs a value"),
        (["drop_rate=lots"], "drop_rate: expected a number"),
        (["side=left"], "side: expected one of"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            apply_injections(cfg, bad)


def test_drop_burst_duplicate_and_reorder_on_the_wire():
    fb, rx = pair(drop_at_cycle=5, drop_count=2, frames=("torque",), from_cycle=8,
                  duplicate_rate=1.0, until_cycle=8)  # fmt: skip
    try:
        for k in range(4, 10):
            fb.send(sync(k))
            fb.send(torque(1, k))
            fb.send(torque(2, k))
        got = [(m.arbitration_id, CODEC.decode_torque_fast(m.data)[1]) for m in received(rx)
               if m.arbitration_id != SYNC_ID]  # fmt: skip
    finally:
        fb.shutdown()
        rx.shutdown()
    t1, t2 = CODEC.torque_id(1), CODEC.torque_id(2)
    assert got == [(t1, 4), (t2, 4), (t1, 6), (t2, 6), (t1, 7), (t2, 7),
                   (t1, 8), (t1, 8), (t2, 8), (t2, 8), (t1, 9), (t2, 9)]  # fmt: skip
    assert fb.counters.dropped == 2 and fb.counters.duplicated == 2

    fb, rx = pair(reorder_rate=1.0, frames=("torque",), until_cycle=1)
    try:
        fb.send(sync(1))
        fb.send(torque(1, 1))
        fb.send(torque(2, 1))  # releases the first, is held itself (rate 1)
        fb.send(sync(2))  # outside the window: goes out, the held frame right after it
        ids = [m.arbitration_id for m in received(rx)]
    finally:
        fb.shutdown()
        rx.shutdown()
    assert ids == [SYNC_ID, t1, SYNC_ID, t2]  # each held frame goes right after the next one
    assert fb.counters.reordered == 2


def test_a_held_frame_keeps_its_payload_when_the_sender_reuses_the_message():
    fb, rx = pair(reorder_rate=1.0, frames=("torque",), until_cycle=1)
    try:
        fb.send(sync(1))
        m = torque(1, 1, tau=2.0)
        fb.send(m)  # held
        m.data = bytearray(CODEC.encode_torque(1, -5.0, 1))  # what HilProtocolIO does
        fb.send(sync(2))
        got = [m for m in received(rx) if m.arbitration_id == CODEC.torque_id(1)]
    finally:
        fb.shutdown()
        rx.shutdown()
    assert [CODEC.raw_to_torque(CODEC.decode_torque_fast(m.data)[0]) for m in got] == [2.0]


def test_error_frames_send_failures_and_corruption():
    fb, rx = pair(error_frame_at_cycle=3, tx_fail_at_cycle=4, tx_fail_count=2)
    try:
        fb.send(sync(3))
        err = fb.recv(0.1)
        assert err is not None and err.is_error_frame and err.arbitration_id & CAN_ERR_BUSOFF
        with pytest.raises(can.CanOperationError):
            fb.send(sync(4))
        with pytest.raises(can.CanOperationError):
            fb.send(torque(1, 4))
        fb.send(torque(2, 4))  # the third goes out again
    finally:
        fb.shutdown()
        rx.shutdown()
    assert fb.counters.tx_failed == 2 and fb.counters.error_frames == 1

    ch = f"faults-unit-{next(_CH)}"
    inner, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    fb = FaultyBus(inner, FaultConfig(corrupt_rate=1.0, corrupt="jump"), CODEC, 0.0025, "sim")
    try:
        rx.send(sync(1))  # the sim side follows the cycle from what it receives
        assert fb.recv(0.5) is not None and fb.cycle == 1
        state = CODEC.encode_state_fast(1000, 1, 2, 0)
        fb.send(can.Message(arbitration_id=CODEC.state_id(1), data=state, is_extended_id=False))
        (got,) = received(rx)
    finally:
        fb.shutdown()
        rx.shutdown()
    assert CODEC.decode_state_fast(got.data)[0] == 1000 + (1 << 20) // 8


def test_delay_and_babble_threads_are_bounded_and_stop_with_the_bus():
    # The count bounds this babbler (its 2 s time budget is ample even on a loaded machine).
    fb, rx = pair(delay_s=0.05, frames=("torque",), babble_at_cycle=2, babble_frames=50,
                  babble_s=2.0, babble_starves=False)  # fmt: skip
    try:
        fb.send(sync(1))
        t0 = time.monotonic()
        fb.send(torque(1, 1))
        first = rx.recv(1.0)
        assert first is not None and first.arbitration_id == SYNC_ID
        delayed = rx.recv(1.0)
        assert delayed is not None and delayed.arbitration_id == CODEC.torque_id(1)
        assert time.monotonic() - t0 >= 0.04
        fb.send(sync(2))
        assert fb._babbler is not None
        fb._babbler.join(10.0)
        babble = [m for m in received(rx) if m.arbitration_id == 0x001]
    finally:
        fb.shutdown()
        rx.shutdown()
    assert len(babble) == fb.counters.babbled == 50
    assert fb._babbler is not None and not fb._babbler.is_alive()


def test_frames_sent_behind_a_delayed_one_keep_their_order():
    """What a node sends after a held frame waits behind it, as a held-up node's or a
    bridge's queue would: a delay that ends lets no frame overtake (a drive's replies
    come in order, which the polled profiles' pairing relies on)."""
    fb, rx = pair(delay_s=0.05, frames=("torque",))
    try:
        fb.send(sync(1))
        fb.send(torque(1, 1))  # held 50 ms
        fb.send(sync(2))  # not affected, sent at once: it goes behind the torque
        got = [rx.recv(1.0) for _ in range(3)]
    finally:
        fb.shutdown()
        rx.shutdown()
    assert [m.arbitration_id if m else None for m in got] == [
        SYNC_ID, CODEC.torque_id(1), SYNC_ID]  # fmt: skip
    assert got[2] is not None and got[2].data == sync(2).data


def test_faults_are_refused_against_real_drives_and_where_they_cannot_work():
    cfg = demo_config(faults={"node_dies_at_cycle": 10})
    with pytest.raises(ConfigError, match="simulated rig only"):
        run(cfg, with_sim=False, quiet=True, record=False)
    cfg = demo_config(faults={"side": "host", "delay_s": 0.01})
    with pytest.raises(ConfigError, match="inline_sim = false"):
        run(cfg, with_sim=True, quiet=True, record=False)


@pytest.mark.parametrize(
    ("config", "faults", "expected"),
    [
        ("config/sim_mit.toml", {"impersonate_at_cycle": 10}, "needs the default protocol's"),
        ("config/sim_odrive.toml", {"drop_rate": 0.1, "frames": ["config"]},
         "the odrive profile has no config frames"),
        ("config/sim_moteus.toml", {"frames": ["all"], "corrupt_rate": 0.1, "corrupt": "jump"},
         "acts on STATE frames"),
        ("config/sim_mixed.toml", {"node_dies_at_cycle": 10}, "one drive group"),
        *((f"config/sim_{p}.toml", {"side": "host", "frames": ["all"], "duplicate_rate": 1.0},
           "counts time in the host's frames")
          for p in ("mit", "odrive", "moteus", "robstride", "cia402")),
    ],
)  # fmt: skip
def test_a_profile_without_the_default_protocol_takes_only_frame_faults(config, faults, expected):
    """MIT, ODrive, moteus, Robstride, CiA 402 frames are told apart by the roles of their
    declared ids (tests/test_fault_roles.py), by the loop's cycle; a role the profile has
    not, and what needs the default protocol's frames, are refused before anything
    starts, and so is a copy of the host's
    frames in lockstep, where those twins count time in them (each copy advanced the
    arm a period: the default protocol's SYNC carries its cycle, a copy advances nothing)."""
    cfg = rig_config(config, faults=faults)
    with pytest.raises(ConfigError, match=re.escape(expected)):
        run(cfg, with_sim=True, quiet=True, record=False)


def test_inline_handler_goes_through_the_wrapper():
    cfg = demo_config(run={"duration_s": 0.5, **DROPPY}, faults={"drop_rate": 0.05, "seed": 7})
    out = io.StringIO()
    rep = run(cfg, with_sim=True, out=out, record=False)
    assert not rep.faulted and rep.stats.stale_cycles > 0
    assert "inject_drop: sim bus: dropping frames at random" in out.getvalue()


def test_hil_demo_inject_latches_the_fault_and_exits_4(capsys, tmp_path):
    code = main(["demo", "--lockstep", "--duration", "1", "--no-telemetry", "--quiet",
                 "--out", str(tmp_path / "r.mcap"), "--inject", "drive_fault=0.5s",
                 "--inject", "drive_joint=2"])  # fmt: skip
    cap = capsys.readouterr()
    assert code == 4
    assert "inject_drive_fault: drive of joint 2 (node 2)" in cap.out
    assert "fault_drive_fault:" in cap.out and "FAULT latched (DRIVE_FAULT) at cycle 200" in cap.out
    assert len(cap.err.strip().splitlines()) == 1 and "Traceback" not in cap.err
    assert "latched fault: drive of joint 2 (node 2) faulted" in cap.err
