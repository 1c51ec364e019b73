"""Simulated ODrive axes (CANSimple, firmware 0.6), as strict as the firmware.

* Heartbeat every ``[sim] heartbeat_period_s`` (the axis' ``heartbeat_msg_rate_ms``):
  axis error, axis state, procedure result, trajectory done;
* Get_Encoder_Estimates at once for an RTR on its id, and never cyclically (the
  ``encoder_msg_rate_ms = 0`` the host's profile asks for);
* Set_Controller_Mode, Set_Axis_State, Set_Input_Torque, Clear_Errors; a payload shorter
  than its signals is refused and changes nothing, and so is a torque that is not finite
  (the twin's choice: the documentation does not say what the firmware does with one),
  except Set_Axis_State's, which the open 0.5.x firmware reads with the bytes it lacks as
  0 (``can_simple.cpp``, ``can_helpers.hpp``: pyodrivecan sends its state in 1 byte);
* torque only in CLOSED_LOOP_CONTROL with TORQUE_CONTROL and PASSTHROUGH, limited to the
  actuator's bound; CLOSED_LOOP_CONTROL is refused (the axis stays IDLE) while an axis
  error is set, which Clear_Errors clears;
* the axis watchdog (``enable_watchdog``, ``watchdog_timeout`` = ``[sim]
  watchdog_timeout_s``): fed by Set_Input_Torque (the twin's reading of "fed by the
  input"), armed on entering closed loop; on expiry WATCHDOG_TIMER_EXPIRED and IDLE.
  Stricter than the open 0.5.x firmware, whose ``handle_can_message`` feeds it on every
  frame to the axis' node id, RTR polls included: a host that stops commanding torque
  but keeps polling trips it here, not there.

Lockstep: each RTR for the first axis' estimates (the host's poll, once per cycle)
after the first is one period; the first samples time 0.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import can

from hil.errors import ProtocolError
from hil.plugins import DriveContext
from hil.protocols.odrive import (
    HOST_CMDS,
    WATCHDOG_TIMER_EXPIRED,
    AxisState,
    Cmd,
    ControlMode,
    Heartbeat,
    InputMode,
    OdriveConfig,
    decode_modes,
    decode_requested_state,
    decode_torque,
    encode_estimates,
    encode_heartbeat,
    frame_id,
    split_id,
)

from .bus_node import BusNode, NodeTiming, TimeMode

_TURN = 2.0 * math.pi


@dataclass
class OdriveCounters:
    torques: int = 0
    ignored_torques: int = 0  # not in closed loop with torque passthrough
    refused_states: int = 0
    bad_frames: int = 0
    foreign_frames: int = 0
    watchdog_trips: int = 0
    send_errors: int = 0


class Axis:
    def __init__(self, node: int, bound: float) -> None:
        self.node = node
        self.bound = bound
        self.state = AxisState.IDLE
        self.error = 0
        self.control = ControlMode.POSITION_CONTROL  # the firmware's default
        self.input_mode = InputMode.PASSTHROUGH
        self.input_torque = 0.0
        self.fed = 0.0  # when the watchdog was last fed

    @property
    def torque(self) -> float:
        if (
            self.state != AxisState.CLOSED_LOOP_CONTROL
            or self.control != ControlMode.TORQUE_CONTROL
            or self.input_mode != InputMode.PASSTHROUGH
        ):
            return 0.0
        b = self.bound
        t = self.input_torque
        return b if t > b else (-b if t < -b else t)


class OdriveNode(BusNode):
    def __init__(self, bus: can.BusABC, cfg: OdriveConfig, plant: Any, timing: NodeTiming) -> None:
        super().__init__(bus, plant, timing)
        self.axes = [Axis(n, b) for n, b in zip(cfg.node_ids, plant.torque_bounds)]
        self.drives = self.axes
        self._joint_of = {a.node: i for i, a in enumerate(self.axes)}
        self._first = cfg.node_ids[0]
        self.counters = OdriveCounters()
        self._sampled = False  # lockstep: the first poll samples time 0

    # ------------------------------------------------------------------ output
    def _send(self, arb: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False),
                          timeout=0.01)  # fmt: skip
        except can.CanError:
            self.counters.send_errors += 1

    def _heartbeats(self) -> None:
        self.schedule_heartbeat()
        for a in self.axes:
            hb = Heartbeat(a.error, a.state, 0, True)
            self._send(frame_id(a.node, Cmd.HEARTBEAT), encode_heartbeat(hb))

    def _estimate(self, i: int) -> None:
        a = self.axes[i]
        data = encode_estimates(self.plant.q[i] / _TURN, self.plant.dq[i] / _TURN)
        self._send(frame_id(a.node, Cmd.GET_ENCODER_ESTIMATES), data)

    def _apply(self) -> None:
        for i, a in enumerate(self.axes):
            self.plant.apply_joint(i, a.torque)

    # ------------------------------------------------------------------ time
    def _trip(self, a: Axis) -> None:
        a.error |= WATCHDOG_TIMER_EXPIRED
        a.state = AxisState.IDLE
        self.counters.watchdog_trips += 1

    def watchdogs(self) -> Iterable[tuple[float, Axis]]:
        return ((a.fed + self.watchdog_s, a) for a in self.axes
                if a.state == AxisState.CLOSED_LOOP_CONTROL)  # fmt: skip

    def expire(self, drive: Axis, deadline: float) -> None:
        self._trip(drive)
        self._apply()

    def inject_fault(self, joint: int, error: int) -> None:
        """An axis error as the firmware raises it: the axis drops to IDLE."""
        a = self.axes[joint]
        a.error |= error
        a.state = AxisState.IDLE
        self._apply()
        self._heartbeats()

    # ------------------------------------------------------------------ frames
    def boot(self) -> None:
        self._heartbeats()

    def from_host(self, msg: can.Message) -> bool:
        if msg.is_extended_id or msg.is_error_frame:
            return False
        node, cmd = split_id(msg.arbitration_id)
        return node in self._joint_of and (msg.is_remote_frame or cmd in HOST_CMDS)

    def handle(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame:
            self.counters.foreign_frames += 1
            return
        node, cmd = split_id(msg.arbitration_id)
        i = self._joint_of.get(node)
        if i is None:
            self.counters.foreign_frames += 1
            return
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        a = self.axes[i]
        try:
            if msg.is_remote_frame:
                if cmd == Cmd.GET_ENCODER_ESTIMATES:
                    if self.mode is TimeMode.LOCKSTEP and a.node == self._first:
                        if self._sampled:  # the host's poll: a period (the first: t = 0)
                            self.step_lockstep()
                            self._check_watchdogs()
                        self._sampled = True
                    self._estimate(i)
                return
            if cmd == Cmd.SET_INPUT_TORQUE:
                self._on_torque(a, decode_torque(msg.data))
            elif cmd == Cmd.SET_AXIS_STATE:
                self._on_state(a, decode_requested_state(msg.data))
            elif cmd == Cmd.SET_CONTROLLER_MODE:
                control, input_mode = decode_modes(msg.data)
                a.control, a.input_mode = ControlMode(control), InputMode(input_mode)
            elif cmd == Cmd.CLEAR_ERRORS:
                a.error = 0
                self._heartbeats()
            else:
                return  # another axis' message, or one this twin does not serve
        except (ProtocolError, ValueError):
            self.counters.bad_frames += 1
            return
        self._apply()

    def _on_torque(self, a: Axis, tau: float) -> None:
        a.input_torque = tau
        if a.state == AxisState.CLOSED_LOOP_CONTROL:
            a.fed = self.now()
            self.counters.torques += 1
        else:
            self.counters.ignored_torques += 1

    def _check_watchdogs(self) -> None:
        now = self.now()
        for a in self.axes:
            if a.state == AxisState.CLOSED_LOOP_CONTROL and now - a.fed > self.watchdog_s:
                self._trip(a)
                self._apply()

    def _on_state(self, a: Axis, requested: int) -> None:
        if requested == AxisState.CLOSED_LOOP_CONTROL:
            if a.error:
                self.counters.refused_states += 1
            else:
                a.state = AxisState.CLOSED_LOOP_CONTROL
                a.input_torque = 0.0
                a.fed = self.now()
        elif requested == AxisState.IDLE:
            a.state = AxisState.IDLE
        else:
            self.counters.refused_states += 1  # calibration and the rest: not simulated
        self._heartbeats()

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for a in self.axes:
                if a.state == AxisState.CLOSED_LOOP_CONTROL:
                    self._trip(a)
            self._apply()
        if self.mode is TimeMode.REALTIME:
            if not received:
                self.advance_realtime()
            self._check_watchdogs()
        if self.heartbeat_due(wall):
            self._heartbeats()

    def poll_s(self) -> float:
        return min(self.period_s, self.watchdog_s / 4)


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> OdriveNode:
    return OdriveNode.from_sim(ctx, bus, plant, lockstep, ctx.section)
