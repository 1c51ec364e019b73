"""The CiA 402 profile on real SocketCAN, as two processes: ``hil sim`` (the simulated
CiA 402 drives and the arm) and ``hil run`` (the host), lockstep, on vcan0.

The bus is recorded by candump and decoded against the object dictionary: the PDO
mapping is read back from the host's own SDO downloads to 0x1600/0x1A00 on the wire, the
data types from the EDS.
"""

from __future__ import annotations

import itertools
import math
import struct
from typing import Any

import pytest
from rig import (
    CONFIG,
    LOCKSTEP,
    VCAN_BUS,
    assert_ran_every_cycle,
    bus_order,
    merged,
    record_lockstep_run,
    summary,
    write_config,
)

pytestmark = pytest.mark.vcan

BASE_CONFIG = CONFIG / "sim_cia402.toml"
EDS = CONFIG / "cia402_drive.eds"
PAPER_S = 2.0  # simulated seconds: settled within 1 degree from 1.475 s (README)
NODES = (1, 2)
SYNC, EMCY, TPDO1, RPDO1, SDO_RX, HEARTBEAT = 0x080, 0x080, 0x180, 0x200, 0x600, 0x700


def write_cia402_config(path, duration_s: float):
    """``config/sim_cia402.toml`` on vcan0, lockstep, with a slow emulated guest's timeouts."""
    sections: dict[str, dict[str, Any]] = {
        "run": {"duration_s": duration_s},
        "cia402": {"sdo_timeout_s": 5.0, "state_timeout_s": 10.0},
    }
    return write_config(path, BASE_CONFIG, **merged(LOCKSTEP, VCAN_BUS, sections))


def reference(cfg):
    """The CAN-free closed loop with CiA 402's quantizers (0x6064 counts, 0x6071 per mille
    of each rated torque) and the torque of each sample acting from the next SYNC."""
    from hil.controllers import make_controller
    from hil.experiment import closed_loop, quantizer
    from hil.model import make_model
    from hil.plugins import load_simulator

    c = cfg.cia402
    lsb = [quantizer(r / 1000.0, toward_zero=True) for r in c.rated_torque_nm]
    joint = itertools.cycle(range(len(lsb)))
    ctrl = make_controller(make_model(cfg.robot), cfg.gains, cfg.run.period_s, cfg.q_d)
    return closed_loop(
        ctrl,
        load_simulator().make_plant(cfg.robot),
        [math.radians(v) for v in cfg.sim.q0_deg],
        round(cfg.run.duration_s / cfg.run.period_s),
        cfg.robot.torque_bounds,
        position_quantizer=quantizer(2 * math.pi / c.counts_per_rev),
        torque_quantizer=lambda v: lsb[next(joint)](v),
        actuation_delay=1,
    )


@pytest.fixture(scope="module")
def cia402_run(tmp_path_factory, module_candump):
    """The paper's experiment, hil sim --lockstep + hil run --lockstep, recorded by candump."""
    tmp = tmp_path_factory.mktemp("cia402")
    cfg_path = write_cia402_config(tmp / "rig.toml", PAPER_S)
    return record_lockstep_run(tmp, cfg_path, module_candump, "CiA 402")


def test_cia402_two_processes_reproduce_the_delayed_closed_loop(cia402_run):
    import numpy as np

    from hil.telemetry.mcap_io import to_trajectory
    from hil.trajectory import summarize

    cfg, log, run = cia402_run["cfg"], cia402_run["log"], cia402_run["run"]
    steps = assert_ran_every_cycle(cia402_run, PAPER_S)
    tr, ref = to_trajectory(log), reference(cfg)
    assert list(tr.meta["cycles"]) == list(range(steps))
    assert np.max(np.abs(tr.q - ref.q)) < 1e-12
    assert np.max(np.abs(tr.u - ref.u)) < 1e-9
    s = summarize(tr)
    assert s["settle_time_s"] is not None and 0.5 <= s["settle_time_s"] <= 2.0, s
    assert np.all(np.abs(tr.u) <= np.array([30 + 50 + 53, 3 + 6 + 3]))  # paper eq. 5
    sim = cia402_run["sim"]
    assert [d["state"] for d in sim["drives"]] == ["SWITCH_ON_DISABLED"] * 2, sim
    assert [d["torque"] for d in sim["drives"]] == [0.0, 0.0] and sim["tau"] == [0.0, 0.0]
    assert sim["counters"]["bad_frames"] == 0 and sim["counters"]["rejected_setpoints"] == 0
    assert summary(run)["foreign"] == 0 and summary(run)["bad"] == 0


def _mapping(frames, node: int, index: int) -> list[tuple[int, int, int]]:
    """The mapping ``index`` (0x1600/0x1A00) as the host's SDO downloads left it: the
    entries written while sub-index 0 was 0, up to the count it then wrote."""
    entries: dict[int, int] = {}
    count = 0
    for arb, data in frames:
        if arb != SDO_RX + node or data[0] & 0xE0 != 0x20 or not data[0] & 0x02:
            continue  # expedited downloads only
        idx, sub = struct.unpack_from("<HB", data, 1)
        if idx != index:
            continue
        size = 4 - (data[0] >> 2 & 0x3) if data[0] & 0x01 else 4
        value = int.from_bytes(data[4 : 4 + size], "little")
        if sub == 0:
            count = value
        else:
            entries[sub] = value
    return [(v >> 16, v >> 8 & 0xFF, v & 0xFF) for v in (entries[k] for k in range(1, count + 1))]


