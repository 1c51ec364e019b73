"""The default protocol's drive profile (frames: :mod:`hil.protocols.default`; DBC in config/).

What the host believes of the bus: a position only from an exact standard-id, non-RTR,
8-byte JOINT_STATE answering our latest SYNC, the first one for that joint and cycle; a
second, different one for the same cycle is another node sending as the drive
(SPOOFED_FEEDBACK). A SYNC, set-point, command or torque limit it did not send, or an
RTR on one of its ids, is another master (FOREIGN_MASTER). Each JOINT_STATE says what
the drive did with the set-points since its previous SYNC: a previous SYNC that was not
ours, a set-point refused or limited is SETPOINT_MISMATCH; none received is a lost frame,
counted (the drive's watchdog guards that). Before ENABLE each drive is given
``safety.tau_max`` (DRIVE_LIMIT) and must acknowledge exactly that limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import can

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import FrameLayout
from ..errors import ProtocolError, StartupError
from ..plugins import DriveContext, DriveProfile, LoopTiming
from ..protocols.default import (
    ACK_CYCLE_MASK,
    LAYOUTS,
    TORQUE_RAW_MAX,
    Codec,
    Command,
    DriveCommand,
    DriveState,
    Emergency,
    FaultCode,
    FrameKind,
    SetpointAck,
    TorqueLimit,
    TorqueLimitAck,
    WireConfig,
    encode_ack,
    frame_ids,
    frame_layouts,
)
from ..safety import FaultReason
from .base import JointIO, check_position_range, check_torque_range

#: After start-up's first position from every drive, how long a second answer to the same
#: SYNC (another node answering for a drive) is waited for before enabling is allowed.
STARTUP_SETTLE_S = 0.02
_REFUSED, _LIMITED, _NONE = SetpointAck.REFUSED, SetpointAck.LIMITED, SetpointAck.NONE
_ENABLED = DriveState.ENABLED


class HilProtocolIO(JointIO):
    def __init__(
        self,
        bus: can.BusABC,
        codec: Codec,
        joints: Sequence[int] | None = None,
        tau_max: Sequence[float] | None = None,
    ) -> None:
        super().__init__(bus, len(codec.cfg.node_ids), joints)
        self.codec = codec
        self.nodes = list(codec.cfg.node_ids)
        n = self.n
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        self._cycle16 = -1
        self._n_fresh = 0
        self._rad_per_count = 2 * 3.141592653589793 / codec.cfg.counts_per_rev
        self._decode_state = codec.decode_state_fast
        self._route = codec.node_of
        #: Each drive's torque limit (wire units) given before ENABLE; None: theirs stands.
        self._limit_raw = None if tau_max is None else [codec.torque_to_raw(t) for t in tau_max]
        self._limit_ack: list[int | None] = [None] * n
        # The first reading of each joint for a cycle, which a second one must equal.
        self._seen_c16 = [-1] * n
        self._seen_counts = [0] * n
        self._seen_state = [DriveState.BOOT] * n
        self._seen_flags = [0] * n
        self._none_fresh, self._none_seen = [False] * n, [-1] * n
        self._applied = encode_ack(0, SetpointAck.APPLIED)  # the flags' ack bits of APPLIED
        #: STATE ids -> node: the one frame every cycle brings per drive, routed first.
        self._state_node = {codec.state_id(node): node for node in self.nodes}
        # Set-point acknowledgement: the cycle whose set-points the next STATE frames report.
        self._sent_cycle = -1  # set-points sent in this cycle (its number), -1: none
        self._sync_sent = False  # this cycle's SYNC went out
        self._ack_expect = -1
        self._ack_ok = -1  # the flags that acknowledge exactly that: checked first, cheaply
        self.counters.extra["duplicate_state"] = 0
        # One preallocated Message per frame sent every cycle; only .data changes.
        self._sync = can.Message(
            arbitration_id=codec.cfg.sync_id, is_extended_id=False, data=bytes(4)
        )
        self._torque = [
            can.Message(arbitration_id=codec.torque_id(n), is_extended_id=False, data=bytes(8))
            for n in self.nodes
        ]
        self._torque_data = [m.data for m in self._torque]

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        node = self._state_node.get(msg.arbitration_id)
        if node is None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            self._dispatch_other(msg)
            return
        try:
            self._on_state(node, msg.data)
        except ProtocolError as exc:
            self._bad_frame(exc)

    def _bad_frame(self, exc: ProtocolError) -> None:
        self.counters.bad_frames += 1
        self.event("warning", "bad_frame", str(exc))

    def _dispatch_other(self, msg: can.Message) -> None:
        """Every frame but a well-formed standard-id STATE (the per-cycle one, routed first)."""
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        if msg.is_extended_id:  # a 29-bit id is another id space (J1939, ...), never ours
            self.counters.foreign_frames += 1
            return
        try:
            kind, node = self._route(msg.arbitration_id)
        except ProtocolError:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame:
            self.foreign_master(msg, LAYOUTS[kind].frame_name(node))
            return
        try:
            if kind is FrameKind.STATE:
                self._on_state(node, msg.data)
            elif kind is FrameKind.HEARTBEAT:
                state, fault = self.codec.decode_heartbeat_fast(msg.arbitration_id, msg.data)
                self.report_drive_state(self._joint_of[node], node, state, fault)
            elif kind is FrameKind.EMCY:
                em = self.codec.decode(msg.arbitration_id, msg.data)
                assert isinstance(em, Emergency)
                j = self._joint_of[node]
                if em.code is FaultCode.NONE:
                    self.event("info", "drive_fault_cleared", f"{self.label(j)}: fault cleared")
                else:
                    self.event(
                        "error",
                        "drive_emcy",
                        f"{self.label(j)} (node {node}) EMCY {em.code.name} "
                        f"({int(em.code):#06x}), state {em.state.name}",
                    )
                    self.report_drive_state(j, node, em.state, int(em.code))
            elif kind is FrameKind.LIMIT_ACK:
                ack = self.codec.decode(msg.arbitration_id, msg.data)
                assert isinstance(ack, TorqueLimitAck)
                j = self._joint_of[node]
                had = self._limit_ack[j]
                if had is not None and had != ack.raw:
                    self.spoofed(j, f"{self.label(j)} (node {node}): two DRIVE_LIMIT_ACKs differ")
                elif had is None:
                    self._limit_ack[j] = ack.raw
            else:
                # SYNC, TORQUE, COMMAND, LIMIT: one a drive would obey is another master's.
                self.codec.decode(msg.arbitration_id, msg.data)
                self.foreign_master(msg, LAYOUTS[kind].frame_name(node))
        except ProtocolError as exc:
            self._bad_frame(exc)

    def _on_state(self, node: int, data: bytearray) -> None:
        counts, c16, state, flags = self._decode_state(data)
        j = self._joint_of[node]
        if c16 == self._seen_c16[j]:  # this joint has a reading for that cycle already
            if (
                counts != self._seen_counts[j]
                or state is not self._seen_state[j]
                or flags != self._seen_flags[j]
            ):
                self._spoofed(j, node, c16, counts)
            elif c16 == self._cycle16:
                self.counters.extra["duplicate_state"] += 1
            else:
                self.counters.stale_frames += 1
            return
        if state is not self.drive_state[j] or not self.heard[j]:
            self.report_drive_state(j, node, state, 0)
        if c16 != self._cycle16:
            self.counters.stale_frames += 1
            return
        self._seen_c16[j] = c16
        self._seen_counts[j] = counts
        self._seen_state[j] = state
        self._seen_flags[j] = flags
        self.fresh[j] = True
        self._n_fresh += 1
        self.q[j] = counts * self._rad_per_count
        if flags != self._ack_ok and self._ack_expect >= 0 and state is _ENABLED:
            self._check_ack(j, node, flags)

    def _spoofed(self, j: int, node: int, c16: int, counts: int) -> None:
        deg = self._rad_per_count * 180.0 / math.pi
        first, other = self._seen_counts[j] * deg, counts * deg
        self.spoofed(
            j,
            f"{self.label(j)} (node {node}): two different readings for cycle ..{c16:04x} "
            f"({first:.2f} deg, then {other:.2f} deg)",
        )

    def _check_ack(self, j: int, node: int, flags: int) -> None:
        """The drive's word on the set-points since its previous SYNC, against ours."""
        exp = self._ack_expect
        cyc, ack = flags & ACK_CYCLE_MASK, flags >> 6
        if cyc != exp & ACK_CYCLE_MASK:
            why = (
                f"acknowledges a SYNC ..{cyc:02d} (low 6 bits) as its previous one, ours was "
                f"cycle {exp} (..{exp & ACK_CYCLE_MASK:02d}): a SYNC this host did not send, "
                "or the drive missed ours"
            )
        elif ack == _REFUSED:
            why = (
                f"applied no set-point since cycle {exp} and refused one answering no SYNC of "
                "its own: another master's"
            )
        elif ack == _LIMITED:
            why = f"limited our set-point of cycle {exp}: its torque limit is below tau_max"
        else:
            if ack == _NONE:
                self.counters.unacked_setpoints += 1  # lost: the drive holds the last one
            return
        self.report_bus_fault(
            FaultReason.SETPOINT_MISMATCH,
            j,
            "setpoint_mismatch",
            f"drive of {self.label(j)} (node {node}) {why}",
        )

    # ---------------------------------------------------------------- cycle
    def begin_cycle(self, cycle: int) -> None:
        c16 = cycle & 0xFFFF
        self.fresh[:] = self._none_fresh
        if c16 == self._cycle16:  # start-up's SYNC 0, then the loop's: new readings
            self._seen_c16[:] = self._none_seen
        self._n_fresh = 0
        # The drives' next STATE frames report on the set-points of the cycle now ending.
        exp = self._ack_expect = self._sent_cycle if self._sync_sent else -1
        self._ack_ok = (exp & ACK_CYCLE_MASK) | self._applied if exp >= 0 else -1
        self._sent_cycle = -1
        self._cycle16 = c16
        self.codec.pack_sync_into(self._sync.data, cycle)
        self._sync_sent = self.send(self._sync)

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        # a bus copies or writes out what it is sent, at once: the frames are reused
        self.codec.pack_torques_into(self._torque_data, tau, cycle)
        self.send_all(self._torque)
        self._sent_cycle = cycle

    # ---------------------------------------------------------------- state changes
    def _command(self, command: Command) -> None:
        arb, data = self.codec.encode(DriveCommand(command, 0))
        self.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def _all_in(self, state: DriveState) -> bool:
        return all(s is state for s in self.drive_state)

    def _states(self) -> str:
        return ", ".join(
            f"{self.label(i)} (node {n}): {s.name if self.heard[i] else 'silent'}"
            for i, (n, s) in enumerate(zip(self.nodes, self.drive_state))
        )

    def _silent(self, timeout_s: float) -> StartupError:
        silent = [
            f"{self.label(i)} (node {n})" for i, n in enumerate(self.nodes) if not self.heard[i]
        ]
        return StartupError(
            f"no heartbeat within {timeout_s:g} s from {', '.join(silent)}: is the drive "
            "powered, on this bus, with this node id and bitrate?"
        )

    def startup(self, timeout_s: float, enable: bool) -> None:
        if not self.wait_until(lambda: all(self.heard), timeout_s):
            raise self._silent(timeout_s)
        bad = [
            i
            for i, s in enumerate(self.drive_state)
            if s in (DriveState.FAULT, DriveState.TIMEOUT, DriveState.BOOT)
        ]
        if bad:
            raise StartupError(
                f"drives not ready: {self._states()}; clear faults with 'hil reset' first"
            )
        # A valid position from every drive, answering a SYNC of ours (cycle 0), and no
        # second, different answer from another node meanwhile.
        self.begin_cycle(0)
        if not self.wait_until(lambda: self._n_fresh == self.n, timeout_s):
            raise StartupError(f"no position from {self.missing_joints()} within {timeout_s:g} s")
        self.wait_until(lambda: False, min(STARTUP_SETTLE_S, timeout_s))
        self._refuse_on_bus_fault(timeout_s)
        self.drive_fault = None
        if enable:
            self.enable(timeout_s)

    def _refuse_on_bus_fault(self, timeout_s: float) -> None:
        if self.bus_fault is not None:
            self.disable(timeout_s)
            raise StartupError(f"refusing to enable the drives: {self.bus_fault.text}")

    def _give_limits(self, limits: Sequence[int], timeout_s: float) -> None:
        """DRIVE_LIMIT to each drive; each must answer with exactly that limit in force."""
        self._limit_ack = [None] * self.n
        for node, raw in zip(self.nodes, limits):
            arb, data = self.codec.encode(TorqueLimit(node, raw))
            self.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))
        acks = self._limit_ack
        if not self.wait_until(lambda: all(a is not None for a in acks), timeout_s):
            silent = ", ".join(
                f"{self.label(i)} (node {n})" for i, n in enumerate(self.nodes) if acks[i] is None
            )
            raise StartupError(
                f"no DRIVE_LIMIT_ACK within {timeout_s:g} s from {silent}: does its firmware "
                "take a torque limit (README, Safety layers)?"
            )
        lsb = self.codec.cfg.torque_lsb
        for i, (want, got) in enumerate(zip(limits, acks)):
            if got != want:
                raise StartupError(
                    f"drive of {self.label(i)} (node {self.nodes[i]}) keeps its torque limit at "
                    f"{(got or 0) * lsb:g} N m, asked {want * lsb:g} N m (safety.tau_max): "
                    "rated lower, or not DISABLED?"
                )

    def enable(self, timeout_s: float) -> None:
        if self._limit_raw is not None:
            self._give_limits(self._limit_raw, timeout_s)
        self._command(Command.ENABLE)
        if not self.wait_until(lambda: self._all_in(DriveState.ENABLED), timeout_s):
            raise StartupError(f"drives did not enable within {timeout_s:g} s: {self._states()}")
        self._refuse_on_bus_fault(timeout_s)

    def disable(self, timeout_s: float) -> None:
        self._command(Command.DISABLE)
        self.wait_until(
            lambda: all(s is not DriveState.ENABLED for s in self.drive_state), timeout_s
        )

    def reset(self, timeout_s: float) -> None:
        self._command(Command.RESET)
        ok = self.wait_until(lambda: self._all_in(DriveState.DISABLED), timeout_s)
        if not all(self.heard):  # a drive that never answered has no fault to clear
            raise self._silent(timeout_s)
        if not ok:
            raise StartupError(f"drives did not clear their faults: {self._states()}")
        self.clear_fault()


