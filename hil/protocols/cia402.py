"""CANopen CiA 301 / CiA 402 as the CiA 402 profile uses it: identifiers, objects, states.

Sources: CiA 301 v4.2 (communication objects, predefined connection set, EMCY codes),
CiA 402-2 (power state machine, controlword and statusword bits, cyclic synchronous
torque mode). Shared by the host profile (:mod:`hil.drives.cia402`) and the simulated
drive (:mod:`firmware_sim.cia402_node`). The profile's ``[cia402]`` table is here too:
both sides read the same node ids, scaling and EDS.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen.emcy import EmcyError
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.objectdictionary import datatypes as dt

from ..config import Vec, require
from ..errors import ConfigError
from .state import DriveState

SYNC_ID = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
EMCY_BASE = 0x080
SDO_TX_BASE = 0x580  # drive -> host
SDO_RX_BASE = 0x600  # host -> drive
HEARTBEAT_BASE = 0x700
PDO_NOT_VALID = 1 << 31  # COB-ID bit 31: the PDO does not exist (CiA 301 v4.2, objects 14xxh/18xxh)
PDO_NO_RTR = 1 << 30  # TPDO COB-ID bit 30: no RTR allowed
PDO_FRAME_29BIT = 1 << 29  # COB-ID bit 29: extended CAN-ID


def restricted_can_id(can_id: int) -> bool:
    """CiA 301 v4.2, restricted CAN-IDs: no PDO, SYNC, EMCY or SDO may use them."""
    return (
        can_id <= 0x07F
        or 0x101 <= can_id <= 0x180
        or 0x581 <= can_id <= 0x5FF
        or 0x601 <= can_id <= 0x67F
        or 0x6E0 <= can_id <= 0x6FF
        or can_id >= 0x701
    )


#: PDO transmission types (CiA 301 v4.2, objects 14xxh/18xxh sub-index 2): 0 acyclic synchronous,
#: 1-240 every n-th SYNC; 0xF1-0xFB reserved (RPDOs: 0xF1-0xFD); 0xFC/0xFD RTR-only (TPDOs);
#: 0xFE/0xFF event-driven.
TRANS_SYNC_MAX = 0xF0
TRANS_RTR_SYNC = 0xFC
TRANS_EVENT_MIN = 0xFE

NMT_START = 0x01
NMT_PRE_OPERATIONAL = 0x80
NMT_BOOTUP = 0
NMT_STOPPED = 4
NMT_OPERATIONAL = 5

OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_SYNC_COB_ID = 0x1005
OD_CYCLE_PERIOD = 0x1006
OD_CONSUMER_HEARTBEAT = 0x1016
OD_HEARTBEAT_TIME = 0x1017
OD_SYNC_OVERFLOW = 0x1019
OD_ABORT_CONNECTION = 0x6007
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODE = 0x6060
OD_MODE_DISPLAY = 0x6061
OD_POSITION = 0x6064
OD_TARGET_TORQUE = 0x6071
OD_MAX_TORQUE = 0x6072
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_SUPPORTED_MODES = 0x6502
REQUIRED_OBJECTS = (
    OD_CONTROLWORD,
    OD_STATUSWORD,
    OD_MODE,
    OD_POSITION,
    OD_TARGET_TORQUE,
    OD_MAX_TORQUE,
    OD_RATED_TORQUE,
    0x1400,
    0x1600,
    0x1800,
    0x1A00,
)

#: The data type of each single-value object the profile reads or writes (CiA 301 v4.2
#: section 7.4.8, CiA 402-2 section 6), as canopen's ``objectdictionary.datatypes`` numbers
#: them: an EDS that gives another one (a string for 0x6071) would be encoded wrongly.
OBJECT_TYPES = {
    OD_DEVICE_TYPE: dt.UNSIGNED32, OD_ERROR_REGISTER: dt.UNSIGNED8,
    OD_SYNC_COB_ID: dt.UNSIGNED32, OD_CYCLE_PERIOD: dt.UNSIGNED32,
    OD_HEARTBEAT_TIME: dt.UNSIGNED16, OD_SYNC_OVERFLOW: dt.UNSIGNED8,
    OD_ABORT_CONNECTION: dt.INTEGER16, OD_ERROR_CODE: dt.UNSIGNED16,
    OD_CONTROLWORD: dt.UNSIGNED16, OD_STATUSWORD: dt.UNSIGNED16,
    OD_QUICK_STOP_OPTION: dt.INTEGER16, OD_MODE: dt.INTEGER8, OD_MODE_DISPLAY: dt.INTEGER8,
    OD_POSITION: dt.INTEGER32, OD_TARGET_TORQUE: dt.INTEGER16, OD_MAX_TORQUE: dt.UNSIGNED16,
    OD_RATED_TORQUE: dt.UNSIGNED32, OD_TORQUE_ACTUAL: dt.INTEGER16,
    OD_SUPPORTED_MODES: dt.UNSIGNED32,
}  # fmt: skip


def load_eds(path: Path, node_id: int) -> ObjectDictionary:
    """The EDS's object dictionary for ``node_id``, refused (:class:`ConfigError`, one line
    naming the file) when it is missing, does not parse, lacks an object cyclic synchronous
    torque needs, or types one of them otherwise than CiA 301/402 do."""
    if not path.is_file():
        raise ConfigError(f"{path}: EDS file not found (cia402.eds, relative to the config)")
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as exc:  # configparser's, canopen's and value errors of a broken file
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]  # one line
        raise ConfigError(f"{path}: cannot load the EDS: {first}") from None
    missing = [f"{i:#06x}" for i in REQUIRED_OBJECTS if i not in od]
    if missing:
        raise ConfigError(f"{path}: the EDS lacks {', '.join(missing)} (needed for CST)")
    names = {v: k for k, v in vars(dt).items() if k.isupper() and isinstance(v, int)}
    for index, want in OBJECT_TYPES.items():
        var = od.get(index)
        if isinstance(var, ODVariable) and var.data_type != want:
            got = var.data_type or 0
            raise ConfigError(
                f"{path}: object {index:#06x} ({var.name}) has DataType {got:#06x} "
                f"({names.get(got, '?')}); CiA 301/402 give it {want:#06x} ({names[want]})"
            )
    for var in _variables(od):
        if var.min is not None and var.max is not None and var.min > var.max:
            where = f"{var.index:#06x}" + (f" sub {var.subindex}" if var.subindex else "")
            raise ConfigError(
                f"{path}: object {where} ({var.name}) has LowLimit {var.min} above its "
                f"HighLimit {var.max}: no value could be written to it"
            )
    return od


def _variables(od: ObjectDictionary) -> list[ODVariable]:
    """Every variable of ``od``, those of its records and arrays too."""
    out: list[ODVariable] = []
    for obj in od.values():
        out.extend([obj] if isinstance(obj, ODVariable) else obj.values())
    return out


MODE_CST = 10  # cyclic synchronous torque
SUPPORTS_CST = 1 << 9  # 0x6502 bit 9
DEVICE_PROFILE_402 = 402

CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007  # also "disable operation" from Operation Enabled
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080  # a rising edge of bit 7

#: EMCY error codes, CiA 301 v4.2, EMCY error codes (and CiA 402-2 for 0x6100).
EMCY_NO_ERROR = 0x0000  # error reset or no error
EMCY_INTERNAL = 0x6100  # internal software
EMCY_COMMUNICATION = 0x8100  # communication, generic (here: SYNC lost, NMT state left)
EMCY_HEARTBEAT = 0x8130  # life guard error or heartbeat error
EMCY_PDO_LENGTH = 0x8210  # PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220  # PDO length exceeded
EMCY_SYNC_LENGTH = 0x8240  # unexpected SYNC data length
EMCY_RPDO_TIMEOUT = 0x8250  # RPDO timeout (deadline of the event timer)
ERR_REG_GENERIC = 0x01  # error register 0x1001 bit 0
ERR_REG_COMMUNICATION = 0x10  # bit 4

#: SDO abort codes, CiA 301 v4.2, SDO abort transfer.
SDO_NO_OBJECT = 0x06020000  # object does not exist in the object dictionary
SDO_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
SDO_PDO_TOO_LONG = 0x06040042  # the number and length of the objects would exceed the PDO
SDO_INCOMPATIBLE = 0x06040043  # general parameter incompatibility reason
SDO_NO_SUBINDEX = 0x06090011  # sub-index does not exist
SDO_VALUE_RANGE = 0x06090030  # invalid value for parameter (download only)
SDO_VALUE_TOO_HIGH = 0x06090031  # value of parameter written too high
SDO_VALUE_TOO_LOW = 0x06090032  # value of parameter written too low
SDO_DEVICE_STATE = 0x08000022  # data cannot be transferred because of the present device state

SW_REMOTE = 0x0200
SW_FOLLOWS_COMMAND = 0x1000  # bit 12 in the cyclic synchronous modes
SW_INTERNAL_LIMIT = 0x0800


class Cia402State(enum.Enum):
    """The CiA 402 power state machine's states: (statusword mask, value, canonical word)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00, 0x0000)
    SWITCH_ON_DISABLED = (0x4F, 0x40, 0x0040)
    READY_TO_SWITCH_ON = (0x6F, 0x21, 0x0031)
    SWITCHED_ON = (0x6F, 0x23, 0x0033)
    OPERATION_ENABLED = (0x6F, 0x27, 0x0037)
    QUICK_STOP_ACTIVE = (0x6F, 0x07, 0x0017)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F, 0x001F)
    FAULT = (0x4F, 0x08, 0x0008)

    @property
    def statusword(self) -> int:
        """The state's bits 0-6 as a drive reports them (voltage enabled where it applies)."""
        return self.value[2]


