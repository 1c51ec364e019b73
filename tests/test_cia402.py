"""The CiA 402 drive profile: CST over canopen against simulated CiA 402 drives.

Whole-stack runs go through :func:`hil.rig.run` like ``tests/test_can_loop.py``;
the start-up and host-death cases drive :class:`Cia402IO` by hand next to a
:class:`Cia402SimNode`, so the drive's side can be inspected directly.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import re
import threading
import time
from typing import Any

import can
import canopen
import numpy as np
import pytest
from can_helpers import DROPPY, ROOT, demo_config, reset_at, run_recorded
from test_can_loop import reference

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.cia402_node import TRANSITIONS, Cia402SimNode, Cmd, decode_controlword
from hil.config import load_section
from hil.drives.cia402 import Cia402IO
from hil.errors import ConfigError, StartupError
from hil.experiment import closed_loop, quantizer
from hil.plugins import load_simulator
from hil.protocols.cia402 import (
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    EMCY_RPDO_TIMEOUT,
    REQUIRED_OBJECTS,
    Cia402Config,
    Cia402State,
    decode_statusword,
)
from hil.runconfig import load_run_config
from hil.safety import FaultReason

CONFIG = ROOT / "config/sim_cia402.toml"
EDS = ROOT / "config/cia402_drive.eds"
_CHANNELS = itertools.count()
S = Cia402State


def cia_config(**overrides):
    """The CiA 402 demo rig on a private channel, lockstep, no telemetry, unless overridden."""
    cfg = load_run_config(CONFIG)
    base = {
        "run": {"lockstep": True, "duration_s": 1.0, "status_period_s": 0.05},
        "bus": {"channel": f"cia-{next(_CHANNELS)}-{threading.get_ident()}"},
        "log": {"enabled": False},
        "telemetry": {"enabled": False},
    }
    for k, v in overrides.items():
        base.setdefault(k, {}).update(v)
    return cfg.with_overrides(**base)


def cia402_reference(cfg, steps, delay=1):
    """The CAN-free closed loop with this profile's quantizers: 0x6064 counts, and 0x6071
    per mille of each joint's rated torque (closed_loop quantizes joint 0, 1, 0, 1, ...);
    ``delay`` 1: a synchronous RPDO acts at the next SYNC (CiA 301), 0: on receipt."""
    lsb = [quantizer(r / 1000.0, toward_zero=True) for r in cfg.cia402.rated_torque_nm]
    joint = itertools.cycle(range(len(lsb)))
    model_plant = load_simulator().make_plant(cfg.robot)
    from hil.controllers import make_controller
    from hil.model import make_model

    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    return closed_loop(
        ctrl,
        model_plant,
        [math.radians(v) for v in cfg.sim.q0_deg],
        steps,
        cfg.robot.torque_bounds,
        position_quantizer=quantizer(2 * math.pi / cfg.cia402.counts_per_rev),
        torque_quantizer=lambda v: lsb[next(joint)](v),
        actuation_delay=delay,
    )


# --------------------------------------------------------------------------- pieces


def test_the_eds_loads_with_canopen_and_has_the_cst_objects():
    od = canopen.import_od(str(EDS), 5)
    for index in (*REQUIRED_OBJECTS, 0x1017, 0x1006, 0x6007, 0x605A, 0x603F, 0x6061):
        assert index in od, hex(index)
    assert od[0x1800][1].default == 0x185 and od[0x1400][1].default == 0x205
    assert od[0x1401][1].default & (1 << 31)  # PDO2 invalid unless someone maps it
    assert od[0x6071].data_type == canopen.objectdictionary.INTEGER16
    assert od[0x6064].data_type == canopen.objectdictionary.INTEGER32
    assert all(od[i].pdo_mappable for i in (0x6040, 0x6041, 0x6064, 0x6071))


@pytest.mark.parametrize(
    "eds,message",
    [
        (None, r"EDS file not found \(cia402.eds"),
        ("garbage\n", "cannot load the EDS: File contains no section headers."),
        ("", "the EDS lacks 0x6040"),
        ("DataType=0x0009", r"object 0x6071 \(Target torque\) has DataType 0x0009 "
         r"\(VISIBLE_STRING\); CiA 301/402 give it 0x0003 \(INTEGER16\)"),
        ("LowLimit=5", r"object 0x6007 \(Abort connection option code\) has LowLimit 5 "
         r"above its HighLimit 3"),
    ],
)  # fmt: skip
def test_a_bad_eds_is_refused_on_load_by_check_and_demo_alike(tmp_path, capsys, eds, message):
    """Once: a missing EDS passed `hil check` and ended `hil demo` in a FileNotFoundError
    traceback; a string-typed 0x6071 started the rig and died encoding the first torque;
    a LowLimit above the HighLimit passed `hil check` and failed the start-up."""
    from hil.cli import main

    rig = tmp_path / "rig.toml"
    rig.write_text(CONFIG.read_text())
    for name in ("robot_arm2dof.toml", "spsdc_ga.toml"):  # what the config names beside it
        (tmp_path / name).write_text((CONFIG.parent / name).read_text())
    if eds == "DataType=0x0009":  # 0x6071's type, and nothing else, changed
        text = EDS.read_text()
        at = text.index("[6071]")
        end = text.index("DataType=0x0003", at)
        (tmp_path / "cia402_drive.eds").write_text(text[:end] + eds + text[end + 15 :])
    elif eds == "LowLimit=5":  # 0x6007's range upside down (0..3 in the shipped EDS)
        text = EDS.read_text()
        at = text.index("LowLimit=0", text.index("[6007]"))
        (tmp_path / "cia402_drive.eds").write_text(text[:at] + eds + text[at + 10 :])
    elif eds is not None:
        (tmp_path / "cia402_drive.eds").write_text(eds)
    for cmd in (["check", str(rig)], ["demo", "--config", str(rig), "--lockstep", "--no-log"]):
        assert main(cmd) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and re.search(message, err[0]), err


def test_config_table_loads_and_refuses_nonsense():
    cfg = load_run_config(CONFIG)
    assert cfg.run.profile == "cia402"
    assert cfg.cia402.rated_torque_nm == (50.0, 5.0)
    assert cfg.cia402.eds_path(cfg.path.parent) == EDS
    assert load_section(Cia402Config, {}, "x", "cia402") == Cia402Config()
    for table, msg in (
        ({"node_ids": [1, 1]}, "unique"),
        ({"heartbeat_timeout_s": 0.1}, "twice heartbeat_period_ms"),
        ({"abort_connection_option": 0}, "must react"),
        ({"rated_torque_nm": [1.0]}, "one entry per node"),
        ({"sdo_timout_s": 1.0}, "unknown key"),
    ):
        with pytest.raises(ConfigError, match=msg):
            load_section(Cia402Config, table, "x", "cia402")


def test_statusword_and_controlword_vocabulary():
    for st in S:
        assert decode_statusword(st.statusword) is st
        assert decode_statusword(st.statusword | 0x1200) is st  # remote, mode bits
    assert decode_statusword(0x0001) is None
    assert decode_controlword(CW_SHUTDOWN) is Cmd.SHUTDOWN
    assert decode_controlword(CW_SWITCH_ON) is Cmd.SWITCH_ON
    assert decode_controlword(CW_ENABLE_OPERATION) is Cmd.ENABLE_OPERATION
    assert decode_controlword(CW_QUICK_STOP) is Cmd.QUICK_STOP
    assert decode_controlword(0x0000) is Cmd.DISABLE_VOLTAGE
    # Every state but the fault states can fault; only a fault reset leaves FAULT.
    assert all(
        (s, Cmd.FAULT) in TRANSITIONS for s in S if s not in (S.FAULT, S.FAULT_REACTION_ACTIVE)
    )
    assert [c for (s, c) in TRANSITIONS if s is S.FAULT] == [Cmd.FAULT_RESET]


# --------------------------------------------------------------------------- the experiment


def test_lockstep_reproduces_the_closed_loop_delayed_one_period(capsys):
    """CiA 301 PDO: the torque of cycle k acts from SYNC k+1. The lockstep run equals
    the CAN-free closed loop with one period of actuation delay to float precision, and a
    host (or an analysis) that assumed on-receipt actuation is off by degrees."""
    cfg = cia_config(run={"duration_s": 3.0})
    t0 = time.perf_counter()
    rep, rec = run_recorded(cfg)
    wall = time.perf_counter() - t0
    s = rep.stats
    assert s.cycles == 1200 and s.missed == 0 and s.stale_cycles == 0 and not s.fault
    ref = cia402_reference(cfg, 1200)
    assert rec["cycle"] == pytest.approx(np.arange(1200))
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-12
    assert np.max(np.abs(rec["u"] - ref.u)) < 1e-9
    assert np.max(np.abs(rec["theta_hat"] - ref.theta_hat)) < 1e-12
    assert np.max(np.abs(rec["phi_c"] - ref.phi_c)) < 1e-12
    undelayed = cia402_reference(cfg, 1200, delay=0)
    dq = np.degrees(np.max(np.abs(rec["q"] - undelayed.q), axis=0))
    with capsys.disabled():
        print(
            f"\n  CiA 402 lockstep: 1200 cycles in {wall:.2f} s wall incl. start-up "
            f"(x{3.0 / wall:.1f} real time); next-SYNC vs on-receipt actuation: max |dq| "
            f"{dq} deg"
        )
    assert np.all(dq > 0.5)


def test_on_receipt_actuation_reproduces_the_undelayed_closed_loop():
    """[sim] rpdo_actuation = "on_receipt": the zero-order hold at the sampling instant, as
    the default protocol's drives (whose run it then matches within the per-mille step)."""
    cfg = cia_config(run={"duration_s": 3.0}, sim={"rpdo_actuation": "on_receipt"})
    rep, rec = run_recorded(cfg)
    assert not rep.stats.fault
    ref = cia402_reference(cfg, 1200, delay=0)
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-12
    assert np.max(np.abs(rec["u"] - ref.u)) < 1e-9
    dcfg = demo_config(run={"duration_s": 3.0})
    _, drec = run_recorded(dcfg)
    dref = reference(dcfg, dcfg.protocol.counts_per_rev, dcfg.protocol.torque_lsb)
    assert np.max(np.abs(drec["q"] - dref.q)) < 1e-12
    dq = np.degrees(np.max(np.abs(rec["q"] - drec["q"]), axis=0))
    assert np.all(dq < 0.05)  # the per-mille torque step (0.05 / 0.005 N m) hardly shows


