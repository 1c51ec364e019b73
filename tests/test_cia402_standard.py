"""The simulated CiA 402 drive refuses and reports what CiA 301 / CiA 402 say a drive must.

Each test drives :class:`Cia402SimNode` from an independent CANopen master built on
the ``canopen`` library alone (SDO client, NMT) and raw frames, lockstep and inline on
``hil_inproc``: simulated time advances one period per SYNC, so every deadline is an
exact number of SYNCs. The object or service of CiA 301 v4.2 each rule comes from is
named; the numbers in the test names are those of issue 20's list of departures.
"""

from __future__ import annotations

import itertools
import struct

import can
import canopen
import pytest
from can_helpers import ROOT

from firmware_sim.bus_node import NodeTiming, TimeMode
from firmware_sim.cia402_node import Cia402SimNode
from hil.plugins import load_simulator
from hil.protocols.cia402 import Cia402Config, Cia402State
from hil.runconfig import load_run_config

EDS = ROOT / "config/cia402_drive.eds"
CONFIG = ROOT / "config/sim_cia402.toml"
PERIOD = 0.0025
_CHANNELS = itertools.count()
S = Cia402State
HOST = 0x7F  # the master's own node id, for its heartbeat


class Rig:
    """Two simulated drives (nodes 1, 2) and a canopen master, one ``hil_inproc`` channel."""

    def __init__(self, **node_kw):
        ch = f"std-{next(_CHANNELS)}"
        self.sim_bus = can.Bus(interface="hil_inproc", channel=ch)
        self.plant = load_simulator().make_plant(load_run_config(CONFIG).robot)
        self.plant.reset([0.0, 0.0])
        timing = NodeTiming(PERIOD, TimeMode.LOCKSTEP, 60.0, watchdog_s=0.1, heartbeat_period_s=0.1)
        self.node = Cia402SimNode(
            self.sim_bus, Cia402Config(), EDS, self.plant, timing, (50.0, 5.0), **node_kw
        )
        self.node.attach_inline()
        self.tap = can.Bus(interface="hil_inproc", channel=ch)  # the drives answer inline:
        self.frames: list[can.Message] = []  # what they sent is queued here when a call returns
        self.net = canopen.Network()
        self.net.NOTIFIER_CYCLE = 0.01  # its reader thread stops within that at the end
        self.net.connect(interface="hil_inproc", channel=ch)
        self.remote = [self.net.add_node(n, str(EDS)) for n in (1, 2)]
        for r in self.remote:
            r.sdo.RESPONSE_TIMEOUT = 0.3

    # ---------------------------------------------------------------- master
    def write(self, node, index, sub, value):
        var = self.remote[node - 1].sdo[index]
        (var if sub is None else var[sub]).raw = value

    def read(self, node, index, sub=None):
        var = self.remote[node - 1].sdo[index]
        return (var if sub is None else var[sub]).raw

    def abort_code(self, node, index, sub, value):
        with pytest.raises(canopen.SdoAbortedError) as exc:
            self.write(node, index, sub, value)
        return exc.value.code

    def send(self, arb, data=b""):
        self.net.send_message(arb, bytes(data))

    def nmt(self, command, node=0):
        self.send(0, bytes([command, node]))

    def sync(self, n=1):
        for _ in range(n):
            self.send(0x080)

    def enable(self, node=1):
        """Operation Enabled in CST, by SDO (the state machine's transitions 2, 3, 4)."""
        self.write(node, 0x6060, None, 10)
        for cw in (0x06, 0x07, 0x0F):
            self.write(node, 0x6040, None, cw)
        assert self.node.drives[node - 1].state is S.OPERATION_ENABLED

    def rpdo1(self, node, target, cw=0x0F, extra=b""):
        self.send(0x200 + node, struct.pack("<hH", target, cw) + extra)

    def seen(self, arb):
        while (m := self.tap.recv(0)) is not None:
            self.frames.append(m)
        return [bytes(m.data) for m in self.frames if m.arbitration_id == arb]

    def emcy(self, node):
        """The EMCY codes node sent so far (CiA 301 EMCY: code, error register, 5 bytes)."""
        return [struct.unpack_from("<H", d)[0] for d in self.seen(0x080 + node)]

    def close(self):
        self.net.disconnect()
        self.node.stop()
        self.sim_bus.shutdown()
        self.tap.shutdown()


