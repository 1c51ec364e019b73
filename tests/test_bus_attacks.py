"""A hostile bus (issue 14, "Safety on the bus" 1, 2, 5): what a second node can do.

Every frame on CAN reaches every node and none says who sent it. These tests put a
second node on the rig's channel (:mod:`hil.rogue`, or a bus handle of the test's own)
and check the host and the simulated drives against what the attack does: a forged
position, a second master's torque, zero or SYNC, conflicting set-points, a remote
frame, a SYNC counter going backwards. Each ends latched, the arm inside its soft
limits, no torque beyond ``tau_max`` acting on it.
"""

from __future__ import annotations

import itertools
import math
import re
from typing import Any

import can
import pytest
from can_helpers import demo_config, until
from fault_cases import watch_arm
from test_drive import Host

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.node import SimNode
from firmware_sim.plant import Arm2DofPlant
from hil.drives.default import HilProtocolIO
from hil.errors import StartupError
from hil.protocols.default import (
    Codec,
    Command,
    DriveCommand,
    DriveState,
    Emergency,
    FaultCode,
    JointState,
    Sync,
    TorqueCommand,
    WireConfig,
)
from hil.rig import run, summary_lines
from hil.rogue import Attack, RogueNode
from hil.safety import FaultReason, Safety

CODEC = Codec(WireConfig())
_CH = itertools.count()


# --------------------------------------------------------------------------- the host's eyes


class HostSide:
    """The default profile's host I/O on a virtual channel, and a second handle to send
    what a drive (or a node pretending to be one) would."""

    def __init__(self) -> None:
        ch = f"attack-{next(_CH)}"
        self.io = HilProtocolIO(can.Bus(interface="virtual", channel=ch), CODEC)
        self.other = can.Bus(interface="virtual", channel=ch)

    def state(self, node: int, counts: int, cycle: int) -> can.Message:
        arb, data = CODEC.encode(JointState(node, counts, cycle, DriveState.ENABLED, 0))
        return can.Message(arbitration_id=arb, data=data, is_extended_id=False)

    def put(self, msg: can.Message) -> None:
        """Send ``msg`` and let the host dispatch it."""
        self.other.send(msg)
        assert self.io.receive(1.0)

    def close(self) -> None:
        self.io.bus.shutdown()
        self.other.shutdown()


@pytest.fixture
def side():
    s = HostSide()
    yield s
    s.close()


def test_only_exact_standard_non_rtr_state_frames_are_positions(side):
    io = side.io
    io.begin_cycle(0)  # start-up: the cycle an all-zero frame claims to answer
    ext = side.state(1, 12345, 0)
    ext.is_extended_id = True  # the same id bits, as a 29-bit identifier
    side.put(ext)
    rtr = can.Message(arbitration_id=CODEC.state_id(1), is_extended_id=False, is_remote_frame=True)
    rtr.data = bytearray(8)  # 8 zero bytes, as SocketCAN delivers an RTR with DLC 8
    side.put(rtr)
    assert io.fresh == [False, False] and not io.heard[0] and io.q == [0.0, 0.0]
    assert io.counters.foreign_frames == 1  # the 29-bit one: another id space, ignored
    # The RTR is no drive's frame: someone asks node 1 to talk. Another master, named.
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.FOREIGN_MASTER
    assert "remote frame" in io.bus_fault.text and f"{CODEC.state_id(1):#05x}" in io.bus_fault.text
    side.put(side.state(1, 1 << 18, 0))
    assert io.fresh[0] and io.q[0] == pytest.approx(math.pi / 2)


def test_two_readings_for_one_joint_and_cycle_latch_naming_it(side):
    io = side.io
    io.begin_cycle(7)
    side.put(side.state(1, 1000, 7))
    side.put(side.state(1, 5000, 7))  # another node answering for node 1
    assert io.q[0] == CODEC.counts_to_rad(1000)  # the first reading stands
    f = io.bus_fault
    assert f is not None and f.reason is FaultReason.SPOOFED_FEEDBACK and f.joint == 0
    assert "joint 1 (node 1)" in f.text
    safety = Safety(demo_config().safety, 0.0025)
    io.drive_state = [DriveState.ENABLED] * 2
    safety.check_io(io, dry_run=False)
    assert safety.reason is FaultReason.SPOOFED_FEEDBACK and "joint 1" in safety.detail
    assert io.counters.conflicting_frames == 1