def _codec(od, mapping) -> struct.Struct:
    from canopen.objectdictionary import SIGNED_TYPES

    codes = {8: "b", 16: "h", 32: "i", 64: "q"}
    fmt = "<"
    for index, sub, bits in mapping:
        var = od.get_variable(index, sub)
        assert var is not None and len(var) == bits, (hex(index), sub, bits)
        fmt += codes[bits] if var.data_type in SIGNED_TYPES else codes[bits].upper()
    return struct.Struct(fmt)


def test_candump_decoded_against_the_eds_is_what_the_log_says(cia402_run):
    import canopen

    cfg, log = cia402_run["cfg"], cia402_run["log"]
    stamped, moved = bus_order(cia402_run["frames"])
    frames = [(arb, data) for _, arb, data in stamped]
    steps = round(PAPER_S / cfg.run.period_s)
    od = canopen.import_od(str(EDS), 1)
    rated = dict(zip(NODES, cfg.cia402.rated_torque_nm))
    rad = 2 * math.pi / cfg.cia402.counts_per_rev
    logged_q = {m["cycle"]: m["q"] for m in log.messages("/joint_state")}
    logged_tau = {m["cycle"]: m["tau"] for m in log.messages("/control")}
    assert not [f for f in frames if f[0] in (EMCY + 1, EMCY + 2)], "an EMCY on the bus"
    sync_t = [t for t, arb, _ in stamped if arb == SYNC]
    assert all(data == b"" for arb, data in frames if arb == SYNC), "SYNC data, 0x1019 = 0"
    # The loop's SYNCs, the shutdown's zero-torque cycle's, one that ends it, one after
    # the disabling RPDO1s.
    assert len(sync_t) == steps + 3

    late = []
    for j, node in enumerate(NODES):
        tmap, rmap = _mapping(frames, node, 0x1A00), _mapping(frames, node, 0x1600)
        assert tmap == [(0x6064, 0, 32), (0x6041, 0, 16)]  # position, statusword
        assert rmap == [(0x6071, 0, 16), (0x6040, 0, 16)]  # target torque, controlword
        tcodec, rcodec = _codec(od, tmap), _codec(od, rmap)
        # The host's own frames in the order it sent them: SYNC k opens period k.
        period = -1
        torques: dict[int, float] = {}
        cws: dict[int, int] = {}
        for arb, data in frames:
            if arb == SYNC:
                period += 1
            elif arb == RPDO1 + node:
                target, cw = rcodec.unpack(data)
                assert period not in torques, f"two RPDO1s of node {node} in period {period}"
                torques[period], cws[period] = target * rated[node] / 1000.0, cw
        # The drive's: TPDO1 is synchronous (type 1), so its m-th answers SYNC m, sent after
        # it. The host waits for the loop's TPDOs before the next SYNC (lockstep), not for
        # the two after the loop (the SDO read of 0x6041 confirms those): these two may
        # legitimately be stamped after a later SYNC.
        tpdos = [(t, *tcodec.unpack(data)) for t, arb, data in stamped if arb == TPDO1 + node]
        assert len(tpdos) == len(sync_t), f"node {node}: {len(tpdos)} TPDO1s"
        for m, (t, _, sw) in enumerate(tpdos):
            assert t >= sync_t[m], f"node {node}: TPDO1 {m} before its SYNC"
            if m < steps:
                assert t <= sync_t[m + 1], f"node {node}: TPDO1 {m} after SYNC {m + 1}"
            if m <= steps + 1:  # Operation Enabled in CST (bit 12: follows the command)
                assert sw & 0x6F == 0x27 and sw & 0x1000, f"{sw:#06x} at SYNC {m}"
        late += [m for m, (t, _, _) in enumerate(tpdos[:-1]) if t > sync_t[m + 1]]
        # The SYNC after the disabling RPDO1: it acted by PDO, Switch On Disabled.
        assert tpdos[-1][2] & 0x4F == 0x40, f"{tpdos[-1][2]:#06x} after the last cycle"
        assert sorted(torques) == list(range(steps + 2)) and cws[steps + 1] == 0x0000
        assert torques[steps] == 0.0 and cws[steps] == 0x000F  # zero torque, then disable
        assert all(cws[k] == 0x000F for k in range(steps))  # enable operation
        assert [tpdos[k][1] * rad for k in range(steps)] == [logged_q[k][j] for k in range(steps)]
        lsb = rated[node] / 1000.0
        # toward zero: the wire carries at most the logged torque, less by under one unit
        worst = max(abs(logged_tau[k][j]) - abs(torques[k]) for k in range(steps))
        least = min(abs(logged_tau[k][j]) - abs(torques[k]) for k in range(steps))
        assert least >= -1e-9 and worst < lsb + 1e-9, f"node {node}: {least}, {worst} N m"
        assert any(abs(torques[k]) > 1.0 for k in range(steps))  # real torques, not zeros
        beats = [data for arb, data in frames if arb == HEARTBEAT + node]
        assert b"\x05" in beats and beats[-1] == b"\x7f"  # pre-operational at the end
    print(
        f"\n  candump: {len(stamped)} frames, {moved} out of send order in the log; "
        f"TPDO1s after the next SYNC: {sorted(set(late))} (of SYNCs {steps}..{steps + 2})"
    )