def test_real_time_two_seconds_runs_and_reports(capsys):
    """Timing is reported, not judged (shared 2-core machine): a starved run may end in a
    timing fault -- feedback loss, or a drive's communication timeout -- never a crash."""
    cfg = cia_config(run={"lockstep": False, "duration_s": 2.0})
    rep, rec = run_recorded(cfg)
    s = rep.stats
    k = min(s.cycles, len(s.lateness_us))
    lat = np.sort(np.asarray(s.lateness_us[:k])) if k else np.zeros(1)
    lat_total = np.asarray(s.latency_us[:k]) if k else np.zeros(1)
    with capsys.disabled():
        print(
            f"\n  CiA 402 real time: {s.cycles} cycles in {rep.wall_s:.2f} s, missed {s.missed}, "
            f"stale {s.stale_cycles}, lateness p50/p99 {np.percentile(lat, 50):.0f}/"
            f"{np.percentile(lat, 99):.0f} us, SYNC->RPDO p99 {np.percentile(lat_total, 99):.0f}"
            f" us, fault {s.fault_reason.name}"
        )
    assert s.cycles >= 3  # started, enabled, ran
    if s.fault:
        assert s.fault_reason in (FaultReason.FEEDBACK_LOST, FaultReason.DRIVE_FAULT)
        if s.fault_reason is FaultReason.DRIVE_FAULT:  # RPDO timeout, or SYNC lost
            assert "0x8250" in s.fault or "0x8100" in s.fault, s.fault
    else:
        assert np.degrees(np.abs(rec["q"][-1] - rec["q_d"][-1])).max() < 2.0


