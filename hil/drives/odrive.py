"""The ODrive CANSimple drive profile (firmware 0.6): frames in :mod:`hil.protocols.odrive`.

Torque control with passthrough input: at start-up each axis is given
Set_Controller_Mode(TORQUE_CONTROL, PASSTHROUGH) and, to enable, Set_Axis_State
(CLOSED_LOOP_CONTROL); the loop sends Set_Input_Torque (N m at the motor; gear and
torque constant through ``[transmission]``) each cycle. Positions: each cycle begins
with an RTR for every axis' Get_Encoder_Estimates (turns), answered at once, so the
position of cycle k is sampled as cycle k starts, as on a SYNC profile. Cyclic
estimates (``encoder_msg_rate_ms``) are not phase-locked to the loop: their age jitters
by up to a period, which the loop's jump check reads as speed (measured: it tripped
POSITION_JUMP in real time here), so set ``encoder_msg_rate_ms = 0``; one that arrives
after the RTR counts all the same. The Heartbeat (axis error, axis state) is the drive
state: CLOSED_LOOP_CONTROL is ENABLED, IDLE DISABLED, a non-zero axis error FAULT
(the watchdog's WATCHDOG_TIMER_EXPIRED: TIMEOUT). A host command id from another node
is another master (FOREIGN_MASTER). What is queued before an RTR goes out is read first,
so a copy of an estimate is counted, never the next RTR's answer (:mod:`hil.drives.polled`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum

import can

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import HOST, BusNode, FrameLayout, SignalLayout
from ..errors import ProtocolError, StartupError
from ..plugins import DriveContext, DriveProfile, LoopTiming
from ..protocols.odrive import (
    ERRORS,
    HOST_CMDS,
    WATCHDOG_TIMER_EXPIRED,
    AxisState,
    Cmd,
    ControlMode,
    InputMode,
    OdriveConfig,
    decode_estimates,
    decode_heartbeat,
    encode_modes,
    encode_torque,
    encode_u32,
    errors_text,
    frame_id,
    split_id,
)
from ..protocols.state import DriveState
from .polled import PolledIO

_TURN = 2.0 * math.pi


class OdriveIO(PolledIO):
    unit, reply_name = "axis", "Get_Encoder_Estimates (encoder_msg_rate_ms must be 0)"

    def __init__(
        self, bus: can.BusABC, cfg: OdriveConfig, joints: Sequence[int] | None = None
    ) -> None:
        super().__init__(bus, len(cfg.node_ids), joints)
        self.cfg = cfg
        self.nodes = cfg.node_ids
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        n = self.n
        #: Optional feedback beyond position: velocity (rad/s at the motor), the axis error.
        self.velocity = [0.0] * n
        self.dq = self.velocity  # JointIO's name (torque, temperature: not polled)
        self.axis_error = [0] * n
        self.axis_state = [AxisState.UNDEFINED] * n
        self._torque = [
            can.Message(arbitration_id=frame_id(node, Cmd.SET_INPUT_TORQUE), is_extended_id=False)
            for node in self.nodes
        ]
        # One estimate answers each RTR (encoder_msg_rate_ms = 0), paired with it as a
        # request's reply: a second, different one for the same RTR is another node's.
        self._poll_unused = False  # a poll's answers not yet a cycle's positions
        self._rtr = [
            can.Message(
                arbitration_id=frame_id(node, Cmd.GET_ENCODER_ESTIMATES),
                is_extended_id=False,
                is_remote_frame=True,
                dlc=8,
            )
            for node in self.nodes
        ]

    # ---------------------------------------------------------------- send
    def _to_all(self, cmd: Cmd, data: bytes) -> None:
        for node in self.nodes:
            self.send(can.Message(arbitration_id=frame_id(node, cmd), data=data,
                                  is_extended_id=False))  # fmt: skip

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        self.frames_sent(False)  # torques, unanswered: the next RTR drains first
        self._poll_unused = False
        for j, m in enumerate(self._torque):
            try:
                m.data = bytearray(encode_torque(tau[j]))
            except ProtocolError as exc:  # the loop's clamp keeps tau finite: a bug
                self.counters.bad_frames += 1
                self.event("error", "torque_refused", f"{self.label(j)}: {exc}; sent 0")
                m.data = bytearray(encode_torque(0.0))
            m.dlc = 4
            self.send(m)

    def poll(self) -> None:
        self.frames_sent()
        self._poll_unused = True
        for j, m in enumerate(self._rtr):
            self.requested(j)
            self.send(m)

    def begin_cycle(self, cycle: int) -> None:
        """Every cycle asks for the estimates by RTR: sampled now, as a SYNC would (the
        first cycle takes start-up's answers, if nothing went out since)."""
        if not self._poll_unused:
            self.poll()
        self._poll_unused = False
        super().begin_cycle(cycle)

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        if msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        node, cmd = split_id(msg.arbitration_id)
        j = self._joint_of.get(node)
        if j is None:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame or cmd in HOST_CMDS:
            self.foreign_master(msg, f"ODrive command {cmd:#04x} to axis {node}")
            return
        try:
            if cmd == Cmd.GET_ENCODER_ESTIMATES:
                pos, vel = decode_estimates(msg.data)
                # the received Message is ours alone (a bus builds one per frame): no copy
                if self.paired(j, msg.data) is None:
                    return
                self.velocity[j] = vel * _TURN
                self.take_position(j, pos * _TURN)
            elif cmd == Cmd.HEARTBEAT:
                self._on_heartbeat(j, node, msg.data)
            else:
                self.counters.foreign_frames += 1  # other cyclic messages: not read
        except ProtocolError as exc:
            self.counters.bad_frames += 1
            self.event("warning", "bad_frame", f"{self.label(j)}: {exc}")

    def _on_heartbeat(self, j: int, node: int, data: bytearray) -> None:
        hb = decode_heartbeat(data)
        try:
            self.axis_state[j] = AxisState(hb.state)
        except ValueError:
            self.axis_state[j] = AxisState.UNDEFINED
        self.axis_error[j] = hb.error
        if hb.error:
            state = DriveState.TIMEOUT if hb.error & WATCHDOG_TIMER_EXPIRED else DriveState.FAULT
            if self.drive_fault is None:
                self.event("error", "axis_error", f"{self.label(j)}: {errors_text(hb.error)}")
        elif hb.state == AxisState.CLOSED_LOOP_CONTROL:
            state = DriveState.ENABLED
        elif hb.state == AxisState.IDLE:
            state = DriveState.DISABLED
        else:
            state = DriveState.BOOT  # calibrating, starting up: not ours to drive
        if state is not self.drive_state[j] or not self.heard[j]:
            self.report_drive_state(j, node, state, hb.error)

    # ---------------------------------------------------------------- start-up and states
    def state_text(self, j: int) -> str:
        error = self.axis_error[j]
        return self.axis_state[j].name + (f", error {errors_text(error)}" if error else "")

    def startup(self, timeout_s: float, enable: bool) -> None:
        if not self.wait_until(lambda: all(self.heard), timeout_s):
            raise StartupError(
                f"no ODrive heartbeat within {timeout_s:g} s: {self._states()}; is each "
                "axis powered, on this bus at the bitrate, with this node id?"
            )
        if any(s is not DriveState.DISABLED for s in self.drive_state):
            raise StartupError(f"axes not ready (IDLE, no error): {self._states()}")
        self._to_all(Cmd.SET_CONTROLLER_MODE,
                     encode_modes(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH))  # fmt: skip
        self.poll()
        if not self.wait_until(lambda: self._n_fresh_next() == self.n, timeout_s):
            raise StartupError(f"no encoder estimate from {self.missing_joints()}")
        if enable:
            self.enable(timeout_s)

    def _n_fresh_next(self) -> int:
        return sum(self._arrived)

    def _await_state(self, state: AxisState, timeout_s: float) -> bool:
        self._to_all(Cmd.SET_AXIS_STATE, encode_u32(state))
        return self.wait_until(
            lambda: all(s == state for s in self.axis_state) or self.drive_fault is not None,
            timeout_s,
        )

    def enable(self, timeout_s: float) -> None:
        if not self._await_state(AxisState.CLOSED_LOOP_CONTROL, timeout_s) or (
            self.drive_fault is not None
        ):
            raise StartupError(f"axes did not enter CLOSED_LOOP_CONTROL: {self._states()}")

    def disable(self, timeout_s: float) -> None:
        self._await_state(AxisState.IDLE, timeout_s)

    def reset(self, timeout_s: float) -> None:
        self.clear_fault()
        self._to_all(Cmd.CLEAR_ERRORS, b"\x00")
        if not self.wait_until(lambda: not any(self.axis_error), timeout_s):
            raise StartupError(f"axes did not clear their errors: {self._states()}")
        self.clear_fault()


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> OdriveIO:
    return OdriveIO(bus, ctx.section, ctx.joints)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle and axis: the RTR (no data), encoder estimates (8 bytes),
    Set_Input_Torque (4), and the heartbeat (8) at its period."""
    n = len(ctx.joints)
    hb = ctx.cfg.run.period_s / float(getattr(ctx.cfg.sim, "heartbeat_period_s", 0.1))
    return [
        FrameSpec(0, n, what="Get_Encoder_Estimates RTR"),
        FrameSpec(4, n, what="Set_Input_Torque"),
        FrameSpec(8, n, what="Get_Encoder_Estimates"),
        FrameSpec(8, n * hb, what="Heartbeat"),
    ]


def measures(ctx: DriveContext) -> tuple[str, ...]:
    """The encoder estimates' velocity (torque and temperature are not polled)."""
    return ("dq",)


def can_ids(ctx: DriveContext) -> list[CanId]:
    """Each axis' block of 32 ids, ``node << 5 | cmd``: CANSimple gives every command
    number of a node its meaning, in both directions, whether this host uses it or not;
    the commands this host and the axis use, each with its role (the RTR poll of
    Get_Encoder_Estimates is a request, its answer the state)."""
    out = []
    for n in ctx.section.node_ids:
        out.append(CanId(frame_id(n, 0), f"ODrive axis {n}'s CANSimple commands", mask=0x7E0))
        out += [CanId(frame_id(n, c), f"ODrive axis {n}'s {c.name}", role=r) for c, r in _ROLE]
        poll = frame_id(n, Cmd.GET_ENCODER_ESTIMATES)
        out.append(CanId(poll, f"the poll of axis {n}'s estimates", role="request", remote=True))
    return out


_ROLE = (
    (Cmd.HEARTBEAT, "heartbeat"), (Cmd.GET_ENCODER_ESTIMATES, "state"),
    (Cmd.SET_INPUT_TORQUE, "torque"), (Cmd.SET_AXIS_STATE, "command"),
    (Cmd.SET_CONTROLLER_MODE, "command"), (Cmd.CLEAR_ERRORS, "command"),
)  # fmt: skip


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """Each axis' frames with the message, node and signal names of ODrive's own DBC
    (odriverobotics/ODrive ``tools/odrive-cansimple.dbc``, ``VERSION "0.5.6"``:
    ``Axis<k>_<message>``, ``ODrive_Axis<k>``; floats IEEE), k the node id, lengths as
    this host sends them (ODrive takes a frame shorter than that DBC's 8 bytes). Where
    firmware 0.6 differs from that file, the layout is 0.6's, as the codec: the
    heartbeat's byte 5 is the procedure result and bit 48 the trajectory-done flag
    (0.5.6 had error flags there), the axis errors are 0.6's ODriveError bits, and
    Clear_Errors carries one byte (identify). Positions in turns of the motor."""
    out = []
    for k, j in zip(ctx.section.node_ids, ctx.joints):
        axis = BusNode(f"ODrive_Axis{k}", f"ODrive axis {k}, joint {j + 1}")
        for cmd, length, signals in _FRAMES:
            to_host = cmd in (Cmd.HEARTBEAT, Cmd.GET_ENCODER_ESTIMATES)
            senders, receivers = ((axis,), (HOST,)) if to_host else ((HOST,), (axis,))
            out.append(FrameLayout(f"Axis{k}_{_NAMES[cmd]}", frame_id(k, cmd), length, signals,
                                   senders, receivers))  # fmt: skip
    return out


def _f32(name: str, start: int, unit: str) -> SignalLayout:
    return SignalLayout(name, start, 32, is_float=True, unit=unit)


def _enum(name: str, start: int, bits: int, values: type[IntEnum] | dict[int, str]) -> SignalLayout:
    choices = {int(v): v.name for v in values} if isinstance(values, type) else values
    return SignalLayout(name, start, bits, choices=choices)


_NAMES = {
    Cmd.HEARTBEAT: "Heartbeat", Cmd.SET_AXIS_STATE: "Set_Axis_State",
    Cmd.GET_ENCODER_ESTIMATES: "Get_Encoder_Estimates",
    Cmd.SET_CONTROLLER_MODE: "Set_Controller_Mode", Cmd.SET_INPUT_TORQUE: "Set_Input_Torque",
    Cmd.CLEAR_ERRORS: "Clear_Errors",
}  # fmt: skip
_FRAMES: tuple[tuple[Cmd, int, tuple[SignalLayout, ...]], ...] = (
    (Cmd.HEARTBEAT, 8, (
        _enum("Axis_Error", 0, 32, {0: "NONE"} | ERRORS), _enum("Axis_State", 32, 8, AxisState),
        SignalLayout("Procedure_Result", 40, 8), SignalLayout("Trajectory_Done_Flag", 48, 1),
    )),
    (Cmd.SET_AXIS_STATE, 4, (_enum("Axis_Requested_State", 0, 32, AxisState),)),
    (Cmd.GET_ENCODER_ESTIMATES, 8, (_f32("Pos_Estimate", 0, "rev"),
                                    _f32("Vel_Estimate", 32, "rev/s"))),
    (Cmd.SET_CONTROLLER_MODE, 8, (_enum("Control_Mode", 0, 32, ControlMode),
                                  _enum("Input_Mode", 32, 32, InputMode))),
    (Cmd.SET_INPUT_TORQUE, 4, (_f32("Input_Torque", 0, "Nm"),)),
    (Cmd.CLEAR_ERRORS, 1, (SignalLayout("Identify", 0, 8),)),
)  # fmt: skip


PROFILE = DriveProfile(
    "odrive",
    "odrive",
    OdriveConfig,
    make_io,
    "firmware_sim.odrive_node:make_node",
    "ODrive CANSimple (S1/Pro, firmware 0.6): torque control, estimates polled by RTR",
    frames,
    measures=measures,
    timing=LoopTiming(0, 0, "estimates polled by RTR as the cycle starts; torque on receipt"),
    can_ids=can_ids,
    layouts=layouts,
)