def test_duplicates_pass_and_a_late_forged_copy_is_caught(side):
    io = side.io
    io.begin_cycle(3)
    side.put(side.state(1, 10, 3))
    side.put(side.state(1, 10, 3))  # the same reading twice: a duplicate, no attack
    io.begin_cycle(4)
    side.put(side.state(1, 10, 3))  # a late duplicate: stale, nothing more
    side.put(side.state(1, 11, 3))  # a late different one: someone else answered cycle 3
    assert io.counters.stale_frames == 1
    assert io.bus_fault is not None and io.bus_fault.reason is FaultReason.SPOOFED_FEEDBACK
    assert io.counters.extra["duplicate_state"] == 1


# --------------------------------------------------------------------------- whole rig


def _attack_run(faults=None, q0=(0.0, 0.0), tau_max=(150.0, 15.0), duration=1.5, hook=None):
    """The demo rig in lockstep with ``faults``; returns the report, the arm and the node."""
    cfg = demo_config(
        run={"duration_s": duration},
        sim={"q0_deg": list(q0)},
        safety={"tau_max": list(tau_max)},
    )
    if faults:
        cfg = cfg.with_overrides(faults=faults)
    arm: dict = {}
    box: dict = {}

    def sim_hook(node):
        box["node"] = node
        watch_arm(node.plant, arm)
        if hook is not None:
            box["extra"] = hook(node, cfg)

    try:
        rep = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=sim_hook)
    finally:
        extra = box.get("extra")
        if extra is not None:
            extra.shutdown()
    return rep, arm, box["node"], cfg


def _inside(arm, cfg):
    return all(
        lo <= a <= b <= hi
        for a, b, (lo, hi) in zip(arm["lo"], arm["hi"], cfg.safety.soft_limits_deg)
    )


def test_an_impersonated_node_is_caught_in_its_first_cycle():
    rep, arm, _, cfg = _attack_run(
        {"impersonate_at_cycle": 200, "drive_joint": 1}, tau_max=(60.0, 8.0), duration=2.0
    )
    s = rep.stats
    assert _inside(arm, cfg), arm  # before: the real arm went to -272 deg
    assert s.fault_reason is FaultReason.SPOOFED_FEEDBACK and s.fault_cycle == 200
    assert "joint 1 (node 1)" in s.fault
    assert rep.io_counters.conflicting_frames >= 1
    assert any(re.search("conflicting positions [1-9]", s) for s in summary_lines(cfg, rep))


def test_an_impersonator_at_start_up_refuses_enabling():
    """The arm really at 175 deg (soft limit 170), a node answering 20 deg less for it."""

    box = {}

    def rogue(node, cfg):
        box["node"] = node
        bus = can.Bus(interface="hil_inproc", channel=cfg.bus.channel)
        r = RogueNode(bus, Codec(cfg.protocol), cfg.run.period_s,
                      [Attack("impersonate", 0, 1, offset_deg=-20.0)])  # fmt: skip
        r.start()
        return r

    with pytest.raises(StartupError, match=r"joint 1 \(node 1\)"):
        _attack_run(q0=(175.0, 0.0), hook=rogue)
    assert all(d.state is DriveState.DISABLED for d in box["node"].drives)  # never enabled


@pytest.mark.parametrize("torque", [(), (0.0, 0.0)], ids=["T", "zero"])
def test_a_second_master_sending_torque_is_caught(torque):
    rep, arm, node, cfg = _attack_run(
        {"foreign_torque_at_cycle": 200, "foreign_torque_nm": torque},
        q0=(45.0, 45.0),
        tau_max=(60.0, 8.0),
    )
    s = rep.stats
    assert arm["tau"][0] <= 60.0 and arm["tau"][1] <= 8.0  # before: 150/15 acted on the arm
    assert _inside(arm, cfg), arm
    assert s.fault_reason is FaultReason.FOREIGN_MASTER and 200 <= s.fault_cycle <= 201
    assert "only a host sends" in s.fault
    # The host's set-point arrived after the rogue's, different: the drives faulted.
    assert all(d.fault is FaultCode.SETPOINT_CONFLICT for d in node.drives), node.drives


def test_a_sync_the_host_never_hears_shows_in_the_drives_acknowledgement():
    """A second master's SYNC that only the drives receive (another segment, a gateway):
    each host set-point is refused, and the drives say so in their next STATE frame."""

    def rogue_segment(node, cfg):
        handle = node.handle

        def handled(msg):
            handle(msg)
            if msg.arbitration_id == cfg.protocol.sync_id and len(msg.data) == 4:
                c = int.from_bytes(msg.data, "little")
                if c >= 200:
                    data = CODEC.encode_sync(c + 1000)
                    handle(
                        can.Message(
                            arbitration_id=msg.arbitration_id, data=data, is_extended_id=False
                        )
                    )

        node.handle = handled

    rep, arm, _, cfg = _attack_run(hook=rogue_segment)
    s = rep.stats
    assert s.fault_reason is FaultReason.SETPOINT_MISMATCH and 200 <= s.fault_cycle <= 201
    assert "joint 1 (node 1)" in s.fault
    assert _inside(arm, cfg) and all(math.isfinite(v) for v in arm["lo"] + arm["hi"])


