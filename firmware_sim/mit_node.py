"""Simulated MIT-protocol motors (T-Motor AK, CubeMars), as their firmware behaves.

What Ben Katz's ``motorcontrol`` firmware does (``main.cpp`` ``onMsgReceived``, the
commutation loop's CAN timeout), and so this twin:

* a frame on another id is not read; every frame on a motor's id is answered on the
  master id, in any mode (a frame with fewer than 8 bytes is refused and not answered:
  the firmware would read stale buffer bytes, the one place this twin is stricter);
* ``FF…FC`` enters motor mode, ``FF…FD`` rest mode (no torque), ``FF…FE`` makes the
  present position zero; a command is obeyed only in motor mode, otherwise ignored;
* in motor mode the torque is ``kp (p_des − p) + kd (v_des − v) + t_ff`` held between
  frames (lockstep: sampled at each frame, zero-order hold; the firmware updates it at
  its 40 kHz loop), limited to the motor's ``t_max`` and the actuator's bound;
* the CAN timeout: no frame for ``watchdog_timeout_s`` (the firmware's ``CAN_TIMEOUT``)
  zeroes kp, kd and t_ff; the motor stays in motor mode and the next command drives it
  again (nothing latches, nothing is reported: the protocol has no state to report).

With 8-byte replies (CubeMars) byte 6 is the temperature and byte 7 an error code; a
fault (:meth:`MitNode.inject_fault`) drops to rest mode and refuses motor mode while the
error stands. No frame clears it (CubeMars documents none): the condition must go
(``inject_fault(joint, 0)``; on a real motor, a power cycle).

Lockstep has no SYNC: each command (not a mode frame) addressed to the group's first
motor starts a period (the plant advances one ``period_s`` before it is obeyed), which is
one period per cycle of the host (:mod:`hil.drives.mit`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import can

from hil.errors import ProtocolError
from hil.plugins import DriveContext
from hil.protocols.mit import MODELS, SPECIAL, Codec, Command, MitConfig, Reply

from .bus_node import NodeTiming, TimeMode
from .commanded import CommandedNode, impedance

_ZERO_CMD = Command(0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class MitCounters:
    frames: int = 0
    commands: int = 0
    ignored_commands: int = 0  # a command outside motor mode
    bad_frames: int = 0
    foreign_frames: int = 0
    timeouts: int = 0
    send_errors: int = 0


class Motor:
    """One motor's firmware state."""

    def __init__(self, node: int, codec: Codec, bound: float) -> None:
        self.node = node
        self.codec = codec
        self.limit = min(codec.model.t_max, bound)
        self.motor_mode = False
        self.cmd = _ZERO_CMD
        self.zero = 0.0  # the encoder reading taken as zero by SET_ZERO
        self.last_rx = 0.0
        self.timed_out = False
        self.error = 0
        self.temperature = 30
        self.torque = 0.0  # what it applies now (N m at the motor)

    @property
    def state(self) -> str:
        """For reports: ERROR, REST, MOTOR_MODE, or TIMED_OUT (motor mode, torque cut)."""
        if self.error:
            return "ERROR"
        if not self.motor_mode:
            return "REST"
        return "TIMED_OUT" if self.timed_out else "MOTOR_MODE"

    def output(self, p: float, v: float) -> float:
        """The torque of the held command at position ``p``, velocity ``v``."""
        if not self.motor_mode:
            return 0.0
        c = self.cmd
        return impedance(c.kp, c.p, p, c.kd, c.v, v, c.t_ff, self.limit)


class MitNode(CommandedNode):
    def __init__(self, bus: can.BusABC, cfg: MitConfig, plant: Any, timing: NodeTiming) -> None:
        super().__init__(bus, plant, timing)
        self.cfg = cfg
        self.motors = [
            Motor(n, Codec(MODELS[m]), b)
            for n, m, b in zip(cfg.node_ids, cfg.models, plant.torque_bounds)
        ]
        self.drives = self.motors  # SimNodeLike
        self._joint_of = {m.node: i for i, m in enumerate(self.motors)}
        self._first = cfg.node_ids[0]
        self.counters = MitCounters()
        self._reply = can.Message(
            arbitration_id=cfg.master_id, is_extended_id=False, dlc=cfg.reply_bytes
        )

    # ------------------------------------------------------------------ plant
    def _p(self, i: int) -> float:
        return self.plant.q[i] - self.motors[i].zero

    def _apply(self) -> None:
        q, dq = self.plant.q, self.plant.dq
        for i, m in enumerate(self.motors):
            m.torque = m.output(q[i] - m.zero, dq[i])
            self.plant.apply_joint(i, m.torque)

    def _armed(self, m: Motor) -> bool:
        return m.motor_mode and not m.timed_out

    def _time_out(self, m: Motor) -> None:
        m.timed_out = True
        m.cmd = _ZERO_CMD
        self.counters.timeouts += 1

    # ------------------------------------------------------------------ frames
    def inject_fault(self, joint: int, code: int = 1) -> None:
        """A motor-internal fault (CubeMars error ``code``): rest mode, torque off; 0: the
        condition is gone."""
        m = self.motors[joint]
        m.error = code
        if code:
            m.motor_mode = False
            self._apply()

    def from_host(self, msg: can.Message) -> bool:
        own = msg.arbitration_id in self._joint_of
        return own and not (msg.is_extended_id or msg.is_error_frame)

    def handle(self, msg: can.Message) -> None:
        node = msg.arbitration_id
        if msg.is_extended_id or msg.is_error_frame or node not in self._joint_of:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame or len(msg.data) != 8:
            self.counters.bad_frames += 1
            return
        self.counters.frames += 1
        data = bytes(msg.data)
        special = SPECIAL.get(data)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        elif special is None and node == self._first:
            self.step_lockstep()
        i = self._joint_of[node]
        m = self.motors[i]
        m.last_rx = self.now()
        m.timed_out = False
        if special == "enter":
            if not m.error:
                m.motor_mode = True
        elif special == "exit":
            m.motor_mode = False
            m.cmd = _ZERO_CMD
        elif special == "zero":
            m.zero = self.plant.q[i]
        elif m.motor_mode:
            try:
                m.cmd = m.codec.decode_command(data)
            except ProtocolError:  # pragma: no cover - 8 bytes always decode
                self.counters.bad_frames += 1
            self.counters.commands += 1
        else:
            self.counters.ignored_commands += 1
        self._apply()
        self._answer(i)

    def _answer(self, i: int) -> None:
        m = self.motors[i]
        r = Reply(m.node, self._p(i), self.plant.dq[i], self.plant.tau[i], m.temperature, m.error)
        self._reply.data = bytearray(m.codec.encode_reply(r, self.cfg.reply_bytes))
        try:
            self.bus.send(self._reply, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> MitNode:
    """The simulated motors of one group; the CAN timeout is ``[sim] watchdog_timeout_s``."""
    return MitNode.from_sim(ctx, bus, plant, lockstep, ctx.section)