@pytest.fixture
def rig():
    made = []

    def make(**kw):
        made.append(Rig(**kw))
        return made[-1]

    yield make
    for r in made:
        r.close()


# --------------------------------------------------------------------------- SDO (1-4)


def test_1_sdo_writes_beyond_the_eds_limits_are_aborted(rig):
    """CiA 301 SDO abort codes: 0x06090031 value too high, 0x06090032 too low (the EDS's
    LowLimit/HighLimit: 0x6007 in 0..3, 0x605A in 0..8); the old value stays."""
    r = rig()
    assert r.abort_code(1, 0x6007, None, 5) == 0x06090031
    assert r.abort_code(1, 0x605A, None, 9) == 0x06090031
    assert r.abort_code(1, 0x605A, None, -1) == 0x06090032
    assert r.read(1, 0x6007) == 1 and r.read(1, 0x605A) == 2
    r.write(1, 0x6007, None, 3)  # inside the limits: taken
    assert r.read(1, 0x6007) == 3 and r.node.drives[0].abort_option == 3


def test_2_a_valid_pdo_cob_id_cannot_be_changed(rig):
    """CiA 301 object 1800h (TPDO communication parameter): bits 0-28 of a COB-ID change only
    while the PDO is not valid (bit 31 set); a valid CAN-ID must not be a restricted one."""
    r = rig()
    assert r.abort_code(1, 0x1800, 1, 0x190) == 0x06090030
    assert r.read(1, 0x1800, 1) == 0x181
    r.write(1, 0x1800, 1, 0x80000181)  # make it invalid first,
    assert r.abort_code(1, 0x1800, 1, 0x701) == 0x06090030  # restricted: heartbeat ids
    r.write(1, 0x1800, 1, 0x190)  # then the new CAN-ID, valid
    r.nmt(0x01, 1)
    r.sync()
    assert len(r.seen(0x190)) == 1 and not r.seen(0x181)


def test_3_reserved_transmission_types_are_refused(rig):
    """CiA 301 objects 14xxh/18xxh sub-index 2: 0xF1-0xFD are reserved for an RPDO, 0xF1-0xFB for a
    TPDO (0xFC/0xFD RTR-only, not offered by this drive); event-driven 0xFE/0xFF are valid."""
    r = rig()
    for t in (0xF1, 0xF5, 0xFD):
        assert r.abort_code(1, 0x1400, 2, t) == 0x06090030, hex(t)
    for t in (0xF1, 0xF5, 0xFB, 0xFC):
        assert r.abort_code(1, 0x1800, 2, t) == 0x06090030, hex(t)
    assert r.read(1, 0x1400, 2) == 1
    r.write(1, 0x1400, 2, 0xFF)
    r.write(1, 0x1400, 2, 0xF0)
    assert r.read(1, 0x1400, 2) == 0xF0


def test_4_a_mapping_entry_is_written_only_with_sub_index_0_at_zero(rig):
    """CiA 301 object 1A00h, the mapping procedure: (1) invalidate the PDO, (2) set
    sub-index 0 to 0, (3) write the entries, (4) set sub-index 0, (5) validate the PDO."""
    r = rig()
    r.write(1, 0x1800, 1, 0x80000181)  # step 1: TPDO1 not valid
    assert r.abort_code(1, 0x1A00, 1, 0x60770010) == 0x08000022  # sub-index 0 is still 2
    assert r.read(1, 0x1A00, 1) == 0x60640020
    r.write(1, 0x1A00, 0, 0)  # step 2
    r.write(1, 0x1A00, 1, 0x60770010)  # step 3
    assert r.abort_code(1, 0x1A00, 2, 0x60FF0010) == 0x06020000  # no such object
    r.write(1, 0x1A00, 2, 0)
    assert r.abort_code(1, 0x1A00, 0, 2) == 0x06020000  # step 4: entry 2 maps nothing
    r.write(1, 0x1A00, 0, 1)
    r.write(1, 0x1800, 1, 0x181)  # step 5
    r.nmt(0x01, 1)
    r.sync()
    assert r.seen(0x181) == [b"\x00\x00"]  # torque actual value 0x6077, int16


# --------------------------------------------------------------------------- PDOs (5-8)