def test_the_drives_enforce_tau_max_given_at_start_up():
    rep, _, node, _ = _attack_run(tau_max=(60.0, 8.0), duration=0.5)
    assert not rep.stats.fault
    assert [d.torque_limit for d in node.drives] == [60.0, 8.0]


def test_a_drive_that_keeps_another_torque_limit_is_refused():
    def lower(node, cfg):
        node.drives[1].torque_bound = 5.0  # this drive will not go above 5 N m

    with pytest.raises(StartupError, match=r"joint 2 \(node 2\).*5 N m.*8 N m"):
        _attack_run(tau_max=(60.0, 8.0), hook=lower)


# --------------------------------------------------------------------------- the drive's side


@pytest.fixture
def lockstep_host():
    h = Host(TimeMode.LOCKSTEP, watchdog_s=10.0)
    assert h.wait_state(DriveState.DISABLED)
    yield h
    h.close()


def _enable(h: Host) -> None:
    h.send(DriveCommand(Command.ENABLE, 0))
    assert h.wait_state(DriveState.ENABLED)


def _states(h: Host, cycle: int) -> dict[int, JointState]:
    """Both drives' STATE frames answering SYNC ``cycle`` (however long the node takes)."""
    got: dict[int, JointState] = {}
    assert until(lambda: got.update({m.node: m for m in h.pump(0.01) if isinstance(m, JointState)
                                     and m.cycle == cycle & 0xFFFF}) or len(got) == 2)  # fmt: skip
    return got


def _acks(h: Host, nodes: set[int]) -> dict[int, int]:
    """The torque-limit acknowledgements of ``nodes``, each awaited, then a moment more for
    any other: a node that should not answer has had its chance."""
    from hil.protocols.default import TorqueLimitAck

    got: dict[int, int] = {}

    def take() -> None:
        got.update({m.node: m.raw for m in h.pump(0.01) if isinstance(m, TorqueLimitAck)})

    assert until(lambda: take() or nodes <= got.keys())
    take()
    return got


def test_conflicting_setpoints_in_one_cycle_fault_the_drive(lockstep_host):
    h = lockstep_host
    _enable(h)
    h.send(Sync(5))
    h.send(TorqueCommand(1, h.codec.torque_to_raw(5.0), 5))
    h.send(TorqueCommand(1, h.codec.torque_to_raw(6.0), 5))  # a second master's, different
    h.send(TorqueCommand(2, h.codec.torque_to_raw(1.0), 5))
    h.send(TorqueCommand(2, h.codec.torque_to_raw(1.0), 5))  # a copy: ignored
    assert h.wait_state(DriveState.FAULT)
    # Node 1 reports its FAULT while its drive handles the second frame: wait for the last.
    assert until(lambda: h.node.counters.duplicate_setpoints >= 1)
    assert h.plant.tau == [0.0, 1.0]
    emcy = [m for m in h.heard if isinstance(m, Emergency) and m.node == 1]
    assert emcy and emcy[0].code is FaultCode.SETPOINT_CONFLICT
    assert h.node.drives[1].state is DriveState.ENABLED
    assert h.node.counters.duplicate_setpoints == 1


def test_the_drive_acknowledges_the_setpoint_it_applied(lockstep_host):
    from hil.protocols.default import SetpointAck, decode_ack

    h = lockstep_host
    _enable(h)
    h.send(Sync(10))
    h.send(TorqueCommand(1, h.codec.torque_to_raw(2.0), 10))
    h.send(TorqueCommand(2, h.codec.torque_to_raw(99.0), 10))  # beyond T_2 = 15
    h.send(Sync(11))
    st = _states(h, 11)
    assert decode_ack(st[1].flags) == (10 & 0x3F, SetpointAck.APPLIED)
    assert decode_ack(st[2].flags) == (10 & 0x3F, SetpointAck.LIMITED)
    # cycle 11: no set-point at all; cycle 12: another master's SYNC 500 before ours
    h.send(Sync(12))
    assert decode_ack(_states(h, 12)[1].flags) == (11 & 0x3F, SetpointAck.NONE)
    h.send(Sync(500))
    h.send(TorqueCommand(1, h.codec.torque_to_raw(2.0), 12))  # now "late": refused
    h.send(Sync(13))  # the drive's previous SYNC is not the host's 12: the host sees that
    assert decode_ack(_states(h, 13)[1].flags) == (500 & 0x3F, SetpointAck.NONE)
    h.send(TorqueCommand(1, h.codec.torque_to_raw(2.0), 400))  # answers no SYNC of the drive
    h.send(Sync(14))
    assert decode_ack(_states(h, 14)[1].flags) == (13, SetpointAck.REFUSED)
    assert h.node.drives[0].torque == pytest.approx(2.0)  # still cycle 10's set-point