# --------------------------------------------------------------------------- faults in a run


def test_feedback_loss_latches_a_fault_and_zeroes_torque():
    cfg = cia_config(run=DROPPY, safety={"stale_limit": 3})

    def hook(node):
        node.state_hook = lambda c, j, counts: None if c >= 100 and j == 1 else counts

    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.FEEDBACK_LOST
    assert s.fault_cycle == 102 and "joint 2" in s.fault
    assert np.all(rec["tau"][rec["cycle"] >= 102] == 0.0)


def test_drive_fault_emcy_latches_drive_fault_with_the_code_and_stops_the_others():
    cfg = cia_config()
    box = {}

    def hook(node):
        box["node"] = node

        def state(c, j, counts):
            if c == 200 and j == 0:
                node.inject_fault(0, 0x2310)  # overcurrent
            return counts

        node.state_hook = state

    rep, rec = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_FAULT
    assert s.fault_cycle == 200
    assert "0x2310" in s.fault and "node 1" in s.fault and "EMCY" in s.fault
    node = box["node"]
    assert node.drives[0].state is S.FAULT and node.drives[0].error_code == 0x2310
    assert node.drives[1].state is not S.OPERATION_ENABLED  # quick stop, then disabled
    assert node.plant.tau == [0.0, 0.0]
    assert np.all(rec["tau"][rec["cycle"] >= 200] == 0.0)