_FAULTY = (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)


def decode_statusword(sw: int) -> Cia402State | None:
    """The state a statusword reports, or None if its bits match none (not a 402 drive)."""
    for st in Cia402State:
        mask, value, _ = st.value
        if sw & mask == value:
            return st
    return None


#: The generic vocabulary the loop and the CLI use.
GENERIC_STATE = {
    Cia402State.NOT_READY_TO_SWITCH_ON: DriveState.BOOT,
    Cia402State.SWITCH_ON_DISABLED: DriveState.DISABLED,
    Cia402State.READY_TO_SWITCH_ON: DriveState.DISABLED,
    Cia402State.SWITCHED_ON: DriveState.DISABLED,
    Cia402State.OPERATION_ENABLED: DriveState.ENABLED,
    Cia402State.QUICK_STOP_ACTIVE: DriveState.DISABLED,
    Cia402State.FAULT_REACTION_ACTIVE: DriveState.FAULT,
    Cia402State.FAULT: DriveState.FAULT,
}


def emcy_text(code: int) -> str:
    desc = EmcyError(code, 0, b"", 0.0).get_desc()
    return f"{code:#06x} ({desc})" if desc else f"{code:#06x}"


# ---------------------------------------------------------------------------- [cia402]

MAX_NODE = 127
#: Target torque 0x6071 (int16) and max torque 0x6072 (uint16, kept within int16) are in
#: per mille of the rated torque 0x6076.
TARGET_TORQUE_MAX = 0x7FFF
#: Target torque 0x6071 (int16) and max torque 0x6072 (uint16, kept within int16) are in
#: per mille of the rated torque 0x6076.
TARGET_TORQUE_MAX = 0x7FFF