def test_the_drive_takes_a_torque_limit_only_while_disabled(lockstep_host):
    from hil.protocols.default import TorqueLimit

    h = lockstep_host
    lsb = h.codec.cfg.torque_lsb
    h.send(TorqueLimit(1, h.codec.torque_to_raw(7.5)))
    h.send(TorqueLimit(2, h.codec.torque_to_raw(40.0)))  # beyond T_2 = 15: it keeps 15
    acks = _acks(h, {1, 2})
    assert acks == {1: h.codec.torque_to_raw(7.5), 2: h.codec.torque_to_raw(15.0)}
    _enable(h)
    h.send(TorqueLimit(1, h.codec.torque_to_raw(100.0)))  # enabled: refused, 7.5 stands
    acks = _acks(h, {1})
    assert acks == {1: h.codec.torque_to_raw(7.5)}
    h.send(Sync(3))
    h.send(TorqueCommand(1, h.codec.torque_to_raw(-50.0), 3))
    assert until(lambda: h.plant.tau[0] == pytest.approx(-7.5, abs=lsb))


def lockstep_twin() -> tuple[Any, SimNode, Any]:
    """The demo arm's twin in lockstep at 2.5 ms, booted, and ``sync(counter)`` handing
    it a SYNC frame directly (the caller shuts ``node.bus`` down)."""
    cfg = demo_config()
    plant = Arm2DofPlant(cfg.robot.plant, cfg.robot.torque_bounds)
    plant.reset([0.5, 0.2])
    bus = can.Bus(interface="virtual", channel=f"attack-{next(_CH)}")
    node = SimNode(bus, CODEC, plant, NodeTiming(0.0025, TimeMode.LOCKSTEP, watchdog_s=0.02))
    node.boot()

    def sync(c: int) -> None:
        node.handle(can.Message(arbitration_id=CODEC.cfg.sync_id, data=CODEC.encode_sync(c),
                                is_extended_id=False))  # fmt: skip

    return plant, node, sync


def test_a_backwards_or_far_sync_does_not_integrate_the_lockstep_plant():
    """Lockstep time follows the host's counter; a counter behind, or far ahead, is another
    master's or a restarted host's: a new time base, never 2^32 periods of integration."""
    plant, node, sync = lockstep_twin()
    try:
        sync(100)
        sync(101)
        assert plant.time == pytest.approx(0.0025)
        sync(50)  # behind
        sync(51)
        sync(51 + (1 << 31))  # far ahead
        assert plant.time == pytest.approx(2 * 0.0025)
        assert all(math.isfinite(v) for v in plant.q + plant.dq)
        assert node.counters.time_jumps == 2
    finally:
        node.bus.shutdown()


def test_a_replayed_old_sync_then_the_next_integrates_one_period():
    """A real drive cannot jump time, nor may its twin: an old SYNC replayed (counter 62
    after 101), then the host's next (102), is one period of the host's, not the 40 from
    62; a lost SYNC (103) leaves one period too. Each counter not one ahead is counted."""
    Ts = 0.0025
    plant, node, sync = lockstep_twin()
    try:
        sync(100)
        sync(101)
        sync(62)  # replayed: behind, a new time base, nothing integrated
        sync(102)  # the host's next: one period
        assert plant.time == pytest.approx(2 * Ts)
        sync(104)  # 103 lost: still one period
        assert plant.time == pytest.approx(3 * Ts)
        assert node.counters.time_jumps == 3
    finally:
        node.bus.shutdown()


# --------------------------------------------------------------------------- CiA 402


@pytest.fixture
def cia_rig():
    from test_cia402 import HandRig

    r = HandRig()
    r.io.startup(1.0, enable=True)
    for k in range(3):
        r.cycle(k, (1.0, 0.5))
    yield r
    r.close()