def test_lost_heartbeat_latches_drive_timeout_counted_in_simulated_time():
    """In lockstep the heartbeat's producer (0x1017) and the host's consumer both run on
    simulated time: the timeout is found at one exact cycle, whatever the machine's speed."""
    cfg = cia_config(
        run={"duration_s": 120.0},
        cia402={"heartbeat_timeout_s": 0.2, "heartbeat_period_ms": 50},
    )
    mute = 100

    def hook(node):
        node.state_hook = lambda c, j, counts: (
            (node.mute_heartbeat(1) if c == mute and j == 1 else None) or counts
        )

    rep, _ = run_recorded(cfg, sim_hook=hook)
    s = rep.stats
    assert s.fault_reason is FaultReason.DRIVE_TIMEOUT
    assert "no heartbeat" in s.fault and "node 2" in s.fault
    # Heartbeats every 50 ms = every 20th SYNC from 0x1017's write at start-up (t = 0); the
    # last one before the mute at SYNC 80; the host's timeout is strictly more than 0.2 s
    # = 80 periods after it.
    period = cfg.run.period_s
    every = round(cfg.cia402.heartbeat_period_ms / 1000 / period)
    last = (mute - 1) // every * every
    assert s.fault_cycle == last + round(cfg.cia402.heartbeat_timeout_s / period) + 1


def test_bad_and_foreign_frames_are_not_obeyed_by_the_host():
    """Wrong-length TPDOs, unknown ids and a TPDO of a node nobody configured: counted,
    ignored -- the run still equals the closed loop exactly."""
    cfg = cia_config()
    box = {}

    def hook(node):
        def state(c, j, counts):
            if j == 0 and c % 50 == 7:
                for arb, data in (
                    (0x181, b"\x01\x02\x03"),
                    (0x123, b"\xff" * 8),
                    (0x185, b"\0" * 6),
                ):
                    node.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
            return counts

        node.state_hook = state

    def grab(loop):
        box["io"] = loop.io

    rep, rec = run_recorded(cfg, sim_hook=hook, on_loop=grab)
    assert not rep.stats.fault and rep.stats.stale_cycles == 0
    c = box["io"].counters
    assert c.bad_frames == 8 and c.foreign_frames >= 16
    ref = cia402_reference(cfg, 400)
    assert np.max(np.abs(rec["q"] - ref.q)) < 1e-12


