"""Simulated Robstride motors (RS01–RS04, private protocol), as strict as their firmware.

What the manual's protocol chapter says a motor does (:mod:`hil.protocols.robstride`),
and so this twin:

* only 29-bit frames addressed to one of its motors are read; a standard-id frame, a
  remote frame or one with other than 8 data bytes is refused and not answered (counted);
* type 3 enables (run mode) unless a fault stands (then it stays in reset mode and
  answers with its fault bits: enable refused); type 4 stops (reset mode, no torque), data
  byte 0 = 1 also clears the latched faults; type 6 with byte 0 = 1 makes the present
  angle the mechanical zero (refused in run mode); type 0 answers the device id on
  target 0xFE; types 1, 3, 4, 6 are answered with a feedback frame (type 2) to the host
  id the mode frames carry;
* type 1 (operation control) is obeyed only in run mode:
  ``τ = kp (p_des − p) + kd (v_des − v) + t_ff`` held between frames (lockstep:
  zero-order hold), limited to the model's range and the actuator's bound;
* a fault (:meth:`RobstrideNode.inject_fault`, or a temperature above
  ``fault_temp_c``) drops to reset mode, sets its bits in every feedback and sends one
  type-21 fault frame;
* the CAN timeout: the manual's parameter ``canTimeout`` (0x7028, in 1/20000 s, 0 = off,
  the factory default). The manual does not say what the motor does on expiry; this
  twin drops to reset mode (torque off, as a stop frame does), which the host sees in the
  next feedback as a motor that left run mode. Its value is ``[sim] watchdog_timeout_s``.

Lockstep has no SYNC: each operation-control frame to the group's first motor starts a
period (as :mod:`firmware_sim.mit_node`); stop frames (the dry run's polls) do not, so a
dry run in lockstep holds the arm where it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import can

from hil.plugins import DriveContext
from hil.protocols.robstride import (
    CONTROL,
    ENABLE,
    FAULT_OVER_TEMPERATURE,
    GET_ID,
    MODE_RESET,
    MODE_RUN,
    MODELS,
    MODES,
    SET_ZERO,
    STOP,
    Codec,
    Command,
    Feedback,
    RobstrideConfig,
    encode_fault_frame,
    make_id,
    split_id,
)

from .bus_node import NodeTiming, TimeMode
from .commanded import CommandedNode, impedance

_ZERO_CMD = Command(0.0, 0.0, 0.0, 0.0, 0.0)
_HOST_KINDS = (CONTROL, ENABLE, STOP, SET_ZERO, GET_ID)  # what a motor obeys: the host's
#: The fault word bit of a type-21 frame for each feedback fault bit it stands for.
_WORD_OF_BIT = {0: 1 << 2, 1: 1 << 1, 2: 1 << 0, 3: 1 << 7, 4: 1 << 14, 5: 1 << 7}


@dataclass
class RobstrideCounters:
    frames: int = 0
    commands: int = 0
    ignored_commands: int = 0  # operation control outside run mode
    refused_enables: int = 0
    bad_frames: int = 0  # ours, but remote, a wrong length or an unknown type
    foreign_frames: int = 0  # standard ids, other targets
    timeouts: int = 0
    send_errors: int = 0


class Motor:
    def __init__(self, node: int, codec: Codec, bound: float, host: int) -> None:
        self.node = node
        self.codec = codec
        self.limit = min(codec.model.t_max, bound)
        self.host = host
        self.mode = MODE_RESET
        self.cmd = _ZERO_CMD
        self.zero = 0.0
        self.faults = 0
        self.temp_c = 30.0
        self.last_rx = 0.0
        self.timed_out = False
        self.torque = 0.0  # what it applies now (N m at the motor)

    @property
    def state(self) -> str:
        """For reports (``hil sim``): FAULT, TIMED_OUT (its CAN timeout dropped it to
        reset), else the mode: RESET, CALIBRATION or RUN."""
        if self.faults:
            return "FAULT"
        return "TIMED_OUT" if self.timed_out else MODES[self.mode].upper()

    def output(self, p: float, v: float) -> float:
        if self.mode != MODE_RUN:
            return 0.0
        c = self.cmd
        return impedance(c.kp, c.p, p, c.kd, c.v, v, c.t, self.limit)


class RobstrideNode(CommandedNode):
    def __init__(
        self,
        bus: can.BusABC,
        cfg: RobstrideConfig,
        plant: Any,
        timing: NodeTiming,
        fault_temp_c: float = 145.0,
    ) -> None:
        super().__init__(bus, plant, timing)
        self.cfg = cfg
        self.fault_temp_c = fault_temp_c
        self.motors = [
            Motor(n, Codec(MODELS[m]), b, cfg.host_id)
            for n, m, b in zip(cfg.node_ids, cfg.models, plant.torque_bounds)
        ]
        self.drives = self.motors  # SimNodeLike
        self._joint_of = {m.node: i for i, m in enumerate(self.motors)}
        self._first = cfg.node_ids[0]
        self.counters = RobstrideCounters()
        self._out = can.Message(is_extended_id=True, dlc=8)

    # ------------------------------------------------------------------ plant
    def _apply(self) -> None:
        q, dq = self.plant.q, self.plant.dq
        for i, m in enumerate(self.motors):
            m.torque = m.output(q[i] - m.zero, dq[i])
            self.plant.apply_joint(i, m.torque)

    def _armed(self, m: Motor) -> bool:
        return m.mode == MODE_RUN and not m.timed_out

    def _time_out(self, m: Motor) -> None:
        m.timed_out = True
        m.mode = MODE_RESET
        m.cmd = _ZERO_CMD
        self.counters.timeouts += 1

    # ------------------------------------------------------------------ faults
    def inject_fault(self, joint: int, bits: int) -> None:
        """A motor fault (feedback fault ``bits``, :data:`FAULT_BITS`): reset mode, torque
        off, a type-21 frame; it stays latched until a stop frame clears it."""
        m = self.motors[joint]
        m.faults |= bits
        m.mode = MODE_RESET
        m.cmd = _ZERO_CMD
        self._apply()
        word = 0
        for b, w in _WORD_OF_BIT.items():
            if bits >> b & 1:
                word |= w
        self._send(*encode_fault_frame(m.node, m.host, word, 0))

    def set_temperature(self, joint: int, temp_c: float) -> None:
        """The motor's temperature; above ``fault_temp_c`` it faults (over-temperature)."""
        self.motors[joint].temp_c = temp_c
        if temp_c > self.fault_temp_c:
            self.inject_fault(joint, FAULT_OVER_TEMPERATURE)

    # ------------------------------------------------------------------ frames
    def from_host(self, msg: can.Message) -> bool:
        if msg.is_error_frame or not msg.is_extended_id:
            return False
        kind, _, target = split_id(msg.arbitration_id)
        return target in self._joint_of and kind in _HOST_KINDS

    def handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or not msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        kind, area2, target = split_id(msg.arbitration_id)
        i = self._joint_of.get(target)
        if i is None:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame or len(msg.data) != 8:
            self.counters.bad_frames += 1
            return
        if kind not in _HOST_KINDS:
            self.counters.bad_frames += 1
            return
        self.counters.frames += 1
        data = bytes(msg.data)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        elif kind == CONTROL and target == self._first:
            self.step_lockstep()
        m = self.motors[i]
        m.last_rx = self.now()
        m.timed_out = False
        if kind == GET_ID:
            self._send(make_id(GET_ID, m.node, 0xFE), bytes(range(0x10, 0x18)))
            return
        if kind == CONTROL:
            if m.mode == MODE_RUN:
                m.cmd = m.codec.decode_command(msg.arbitration_id, data)
                self.counters.commands += 1
            else:
                self.counters.ignored_commands += 1
        else:
            m.host = area2 & 0xFF
            if kind == ENABLE:
                if m.faults:
                    self.counters.refused_enables += 1
                else:
                    m.mode = MODE_RUN
            elif kind == STOP:
                m.mode = MODE_RESET
                m.cmd = _ZERO_CMD
                if data[0] == 1:
                    m.faults = 0
                    if m.temp_c > self.fault_temp_c:  # the condition stands: again
                        m.faults = FAULT_OVER_TEMPERATURE
            elif data[0] == 1 and m.mode != MODE_RUN:  # SET_ZERO
                m.zero = self.plant.q[i]
        self._apply()
        self._answer(i)

    def _answer(self, i: int) -> None:
        m = self.motors[i]
        fb = Feedback(
            m.node,
            m.host,
            m.mode,
            m.faults,
            self.plant.q[i] - m.zero,
            self.plant.dq[i],
            self.plant.tau[i],
            m.temp_c,
        )
        self._send(*m.codec.encode_feedback(fb))

    def _send(self, arb: int, data: bytes) -> None:
        self._out.arbitration_id = arb
        self._out.data = bytearray(data)
        try:
            self.bus.send(self._out, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> RobstrideNode:
    """The simulated motors of one group; the CAN timeout is ``[sim] watchdog_timeout_s``."""
    return RobstrideNode.from_sim(ctx, bus, plant, lockstep, ctx.section)