def test_cia402_host_catches_a_forged_tpdo(cia_rig):
    from hil.protocols.cia402 import TPDO1_BASE

    r = cia_rig
    r.io.begin_cycle(3)
    assert r.io.collect(3, 0.05)
    counts = round(r.io.q[0] / (2 * math.pi) * r.io.cfg.counts_per_rev)
    sw = r.io._sw[0]
    forged = (counts + 5000).to_bytes(4, "little", signed=True) + sw.to_bytes(2, "little")
    r.tap_bus.send(can.Message(arbitration_id=TPDO1_BASE + 1, data=forged, is_extended_id=False))
    assert r.io.receive(0.5)
    f = r.io.bus_fault
    assert f is not None and f.reason is FaultReason.SPOOFED_FEEDBACK and "joint 1" in f.text
    assert r.io.q[0] == pytest.approx(counts * 2 * math.pi / r.io.cfg.counts_per_rev)


@pytest.mark.parametrize("what", ["sync", "rpdo", "rpdo-8-bytes", "rtr"])
def test_cia402_host_catches_another_master(cia_rig, what):
    """An 8-byte RPDO1 too: its mapped 4 bytes are processed (CiA 301 PDO, length exceeded),
    so a drive obeys it (it was only a warning)."""
    from hil.protocols.cia402 import HEARTBEAT_BASE, RPDO1_BASE, SYNC_ID

    r = cia_rig
    msg = {
        "sync": can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False),
        "rpdo": can.Message(arbitration_id=RPDO1_BASE + 2, data=bytes(4), is_extended_id=False),
        "rpdo-8-bytes": can.Message(
            arbitration_id=RPDO1_BASE + 2, data=bytes(8), is_extended_id=False
        ),
        "rtr": can.Message(  # node guarding: a CANopen master asking node 1 for its state
            arbitration_id=HEARTBEAT_BASE + 1, is_remote_frame=True, is_extended_id=False, dlc=1
        ),
    }[what]
    r.tap_bus.send(msg)
    r.io.begin_cycle(3)  # dispatches what is queued
    f = r.io.bus_fault
    events = [e for e in r.io.events if e[1] == "foreign_master"]
    assert events and f"{msg.arbitration_id:#05x}" in events[0][2]
    # The drives answer a SYNC with TPDOs: a second set of positions after one SYNC.
    # hil_inproc delivers synchronously, so those answers reach the host before the SYNC
    # that caused them (on a wire the SYNC comes first): either reason names the attack.
    expected = {FaultReason.FOREIGN_MASTER} | (
        {FaultReason.SPOOFED_FEEDBACK} if what == "sync" else set()
    )
    assert f is not None and f.reason in expected, f


def test_hil_demo_inject_a_second_master(capsys, tmp_path):
    from hil.cli import main

    code = main(["demo", "--lockstep", "--duration", "1", "--no-telemetry", "--quiet",
                 "--out", str(tmp_path / "r.mcap"), "--inject", "foreign_sync=0.5s",
                 "--inject", "foreign_sync_offset=-100"])  # fmt: skip
    cap = capsys.readouterr()
    assert code == 4
    assert "inject_sync: a second master sends SYNC, its counter -100" in cap.out
    sync = f"SYNC frame {CODEC.cfg.sync_id:#05x} that only a host sends"
    assert f"fault_foreign_master: {sync}" in cap.out
    assert "FAULT latched (FOREIGN_MASTER) at cycle 201" in cap.out
    assert re.search(r"another master's frames [1-9]\d*", cap.out)  # the summary's counter
    assert len(cap.err.strip().splitlines()) == 1 and "Traceback" not in cap.err


def test_every_lost_setpoint_and_only_those_is_unacknowledged():
    """The drives' acknowledgement against an independent count: the frames the faulty
    bus dropped on the way."""
    rep, _, _, _ = _attack_run(
        {"side": "host", "frames": ["torque"], "drop_rate": 0.05, "seed": 2}, duration=1.0
    )
    dropped = rep.faults.buses[0].counters.dropped
    assert not rep.stats.fault and dropped > 10
    assert rep.io_counters.unacked_setpoints == dropped


def test_two_different_limit_acknowledgements_are_a_spoof(side):
    from hil.protocols.default import TorqueLimitAck

    for raw in (600000, 1500000):  # the drive's answer, and another node's for it
        arb, data = CODEC.encode(TorqueLimitAck(1, raw))
        side.put(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    f = side.io.bus_fault
    assert f is not None and f.reason is FaultReason.SPOOFED_FEEDBACK and "joint 1" in f.text
    assert side.io._limit_ack[0] == 600000  # the first answer stands