def test_a_latched_drive_fault_clears_only_by_an_explicit_reset():
    cfg = cia_config(run={"duration_s": 2.0, "exit_on_fault": False})

    def hook(node):
        node.state_hook = lambda c, j, counts: (
            (node.inject_fault(1) if c == 100 and j == 1 else None) or counts
        )

    rep, rec = run_recorded(cfg, sim_hook=hook, on_loop=lambda loop: reset_at(loop, 400))
    at = 401
    cyc, st = rec["cycle"], rec["state"]
    faulted = (cyc >= 100) & (cyc < at)
    assert np.all(st[faulted] == 2) and np.all(rec["tau"][faulted] == 0.0)
    assert st[-1] == 1  # RUNNING again: fault reset by SDO, re-enabled
    assert np.any(rec["tau"][cyc > at + 5] != 0.0)
    assert not rep.stats.fault


def test_dry_run_keeps_the_drives_disabled():
    cfg = cia_config(run={"duration_s": 0.5, "dry_run": True})
    box = {}
    rep, rec = run_recorded(cfg, sim_hook=lambda node: box.update(node=node))
    assert rep.stats.cycles == 200 and not rep.stats.fault
    assert all(d.state is S.SWITCH_ON_DISABLED and d.accepted == 0 for d in box["node"].drives)
    assert np.all(rec["tau"] == 0.0)


# --------------------------------------------------------------------------- by hand


class HandRig:
    """A Cia402IO next to a Cia402SimNode, inline (lockstep) or with the node in a thread."""

    def __init__(
        self,
        mode=TimeMode.LOCKSTEP,
        host=None,
        sim=None,
        rated=(50.0, 5.0),
        **node_kw,
    ):
        cfg = load_run_config(CONFIG)
        inline = mode is TimeMode.LOCKSTEP
        iface = "hil_inproc" if inline else "virtual"
        ch = f"hand-{next(_CHANNELS)}"
        self.sim_bus = can.Bus(interface=iface, channel=ch)
        self.bus = can.Bus(interface=iface, channel=ch)
        self.tap_bus = can.Bus(interface=iface, channel=ch)
        self.frames: list[can.Message] = []
        self.tap = can.Notifier(self.tap_bus, [self.frames.append], timeout=0.01)
        self.plant = load_simulator().make_plant(cfg.robot)
        self.plant.reset([0.0, 0.0])
        sim_cfg = sim or cfg.cia402
        timing = NodeTiming(
            0.0025, mode, silence_timeout_s=0.3, watchdog_s=0.1, heartbeat_period_s=0.05
        )
        self.node = Cia402SimNode(self.sim_bus, sim_cfg, EDS, self.plant, timing, rated, **node_kw)
        self.thread = None
        if inline:
            self.node.attach_inline()
        else:
            self.thread = self.node.start_thread()
        host_cfg = host or dataclasses.replace(
            cfg.cia402, sdo_timeout_s=0.2, heartbeat_timeout_s=0.5, heartbeat_period_ms=50
        )
        self.io = Cia402IO(self.bus, host_cfg, EDS, cfg.safety.tau_max, 0.0025, lockstep=inline)

    def cycle(self, k, tau=(0.0, 0.0), torques=True):
        self.io.begin_cycle(k)
        self.io.collect(k, 0.05)
        if torques:
            self.io.send_torques(tau, k)

    def emcy_codes(self, node, expect=None):
        """EMCY codes the tap saw from ``node`` (waiting up to 1 s for ``expect``)."""
        end = time.monotonic() + 1.0
        while True:
            codes = [
                m.data[0] | m.data[1] << 8
                for m in list(self.frames)
                if m.arbitration_id == 0x80 + node
            ]
            if expect is None or expect in codes or time.monotonic() > end:
                return codes
            time.sleep(0.005)

    def close(self):
        self.node.stop()
        if self.thread is not None:
            self.thread.join(2)
        self.tap.stop()
        for b in (self.bus, self.sim_bus, self.tap_bus):
            b.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(*a, **kw):
        made.append(HandRig(*a, **kw))
        return made[-1]

    yield make
    for r in made:
        r.close()