def test_5_tpdo2_is_transmitted_as_mapped(rig):
    """The EDS declares two TPDOs (NrOfTXPDO=2): the second is served like the first."""
    r = rig()
    r.write(2, 0x1A01, 0, 0)
    r.write(2, 0x1A01, 1, 0x60410010)  # statusword
    r.write(2, 0x1A01, 2, 0x60610008)  # modes of operation display
    r.write(2, 0x1A01, 0, 2)
    r.write(2, 0x1801, 2, 2)  # every second SYNC
    r.write(2, 0x1801, 1, 0x282)
    r.write(2, 0x6060, None, 10)
    r.nmt(0x01, 2)
    r.sync(4)
    sw = 0x0240  # CiA 402: Switch On Disabled (bit 6) with remote (bit 9)
    assert r.seen(0x282) == [struct.pack("<Hb", sw, 10)] * 2
    assert len(r.seen(0x182)) == 4  # TPDO1 on every SYNC beside it


def test_5_rpdo2_is_processed_as_mapped(rig):
    """And the second RPDO: max torque 0x6072 into the object dictionary at the SYNC."""
    r = rig()
    r.write(1, 0x1601, 1, 0x60720010)
    r.write(1, 0x1601, 0, 1)
    r.write(1, 0x1401, 2, 1)  # synchronous (the EDS's default, 0xFF, acts on receipt)
    r.write(1, 0x1401, 1, 0x301)
    r.nmt(0x01, 1)
    r.send(0x301, struct.pack("<H", 400))
    assert r.read(1, 0x6072) == 1000  # held until the SYNC
    r.sync()
    assert r.read(1, 0x6072) == 400 and r.node.drives[0].max_permille == 400
    assert r.abort_code(1, 0x1601, 0, 0) == 0x06040043  # valid: its mapping is fixed


def test_6_rpdo_length_longer_is_processed_shorter_is_reported(rig):
    """CiA 301 PDO: a PDO longer than its mapping is processed from its
    first bytes (EMCY 0x8220 PDO length exceeded); a shorter one is not processed and
    reported with EMCY 0x8210 (PDO not processed due to length error)."""
    r = rig()
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    r.rpdo1(1, 200, extra=b"\0\0\0\0")  # 8 bytes, 4 mapped: 200 per mille of 50 N m
    r.sync()
    assert r.plant.tau[0] == pytest.approx(10.0)
    assert 0x8220 in r.emcy(1)
    r.send(0x201, struct.pack("<h", 300))  # 2 bytes
    r.sync()
    assert r.plant.tau[0] == pytest.approx(10.0)
    assert 0x8210 in r.emcy(1)
    assert r.node.drives[0].state is S.OPERATION_ENABLED  # an EMCY, not a fault


def test_7_of_two_rpdos_in_one_period_the_last_acts(rig):
    """CiA 301 PDO: a synchronous RPDO's data are actuated at the next SYNC: the latest
    received overwrites an earlier one of the same period."""
    r = rig()
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    r.rpdo1(1, 100)
    r.rpdo1(1, -300)
    r.sync()
    assert r.plant.tau[0] == pytest.approx(-15.0)


def test_8_a_synchronous_rpdo_acts_at_the_next_sync(rig):
    """CiA 301 PDO, object 1400h: transmission type 0-240, the data received are actuated
    with the next SYNC; type 0xFE/0xFF (event-driven) at once."""
    r = rig()
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    r.rpdo1(1, 100)
    assert r.plant.tau[0] == 0.0  # held until the SYNC
    r.sync()
    assert r.plant.tau[0] == pytest.approx(5.0)
    r.rpdo1(1, 0, cw=0x00)  # disable voltage, no SYNC after it: not yet acted on
    assert r.node.drives[0].state is S.OPERATION_ENABLED and r.plant.tau[0] == pytest.approx(5.0)
    r.sync()
    assert r.node.drives[0].state is S.SWITCH_ON_DISABLED and r.plant.tau[0] == 0.0
    r.write(1, 0x1400, 1, 0x80000201)
    r.write(1, 0x1400, 2, 0xFF)  # event-driven
    r.write(1, 0x1400, 1, 0x201)
    r.enable(1)
    r.rpdo1(1, -100)
    assert r.plant.tau[0] == pytest.approx(-5.0)


def test_8_on_receipt_actuation_is_an_explicit_option(rig):
    r = rig(rpdo_actuation="on_receipt")
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    r.rpdo1(1, 100)
    assert r.plant.tau[0] == pytest.approx(5.0)


# --------------------------------------------------------------------------- SYNC, EMCY (9-10)