def make_io(ctx: DriveContext, bus: can.BusABC) -> HilProtocolIO:
    return HilProtocolIO(bus, Codec(ctx.section), ctx.joints, ctx.tau_max)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle: one SYNC, a STATE and a TORQUE per drive, heartbeats at their period."""
    n = len(ctx.joints)
    hb = ctx.cfg.run.period_s / float(getattr(ctx.cfg.sim, "heartbeat_period_s", 0.1))
    size = {k: LAYOUTS[k].packer.size for k in FrameKind}
    return [
        FrameSpec(size[FrameKind.SYNC], what="SYNC"),
        FrameSpec(size[FrameKind.STATE], n, what="JOINT_STATE"),
        FrameSpec(size[FrameKind.TORQUE], n, what="TORQUE_CMD"),
        FrameSpec(size[FrameKind.HEARTBEAT], n * hb, what="HEARTBEAT"),
    ]


def check(ctx: DriveContext) -> None:
    """The torque field carries ``tau_max``; the int32 position reaches the soft limits."""
    n, lsb = len(ctx.joints), ctx.section.torque_lsb
    what = [f"protocol.torque_lsb = {lsb:g} N m"] * n
    check_torque_range(ctx.cfg.path, ctx.tau_max, [lsb] * n, what, TORQUE_RAW_MAX)
    check_position_range(ctx, ctx.section.counts_per_rev, "protocol.counts_per_rev")


def timing(ctx: DriveContext) -> LoopTiming:
    """The default protocol's drives apply a torque on receipt; simulated ones told to act
    at the next SYNC (``sim.actuation_delay_periods = 1``) one period later."""
    d = int(getattr(ctx.cfg.sim, "actuation_delay_periods", 0) or 0)
    why = "torque from the next SYNC (sim.actuation_delay_periods)" if d else "torque on receipt"
    return LoopTiming(d, 0, why)


def can_ids(ctx: DriveContext) -> list[CanId]:
    """Every frame of the layout, per node where it is per node (:func:`frame_ids`)."""
    return [
        CanId(arb, f"the default protocol's {LAYOUTS[kind].frame_name(node)}", role=_ROLE[kind])
        for (kind, node), arb in frame_ids(ctx.section).items()
    ]


#: Each frame kind's role (:data:`hil.canids.ROLES`): DRIVE_LIMIT and its answer set up.
_ROLE = {k: k.value for k in FrameKind} | {FrameKind.LIMIT: "config", FrameKind.LIMIT_ACK: "config"}


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """Every frame of the codec's own table, in the group's ids and scales."""
    return frame_layouts(ctx.section, ctx.joints)


def torque_limit(ctx: DriveContext) -> tuple[float, ...]:
    """DRIVE_LIMIT: each drive is given ``tau_max`` before ENABLE and must acknowledge it."""
    return ctx.tau_max


PROFILE = DriveProfile(
    "hil",
    "protocol",
    WireConfig,
    make_io,
    "firmware_sim.node:make_node",
    "the default protocol: SYNC-driven, per-node STATE/TORQUE frames (docs in README)",
    frames,
    check,
    timing=timing,
    torque_limit=torque_limit,
    can_ids=can_ids,
    layouts=layouts,
)