def test_startup_maps_pdos_and_enables_in_cst(rig):
    r = rig()
    r.io.startup(1.0, enable=True)
    for d in r.node.drives:
        assert d.state is S.OPERATION_ENABLED and d.mode == 10 and d.operational
        rpdo, tpdo = d.rpdos[0], d.tpdos[0]
        assert rpdo.std and tpdo.std and rpdo.deadline_s == pytest.approx(0.1)
        assert not any(p.valid for p in d.rpdos[1:] + d.tpdos[1:])  # the others invalidated
    assert [d.max_permille for d in r.node.drives] == [3000, 3000]  # tau_max / rated
    assert r.io.torque_lsb() == [0.05, 0.005]
    r.cycle(0, (10.0, -99.0))
    assert r.plant.tau == [0.0, 0.0]  # a synchronous RPDO acts at the next SYNC
    r.cycle(1, (10.0, -99.0))
    assert r.plant.tau == pytest.approx([10.0, -15.0])  # joint 2 limited to tau_max by the host
    r.io.disable(0.5)
    assert all(d.state is S.SWITCH_ON_DISABLED for d in r.node.drives)
    assert r.plant.tau == [0.0, 0.0]


def _sdo_writes(frames, index):
    """SDO download requests (CiA 301: client command specifier 1) of ``index``."""
    return [
        m
        for m in frames
        if 0x601 <= m.arbitration_id <= 0x67F
        and m.data[0] & 0xE0 == 0x20
        and m.data[1] | m.data[2] << 8 == index
    ]


def test_the_host_disables_a_strictly_synchronous_drive_without_sdo(rig):
    """The disabling controlword goes out by RPDO1 with a SYNC after it, so that a drive that
    actuates at the next SYNC applies it; SDO only confirms (with a timeout)."""
    r = rig()
    r.io.startup(1.0, enable=True)
    for k in range(10):
        r.cycle(k, (5.0, 1.0))
    time.sleep(0.05)  # the tap's reader thread
    n0 = len(r.frames)
    r.io.disable(0.0)  # in the loop, after a fault reaction: no SDO at all
    assert all(d.state is S.SWITCH_ON_DISABLED for d in r.node.drives)
    assert r.plant.tau == [0.0, 0.0]
    r.io.enable(0.5)
    for k in range(10, 20):
        r.cycle(k, (5.0, 1.0))
    r.io.disable(0.5)  # the loop's shutdown: confirmed by reading the statusword
    assert all(d.state is S.SWITCH_ON_DISABLED for d in r.node.drives)
    time.sleep(0.05)
    enabling = _sdo_writes(r.frames[n0:], 0x6040)
    assert len(enabling) == 6  # 3 per drive, all from enable(): none disabled a drive
    assert all(m.data[4] in (0x06, 0x07, 0x0F) for m in enabling)


def test_a_set_point_after_the_last_sync_is_never_actuated(rig):
    """A host that sends torque after its last SYNC is caught: the drive holds what the
    last SYNC actuated until its RPDO deadline, then faults (EMCY 0x8250 / 0x8100)."""
    r = rig(TimeMode.REALTIME)
    r.io.startup(2.0, enable=True)
    applied: list[list[float]] = []
    apply = r.plant.apply
    r.plant.apply = lambda u: (applied.append(list(u)), apply(u))
    for k in range(20):
        r.cycle(k, (20.0, 2.0))
        time.sleep(0.0025)
    r.io.send_torques((-20.0, -2.0), 20)
    end = time.monotonic() + 2.0
    while time.monotonic() < end and r.node.drives[0].state is not S.FAULT:
        time.sleep(0.01)
    assert all(d.state is S.FAULT for d in r.node.drives)
    assert [20.0, 2.0] in applied and all(u[0] >= 0.0 for u in applied), applied
    assert r.plant.tau == [0.0, 0.0]
    assert {0x8250, 0x8100} & set(r.emcy_codes(1, 0x8250))