def test_9_a_sync_with_a_counter_byte_while_0x1019_is_0_is_refused(rig):
    """CiA 301 SYNC, object 1019h: with the overflow value 0 a SYNC has no data; one of
    another length is not processed (no TPDO answers it) and reported with EMCY 0x8240.
    0x1019 changes only while 0x1006 is 0 (abort 0x08000022); 1 and 241-255 are reserved."""
    r = rig()
    r.nmt(0x01)
    r.send(0x080, b"\x01")
    assert not r.seen(0x181) and 0x8240 in r.emcy(1) and 0x8240 in r.emcy(2)
    r.nmt(0x80)
    r.write(1, 0x1006, None, 2500)
    assert r.abort_code(1, 0x1019, None, 4) == 0x08000022
    r.write(1, 0x1006, None, 0)
    assert r.abort_code(1, 0x1019, None, 1) == 0x06090030
    r.write(1, 0x1019, None, 4)  # from now on node 1 expects a counter byte
    r.nmt(0x01)
    r.send(0x080, b"\x01")
    assert len(r.seen(0x181)) == 1 and not r.seen(0x182)


def test_10_rpdo_deadline_expiry_is_emcy_0x8250(rig):
    """CiA 301 object 1400h:05 (RPDO event timer, deadline monitoring from the first RPDO received):
    EMCY 0x8250 RPDO timeout; CiA 402 0x6007 = 1 then faults the drive."""
    r = rig()
    r.write(1, 0x1400, 5, 25)  # 25 ms = 10 periods
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    for _ in range(5):
        r.rpdo1(1, 100)
        r.sync()
    r.sync(8)  # 9 periods = 22.5 ms since the last RPDO
    assert r.node.drives[0].state is S.OPERATION_ENABLED
    r.sync(2)  # 27.5 ms
    assert r.emcy(1) == [0x8250] and r.node.drives[0].state is S.FAULT
    assert r.read(1, 0x603F) == 0x8250 and r.plant.tau[0] == 0.0


# --------------------------------------------------------------------------- NMT (11-12)


def test_11_nmt_stopped_allows_only_nmt_and_error_control(rig):
    """CiA 301 NMT states: in Stopped no SDO, PDO or EMCY, only NMT and heartbeat;
    CiA 402 0x6007: entering Stopped aborts the connection (here 1: fault)."""
    r = rig()
    r.nmt(0x01)
    r.sync()
    r.enable(1)
    r.nmt(0x02, 1)  # stop node 1
    assert r.node.drives[0].state is S.FAULT
    assert r.emcy(1) == []
    with pytest.raises(canopen.SdoCommunicationError):
        r.read(1, 0x6041)
    assert r.seen(0x701)[-1] == b"\x04"  # its heartbeat says Stopped
    r.nmt(0x80, 1)
    assert r.read(1, 0x6041) & 0x4F == 0x08  # pre-operational: SDO again, still in FAULT


def test_12_the_drive_consumes_the_masters_heartbeat(rig):
    """CiA 301 heartbeat consumer, object 1016h: monitoring starts with the first heartbeat
    of the node named; a missing one is EMCY 0x8130 and, while Operation Enabled, the 0x6007
    reaction. A node id in two entries with non-zero times is refused (0x06040043)."""
    r = rig()
    r.write(1, 0x1016, 1, HOST << 16 | 20)  # 20 ms = 8 periods
    assert r.abort_code(1, 0x1016, 2, HOST << 16 | 30) == 0x06040043
    r.nmt(0x01)
    r.sync(20)  # no heartbeat of the master yet: not monitored
    r.enable(1)
    for _ in range(10):
        r.send(0x700 + HOST, b"\x05")
        r.sync(4)
        r.rpdo1(1, 0)
    assert r.emcy(1) == [] and r.node.drives[0].state is S.OPERATION_ENABLED
    r.sync(7)  # 4 + 7 = 11 periods = 27.5 ms > 20 ms since the last heartbeat
    assert r.emcy(1) == [0x8130] and r.node.drives[0].state is S.FAULT


def test_12_in_lockstep_the_drives_heartbeat_runs_on_simulated_time(rig):
    """0x1017 = 100 ms is 40 SYNCs at 400 Hz however fast the SYNCs come."""
    r = rig()
    r.nmt(0x01)
    before = len(r.seen(0x701))
    r.sync(401)  # 400 periods = 1.0 s of simulated time after the first SYNC
    assert len(r.seen(0x701)) - before == 10
