"""The ``[faults]`` table: what to inject, where and when (all off by default)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

from ..config import MAX_DURATION_S, require

#: Frame kinds a ``frames`` list may name; ``foreign`` is an id outside the protocol.


FRAME_KINDS = ("sync", "state", "torque", "heartbeat", "emcy", "command", "limit", "limit_ack",
               "request", "config", "foreign", "all")  # fmt: skip
#: CAN_ERR_BUSOFF in the class (id) of a SocketCAN error frame (linux/can/error.h).
CAN_ERR_BUSOFF = 0x40

#: (cycle, code, text) of an injection event.
InjectEvent = Callable[[int, str, str], None]


@dataclass(frozen=True)
class FaultConfig:
    """The ``[faults]`` table (all off by default); see docs/faults.md.

    Frame faults act on the frames the wrapped ``side`` sends ("host": SYNC, TORQUE,
    COMMAND, LIMIT; "sim": STATE, HEARTBEAT, EMCY, LIMIT_ACK) whose kind is in ``frames``,
    with the rates per such frame inside cycles ``[from_cycle, until_cycle]`` (-1: to the
    end). Every ``*_at_cycle`` trigger is -1 (off) or a cycle >= 1. On another drive
    profile ``frames`` names the roles its declared CAN ids carry (:data:`hil.canids.ROLES`:
    MIT's command is a torque, its reply a state; ODrive's RTR poll a request; CiA 402's
    SDOs config, …), by the loop's cycle; the second node's attacks and the payload
    corruptions other than ``length`` are the default protocol's.
    """

    seed: int = 0
    side: Literal["host", "sim", "both"] = "sim"
    frames: tuple[str, ...] = ("state", "torque")
    from_cycle: int = 1
    until_cycle: int = -1
    # frame faults
    drop_rate: float = 0.0
    drop_at_cycle: int = -1  # a burst: drop_count frames from this cycle on
    drop_at_s: float = -1.0  # the same burst, by time (cycle = round(t / T_s))
    drop_count: int = 0
    delay_s: float = 0.0  # every affected frame held this long (wall clock)
    duplicate_rate: float = 0.0
    reorder_rate: float = 0.0  # a frame held back and sent after the next one
    corrupt_rate: float = 0.0
    corrupt: Literal["length", "range", "jump", "state"] = "length"
    unknown_id_rate: float = 0.0  # after an affected frame, one with an unknown id
    unknown_id: int = 0x555
    # the bus
    babble_at_cycle: int = -1
    babble_id: int = 0x001
    babble_frames: int = 1000
    babble_s: float = 0.25
    babble_starves: bool = True  # frames of this side with a higher id lose arbitration
    error_frame_at_cycle: int = -1
    error_frame_class: int = CAN_ERR_BUSOFF
    tx_fail_at_cycle: int = -1
    tx_fail_count: int = 0
    # the simulated drives (firmware_sim.faults)
    drive_joint: int = 1
    drive_fault_at_cycle: int = -1
    drive_reboot_at_cycle: int = -1
    drive_reboot_cycles: int = 10  # SYNCs left unanswered while it boots
    node_dies_at_cycle: int = -1
    # the loop and its telemetry
    loop_stall_at_cycle: int = -1
    loop_stall_s: float = 0.0
    poison_at_cycle: int = -1
    poison: Literal["q_c", "phi_c", "theta_hat", "vartheta"] = "phi_c"
    poison_value: Literal["nan", "inf", "-inf"] = "nan"
    telemetry_stall_at_cycle: int = -1
    telemetry_stall_s: float = 1.0
    log_full_at_cycle: int = -1
    # late and missed samples, drawn per cycle from (seed, sample_stream) as `hil certify`
    # draws its run sample_stream's (hil.sample_faults)
    sample_jitter_s: float = 0.0  # the drives sample up to this late (lockstep only)
    missed_sample_p: float = 0.0  # the controller skips a sample: u and its states held
    sample_stream: int = 0
    # a second node on the bus (hil.rogue); drive_joint names the target drive
    impersonate_at_cycle: int = -1  # forged STATE frames of that drive
    impersonate_rate_deg_s: float = 200.0  # their position offset grows this fast
    foreign_torque_at_cycle: int = -1  # a second master's set-point on every SYNC
    foreign_torque_nm: tuple[float, ...] = ()  # per joint; empty: each joint's T_i
    foreign_sync_at_cycle: int = -1  # a second master's SYNC after each of the host's
    foreign_sync_offset: int = 1000  # its counter minus the host's (negative: behind)
    rtr_at_cycle: int = -1  # one remote frame on that drive's STATE id
    conflict_at_cycle: int = -1  # a different set-point after each of the host's

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_rate"):
                require(0.0 <= v <= 1.0, f"{f.name} must be in [0, 1], got {v:g}")
            elif f.name.endswith("_at_cycle"):
                require(v == -1 or v >= 1, f"{f.name} must be -1 (off) or a cycle >= 1, got {v}")
        require(self.from_cycle >= 1, "from_cycle must be >= 1 (cycle 0 is start-up)")
        require(
            self.until_cycle == -1 or self.until_cycle >= self.from_cycle,
            "until_cycle must be -1 (to the end) or >= from_cycle",
        )
        require(bool(self.frames), "frames must name at least one frame kind")
        for k in self.frames:
            require(k in FRAME_KINDS, f"frames: {k!r} is not one of {', '.join(FRAME_KINDS)}")
        require(
            self.drop_at_s == -1.0 or 0 < self.drop_at_s <= MAX_DURATION_S,
            f"drop_at_s must be -1 (off) or in (0, {MAX_DURATION_S:.10g}] s",
        )
        require(self.drop_count >= 0, "drop_count must be >= 0")
        require(
            (self.drop_count > 0) == (self.drop_at_cycle != -1 or self.drop_at_s != -1.0),
            "a drop burst needs both drop_count > 0 and drop_at_cycle (or drop_at_s)",
        )
        require(0.0 <= self.delay_s <= 1.0, "delay_s must be in [0, 1] s")
        for name in ("unknown_id", "babble_id"):
            v = getattr(self, name)
            require(0 <= v <= 0x7FF, f"{name} must be an 11-bit CAN id (0..0x7FF), got {v:#x}")
        require(1 <= self.babble_frames <= 100_000, "babble_frames must be in [1, 100000]")
        require(0.0 < self.babble_s <= 5.0, "babble_s must be in (0, 5] s")
        require(
            0 < self.error_frame_class <= 0x1FFFFFFF,
            "error_frame_class must be a CAN error class (e.g. 0x40 bus-off, 0x04 controller)",
        )
        require(self.tx_fail_count >= 0, "tx_fail_count must be >= 0")
        require(
            (self.tx_fail_count > 0) == (self.tx_fail_at_cycle != -1),
            "send failures need both tx_fail_at_cycle and tx_fail_count > 0",
        )
        require(self.sample_jitter_s >= 0, "sample_jitter_s must be >= 0")
        require(0 <= self.missed_sample_p < 1, "missed_sample_p must be in [0, 1)")
        require(self.sample_stream >= 0, "sample_stream must be >= 0")
        require(self.drive_joint >= 1, "drive_joint is 1-based (1 = the first joint)")
        require(self.drive_reboot_cycles >= 0, "drive_reboot_cycles must be >= 0")
        require(0.0 <= self.loop_stall_s <= 5.0, "loop_stall_s must be in [0, 5] s")
        require(
            (self.loop_stall_s > 0) == (self.loop_stall_at_cycle != -1),
            "a loop stall needs both loop_stall_at_cycle and loop_stall_s > 0",
        )
        require(0.0 < self.telemetry_stall_s <= 5.0, "telemetry_stall_s must be in (0, 5] s")
        require(abs(self.impersonate_rate_deg_s) <= 1e4, "impersonate_rate_deg_s must be in ±1e4")
        require(
            all(abs(t) <= 1e4 for t in self.foreign_torque_nm),
            "foreign_torque_nm must be within ±1e4 N m",
        )
        require(
            self.foreign_sync_offset != 0 and abs(self.foreign_sync_offset) < 1 << 31,
            "foreign_sync_offset must be a non-zero cycle offset within ±2^31",
        )

    # ------------------------------------------------------------------ what is on
    @property
    def frame_faults(self) -> bool:
        """Whether a bus needs wrapping."""
        return bool(
            self.drop_rate
            or self.drop_count
            or self.delay_s
            or self.duplicate_rate
            or self.reorder_rate
            or self.corrupt_rate
            or self.unknown_id_rate
            or self.babble_at_cycle != -1
            or self.error_frame_at_cycle != -1
            or self.tx_fail_count
        )

    @property
    def sim_faults(self) -> bool:
        return self.sample_jitter_s > 0 or self.drive_faults

    @property
    def drive_faults(self) -> bool:
        """Whether the simulated drives fault, reboot or die (:mod:`firmware_sim.faults`)."""
        return any(
            c != -1
            for c in (
                self.drive_fault_at_cycle,
                self.drive_reboot_at_cycle,
                self.node_dies_at_cycle,
            )
        )

    @property
    def loop_faults(self) -> bool:
        return self.missed_sample_p > 0 or any(
            c != -1
            for c in (
                self.loop_stall_at_cycle,
                self.poison_at_cycle,
                self.telemetry_stall_at_cycle,
                self.log_full_at_cycle,
            )
        )

    @property
    def rogue_faults(self) -> bool:
        """Whether a second node goes on the bus (:mod:`hil.rogue`)."""
        return any(
            c != -1
            for c in (
                self.impersonate_at_cycle,
                self.foreign_torque_at_cycle,
                self.foreign_sync_at_cycle,
                self.rtr_at_cycle,
                self.conflict_at_cycle,
            )
        )

    @property
    def active(self) -> bool:
        return self.frame_faults or self.sim_faults or self.loop_faults or self.rogue_faults

    def burst_cycle(self, period_s: float) -> int:
        """The drop burst's first cycle (-1: none)."""
        if self.drop_at_cycle != -1:
            return self.drop_at_cycle
        if self.drop_at_s != -1.0 and period_s > 0:
            return max(1, round(self.drop_at_s / period_s))
        return -1