def test_startup_refuses_a_drive_in_fault_and_reset_clears_it(rig):
    r = rig()
    r.node.inject_fault(1, 0x7305)  # encoder
    with pytest.raises(StartupError, match=r"joint 2 \(node 2\) is in FAULT.*0x7305.*hil reset"):
        r.io.startup(1.0, enable=True)
    r.io.reset(0.5)
    assert r.node.drives[1].state is S.SWITCH_ON_DISABLED
    assert 0 in r.emcy_codes(2, 0)  # EMCY "error reset"
    r.io.startup(1.0, enable=True)
    assert all(d.state is S.OPERATION_ENABLED for d in r.node.drives)


def test_startup_refuses_a_drive_that_is_not_answering(rig):
    sim = dataclasses.replace(
        load_run_config(CONFIG).cia402, node_ids=(1,), rated_torque_nm=(50.0,)
    )
    r = rig(sim=sim, rated=(50.0,))
    t0 = time.monotonic()
    with pytest.raises(StartupError, match=r"joint 2 \(node 2\) is not answering: no heartbeat"):
        r.io.startup(1.0, enable=True)
    assert time.monotonic() - t0 < 3.0  # 0.5 s for a heartbeat, 0.2 s for an SDO answer


def test_startup_refuses_a_wrong_rated_torque(rig):
    r = rig(rated=(50.0, 6.0))
    with pytest.raises(StartupError, match=r"node 2.*rated torque 0x6076 = 6 N m.*expects 5 N m"):
        r.io.startup(1.0, enable=True)


@pytest.mark.parametrize(
    "mode", [TimeMode.LOCKSTEP, TimeMode.REALTIME], ids=["lockstep", "realtime"]
)
def test_host_death_trips_the_drives_communication_timeout(rig, mode):
    r = rig(mode)
    r.io.startup(2.0, enable=True)
    for k in range(20):
        r.cycle(k, (20.0, 2.0))
        if mode is TimeMode.REALTIME:
            time.sleep(0.0025)
    assert r.plant.tau == pytest.approx([20.0, 2.0])
    if mode is TimeMode.LOCKSTEP:  # SYNC goes on (time passes), set-points stop
        for k in range(20, 80):  # 60 periods = 150 ms > the 100 ms RPDO deadline
            r.cycle(k, torques=False)
    else:  # the host vanishes
        end = time.monotonic() + 2.0
        while time.monotonic() < end and r.node.drives[0].state is S.OPERATION_ENABLED:
            time.sleep(0.01)
    assert all(d.state is S.FAULT for d in r.node.drives)
    assert r.plant.tau == [0.0, 0.0]
    assert all(EMCY_RPDO_TIMEOUT in r.emcy_codes(n, EMCY_RPDO_TIMEOUT) for n in (1, 2))
    if mode is TimeMode.LOCKSTEP:
        assert r.io.drive_fault is not None and r.io.drive_fault.code == EMCY_RPDO_TIMEOUT


def test_bad_and_foreign_frames_are_not_obeyed_by_the_drive(rig):
    cfg = load_run_config(CONFIG).cia402
    r = rig(host=dataclasses.replace(cfg, sdo_timeout_s=0.2, quick_stop_on_fault=False))
    r.io.startup(1.0, enable=True)
    r.cycle(0)
    big = (30000).to_bytes(2, "little", signed=True)
    for arb, data in (
        (0x201, big),  # shorter than RPDO1's mapping: not processed, EMCY 0x8210
        (0x203, big + b"\x0f\x00"),  # a node nobody serves
        (0x281, big + b"\x0f\x00"),  # TPDO2's id of node 1: nobody receives it
        (0x301, big + b"\x0f\x00"),  # RPDO2 of node 1: not valid
        (0x601, b"\x40\x41\x60"),  # short SDO request
        (0x000, b"\x01"),  # short NMT command
        (0x080, b"\x07"),  # a SYNC with a counter byte while 0x1019 = 0: EMCY 0x8240
    ):
        r.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
    r.io.begin_cycle(1)
    assert r.plant.tau == [0.0, 0.0]
    assert r.node.counters.bad_frames == 4 and r.node.counters.foreign_frames >= 3
    assert 0x8210 in r.emcy_codes(1, 0x8210) and 0x8240 in r.emcy_codes(2, 0x8240)
    assert all(d.state is S.OPERATION_ENABLED for d in r.node.drives)  # reported, not faults
    r.io.send_torques((1.0, 0.5), 1)  # a good one is still taken
    r.io.begin_cycle(2)
    assert r.plant.tau == pytest.approx([1.0, 0.5])