@dataclass(frozen=True)
class Cia402Config:
    """One CiA 402 drive per joint (``node_ids[i]`` serves joint ``i``)."""

    node_ids: tuple[int, ...] = (1, 2)
    eds: str = "cia402_drive.eds"  # relative to the run config's folder
    counts_per_rev: int = 1 << 20  # position actual value 0x6064, increments per joint revolution
    # Rated torque 0x6076 [N m] each drive must report (checked within the tolerance at
    # start-up; the torque scale is 0x6071 per mille of it). Empty: take what the drive says.
    rated_torque_nm: Vec = ()
    rated_torque_tolerance: float = 0.005
    heartbeat_period_ms: int = 100  # producer heartbeat time 0x1017 written to each drive
    heartbeat_timeout_s: float = 0.5  # host-side heartbeat consumer: older than this is a fault
    sdo_timeout_s: float = 0.2  # per SDO request at start-up, enable, reset
    state_timeout_s: float = 0.5  # per CiA 402 state transition (statusword polled by SDO)
    # Communication timeout the drive monitors (RPDO1 event timer 0x1400:05, CiA 301 deadline
    # monitoring): no RPDO for this long while Operation Enabled -> its 0x6007 reaction.
    drive_timeout_ms: int = 50
    abort_connection_option: int = 1  # 0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop
    quick_stop_option: int = 2  # 0x605A: 2 = stop, then Switch On Disabled
    # On one drive's fault, command Quick Stop to all the others at once (their own ramp),
    # instead of leaving them to the host's fault reaction (zero torque or damping).
    quick_stop_on_fault: bool = True

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "cia402.node_ids must name at least one drive")
        require(
            all(1 <= n <= MAX_NODE for n in self.node_ids),
            f"cia402.node_ids must be in 1..{MAX_NODE}, got {list(self.node_ids)}",
        )
        require(
            len(set(self.node_ids)) == len(self.node_ids),
            f"cia402.node_ids must be unique, got {list(self.node_ids)}",
        )
        require(bool(self.eds), "cia402.eds must name an EDS file")
        require(self.counts_per_rev > 0, "cia402.counts_per_rev must be positive")
        require(
            not self.rated_torque_nm or len(self.rated_torque_nm) == len(self.node_ids),
            "cia402.rated_torque_nm needs one entry per node (or none)",
        )
        require(
            all(t > 0 for t in self.rated_torque_nm), "cia402.rated_torque_nm must be all positive"
        )
        require(
            0 <= self.rated_torque_tolerance < 0.5,
            "cia402.rated_torque_tolerance must be in [0, 0.5)",
        )
        require(
            1 <= self.heartbeat_period_ms <= 0xFFFF,
            "cia402.heartbeat_period_ms must be in 1..65535",
        )
        require(
            self.heartbeat_timeout_s >= 2 * self.heartbeat_period_ms / 1000,
            "cia402.heartbeat_timeout_s must be at least twice heartbeat_period_ms",
        )
        require(self.sdo_timeout_s > 0, "cia402.sdo_timeout_s must be positive")
        require(self.state_timeout_s > 0, "cia402.state_timeout_s must be positive")
        require(1 <= self.drive_timeout_ms <= 0xFFFF, "cia402.drive_timeout_ms must be in 1..65535")
        require(
            self.abort_connection_option in (1, 2, 3),
            "cia402.abort_connection_option must be 1 (fault), 2 (disable voltage) or "
            "3 (quick stop): a drive must react when the host goes silent",
        )
        require(
            self.quick_stop_option in (0, 1, 2, 5, 6),
            "cia402.quick_stop_option must be one of 0, 1, 2, 5, 6",
        )

    def eds_path(self, base: Path) -> Path:
        """The EDS file, relative to ``base`` (the run config's folder) unless absolute."""
        p = Path(self.eds)
        return p if p.is_absolute() else base / p