def test_a_fault_sends_one_rpdo1_per_period():
    """Quick stop of the others and the final disable ride on the period's one RPDO1 (two in
    one period would leave a drive to pick one: CiA 301 actuates the last)."""
    cfg = cia_config()
    tap = can.Bus(interface="hil_inproc", channel=cfg.bus.channel)

    def hook(node):
        node.state_hook = lambda c, j, counts: (
            (node.inject_fault(0, 0x2310) if c == 200 and j == 0 else None) or counts
        )

    try:
        rep, _ = run_recorded(cfg, sim_hook=hook)
        frames = []
        while (m := tap.recv(0)) is not None:
            frames.append(m)
    finally:
        tap.shutdown()
    assert rep.stats.fault_reason is FaultReason.DRIVE_FAULT and rep.stats.fault_cycle == 200
    periods: list[list[can.Message]] = [[]]
    for m in frames:
        if m.arbitration_id == 0x080:
            periods.append([])
        elif m.arbitration_id in (0x201, 0x202):
            periods[-1].append(m)
    counts = [max(sum(m.arbitration_id == a for m in p) for a in (0x201, 0x202)) for p in periods]
    assert max(counts) == 1, [k for k, c in enumerate(counts) if c > 1]
    # Node 2's quick stop went out in the period the fault was seen in (after SYNC 200).
    cws = [int.from_bytes(m.data[2:4], "little") for m in periods[201] if m.arbitration_id == 0x202]
    assert cws == [CW_QUICK_STOP]


def test_a_rebooted_drive_is_a_fault_and_reset_sets_it_up_again(rig):
    r = rig()
    r.io.startup(1.0, enable=True)
    for k in range(10):
        r.cycle(k, (5.0, 1.0))
    r.tap_bus.send(can.Message(arbitration_id=0, data=b"\x81\x02", is_extended_id=False))
    r.cycle(10)  # the boot-up message comes in with this cycle
    r.cycle(11)
    f = r.io.drive_fault
    assert f is not None and f.node == 2 and "rebooted" in f.text
    assert r.node.drives[1].state is S.SWITCH_ON_DISABLED and not r.node.drives[1].operational
    assert r.plant.tau[1] == 0.0
    r.io.reset(0.5)
    r.io.enable(0.5)
    assert r.io.drive_fault is None and r.io.nmt_state == [5, 5]
    for k in range(12, 20):
        r.cycle(k, (5.0, 1.0))
    assert r.io.fresh == [True, True] and r.plant.tau == pytest.approx([5.0, 1.0])


def test_a_clean_run_reports_no_other_node_on_the_bus():
    """The TPDO1s answering the SYNC that actuates DISABLE are that SYNC's: every clean
    run once ended with SPOOFED_FEEDBACK warnings, four conflicting frames counted and
    the I/O's bus fault latched."""
    from can_helpers import rig_config, run_recorded

    box: dict[str, Any] = {}
    cfg = rig_config("config/sim_cia402.toml", run={"duration_s": 0.5})
    rep, _ = run_recorded(cfg, on_loop=lambda loop: box.update(loop=loop))
    io = box["loop"].io
    assert not rep.faulted and rep.io_counters.conflicting_frames == 0
    assert io.bus_fault is None
    assert not [e for e in io.events if e[1] == "spoofed_feedback"]
