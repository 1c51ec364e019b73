"""Simulated moteus servos (mjbots, CAN-FD register protocol), as strict as the firmware.

What the firmware does (mjlib ``multiplex/micro_server.cc`` ``ProcessFrame``,
``ProcessSubframeWrite``/``Read``; moteus ``fw/moteus_controller.cc`` ``Write``/``Read``,
``docs/protocol/can.md``, ``docs/protocol/registers.md``, ``docs/reference/configuration.md``),
and so this twin:

* a frame is for the servo whose id is its destination (7 LSBs); subframes are obeyed in
  order; a subframe cut short, or of a type the servo does not serve, ends the frame
  there (what came before it stands, as in the firmware); NOP is skipped;
* a write to a register the servo does not know is a write error 1, to a read-only one
  error 2, a read of an unknown one a read error 1 (0x30/0x31 in the reply); this twin
  knows only the registers the profile uses (mode, position, velocity, torque, voltage,
  temperature, fault; 0x020-0x025, 0x027), stricter than the firmware's ~150;
* a command is the mode write (0x000) and what follows it: a new mode starts from the
  defaults (kp scale 1, kd scale 1, no torque limit, position and feed-forward 0), so
  writes before it are not a command; mode 0 (stopped) clears a fault; position mode
  (10) applies ``τ = kp_scale·kp·(p_c − p) + kd_scale·kd·(v_cmd − v) + τ_ff``, limited to
  the command's maximum torque and the actuator's bound, with kp = 4 N m/rev and
  kd = 0.05 N m s/rev (``servo.pid_position`` defaults, ``fw/bldc_servo_structs.h``);
  the control position ``p_c`` is the command's position, advancing at its velocity
  (``fw/bldc_servo_position.h`` ``UpdateCommand``, as registers.md states it); a NaN
  position keeps it, or starts it at the measured position on entering position mode,
  and a NaN velocity is 0 (registers.md 0x020, 0x021: what mjbots' ``moteus`` client
  sends when a position is left out); the torque is held between the host's frames;
  modes the profile never sends (PWM, voltage, current, …) are not simulated and ignored;
* from fault (1) or timeout (11) only a stop leaves (a position command is ignored);
* the watchdog: a position command not followed by another within
  ``servo.default_timeout_s`` (``[sim] watchdog_timeout_s``) latches timeout mode 11;
  the twin takes ``servo.timeout_mode = 0`` (stopped: no torque), which the profile's
  commissioning asks for;
* a reply only when the id's reply bit (0x8000) is set: the answers to the frame's reads
  and its write errors, from ``servo << 8 | source``, padded with NOP to a CAN-FD length.

A fault (:meth:`MoteusNode.inject_fault`, a code of registers.md, e.g. 38 over
temperature) puts the servo in mode 1 with torque off; while the condition stands a
position command after a stop faults it again (enable refused); ``inject_fault(j, 0)``
is the condition gone.

The reads of a frame are answered as the firmware answers them, while the frame is
parsed: before its command takes effect (``moteus_controller.cc`` applies the command in
``Poll`` after the frame), so the reply to the command that enters position mode still
reports the mode before it.

Lockstep has no SYNC: each position command to the group's first servo while it is in
position mode (the host's cycle), and each query-only frame to it while it is not (the
dry run's poll), starts a period: the plant advances one ``period_s`` before the frame
is obeyed. Start-up's stop, the command entering position mode and the query confirming
it all sample the same instant.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from hil.errors import ProtocolError
from hil.plugins import DriveContext
from hil.protocols.moteus import (
    NOT_WRITEABLE,
    READ_ERROR,
    UNKNOWN_REGISTER,
    WRITE_ERROR,
    Mode,
    MoteusConfig,
    Reg,
    encode_value,
    pad,
    parse,
    scaled,
    split_id,
    subframe_head,
    varuint,
)

from .bus_node import BusNode, NodeTiming, TimeMode

_TURN = 2.0 * math.pi
KP = 4.0  # N m / rev
KD = 0.05  # N m s / rev
_READABLE = (Reg.MODE, Reg.POSITION, Reg.VELOCITY, Reg.TORQUE, Reg.VOLTAGE,
             Reg.TEMPERATURE, Reg.FAULT)  # fmt: skip
_COMMAND: dict[int, str] = {
    Reg.COMMAND_POSITION: "position",
    Reg.COMMAND_VELOCITY: "velocity",
    Reg.COMMAND_FEEDFORWARD_TORQUE: "ff",
    Reg.COMMAND_KP_SCALE: "kp_scale",
    Reg.COMMAND_KD_SCALE: "kd_scale",
    Reg.COMMAND_MAX_TORQUE: "max_torque",
    Reg.COMMAND_TIMEOUT: "timeout",
}
_NUM_MODES = 16


@dataclass
class MoteusCounters:
    frames: int = 0
    commands: int = 0
    ignored_commands: int = 0  # a position command in fault or timeout, an unsimulated mode
    malformed: int = 0  # frames whose parse ended at a bad subframe
    write_errors: int = 0
    read_errors: int = 0
    foreign_frames: int = 0
    timeouts: int = 0
    send_errors: int = 0


@dataclass
class Command:
    """A position-mode command as the firmware holds it (registers.md's defaults)."""

    position: float = 0.0
    velocity: float = 0.0
    ff: float = 0.0
    kp_scale: float = 1.0
    kd_scale: float = 1.0
    max_torque: float = math.nan
    timeout: float = 0.0  # 0: servo.default_timeout_s; NaN: none


@dataclass
class Servo:
    node: int
    bound: float
    mode: int = Mode.STOPPED
    fault: int = 0
    condition: int = 0  # an injected fault cause that stands
    cmd: Command = field(default_factory=Command)
    last_cmd: float = 0.0
    temperature: float = 30.0
    voltage: float = 24.0
    torque: float = 0.0  # applied, N m
    control: float = math.nan  # the control position (rev) when last set, and when
    control_t: float = 0.0  # (it then advances at the commanded velocity)

    @property
    def state(self) -> str:
        """The mode by name (``hil sim``'s final report)."""
        return Mode(self.mode).name if self.mode in Mode._value2member_map_ else str(self.mode)

    def control_position(self, now: float) -> float:
        """Where position mode holds the servo at ``now`` (rev)."""
        return self.control + self.cmd.velocity * (now - self.control_t)

    def take(self, cmd: Command, p_rev: float, now: float) -> None:
        """A position command, as ``BldcServoPosition::UpdateCommand`` takes it: a
        position sets the control position; NaN (or the most negative integer) keeps it,
        or, entering position mode, starts it at the measured position (registers.md
        0x020: "use the current position value"); a NaN velocity is 0 (0x021)."""
        held = self.control_position(now) if self.mode == Mode.POSITION else math.nan
        if math.isnan(cmd.velocity):
            cmd.velocity = 0.0
        if not math.isnan(cmd.position):
            held = cmd.position
        self.control, self.control_t = (p_rev if math.isnan(held) else held), now
        self.mode, self.cmd, self.last_cmd = Mode.POSITION, cmd, now

    def compute(self, p_rev: float, v_rev: float, now: float) -> float:
        if self.mode != Mode.POSITION:
            return 0.0
        c = self.cmd
        kp = c.kp_scale * KP
        kd = min(c.kd_scale, c.kp_scale) * KD  # "limited to be no more than the kp scale"
        t = c.ff
        if kp:
            t += kp * (self.control_position(now) - p_rev)
        if kd:
            t += kd * (c.velocity - v_rev)
        lim = self.bound if math.isnan(c.max_torque) else min(abs(c.max_torque), self.bound)
        return lim if t > lim else (-lim if t < -lim else t)


class MoteusNode(BusNode):
    def __init__(self, bus: can.BusABC, cfg: MoteusConfig, plant: Any, timing: NodeTiming) -> None:
        super().__init__(bus, plant, timing)
        self.cfg = cfg
        self.servos = [Servo(n, b) for n, b in zip(cfg.node_ids, plant.torque_bounds)]
        self.drives = self.servos  # SimNodeLike
        self._joint_of = {s.node: i for i, s in enumerate(self.servos)}
        self._first = cfg.node_ids[0]
        self.counters = MoteusCounters()

    # ------------------------------------------------------------------ plant
    def _apply(self) -> None:
        q, dq, now = self.plant.q, self.plant.dq, self.now()
        for i, s in enumerate(self.servos):
            s.torque = s.compute(q[i] / _TURN, dq[i] / _TURN, now)
            self.plant.apply_joint(i, s.torque)

    def _deadline(self, s: Servo) -> float:
        t = s.cmd.timeout
        return s.last_cmd + (self.watchdog_s if t == 0 else t)  # NaN: never

    def watchdogs(self) -> Iterable[tuple[float, Servo]]:
        return ((self._deadline(s), s) for s in self.servos if s.mode == Mode.POSITION)

    def expire(self, drive: Servo, deadline: float) -> None:
        self._time_out(drive)
        self._apply()

    def _time_out(self, s: Servo) -> None:
        s.mode = Mode.TIMEOUT
        self.counters.timeouts += 1

    # ------------------------------------------------------------------ faults
    def inject_fault(self, joint: int, code: int = 38) -> None:
        """A servo fault (registers.md 0x00f code; 38 over temperature): mode 1, no
        torque; 0: the cause is gone (the servo stays in fault until a stop)."""
        s = self.servos[joint]
        s.condition = code
        if code:
            s.mode, s.fault = Mode.FAULT, code
            self._apply()

    # ------------------------------------------------------------------ frames
    def boot(self) -> None:
        for s in self.servos:
            s.last_cmd = self.now()

    def from_host(self, msg: can.Message) -> bool:
        src, dst, _ = split_id(msg.arbitration_id)
        return (
            src == self.cfg.source_id and dst in self._joint_of and not msg.arbitration_id >> 16
            and not (msg.is_error_frame or msg.is_remote_frame)
        )  # fmt: skip

    def handle(self, msg: can.Message) -> None:
        src, dst, want_reply = split_id(msg.arbitration_id)
        i = self._joint_of.get(dst)
        if i is None or msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id >> 16:
            self.counters.foreign_frames += 1  # another servo's, a reply, another prefix
            return
        self.counters.frames += 1
        s = self.servos[i]
        try:
            subframes = parse(msg.data)
            complete = True
        except ProtocolError as exc:
            subframes = exc.args[1]
            complete = False
            self.counters.malformed += 1
        new_mode = next((v for k, r, _, v in subframes if k == "write" and r == Reg.MODE), None)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        elif dst == self._first and (
            (new_mode == Mode.POSITION and s.mode == Mode.POSITION)
            or (new_mode is None and s.mode != Mode.POSITION and complete
                and any(k == "read" for k, *_ in subframes))
        ):  # fmt: skip
            self.step_lockstep()
            self._check_watchdogs()
        response = bytearray()
        command: Command | None = None
        mode_value = 0
        for kind, reg, typ, value in subframes:
            if kind in ("reply", "write_error", "read_error"):  # a servo's subframes: the
                self.counters.malformed += 1  # server's parser stops at them (unknown type)
                break
            if kind == "write":
                err = self._write(reg, typ, value)
                if err == 0 and reg == Reg.MODE:
                    command, mode_value = Command(), int(value)
                elif err == 0 and command is not None and reg in _COMMAND:
                    setattr(command, _COMMAND[reg], scaled(reg, typ, value))
                elif err:
                    self.counters.write_errors += 1
                    response += bytes((WRITE_ERROR,)) + varuint(reg) + varuint(err)
            elif kind == "read" and want_reply:
                response += self._read(i, reg, typ, int(value))
        if command is not None:
            self._command(s, mode_value, command)
        self._apply()
        if want_reply:
            self._send(msg, s.node, src, bytes(response))

    def _write(self, reg: int, typ: int, value: float) -> int:
        if reg == Reg.MODE:
            v = scaled(reg, typ, value)
            return 0 if not math.isnan(v) and 0 <= v < _NUM_MODES else UNKNOWN_REGISTER
        if reg in _COMMAND:
            return 0
        return NOT_WRITEABLE if reg in _READABLE else UNKNOWN_REGISTER

    def _read(self, i: int, reg: int, typ: int, count: int) -> bytes:
        s = self.servos[i]
        out = bytearray(subframe_head(0x20, typ, count, reg))
        for r in range(reg, reg + count):
            if r not in _READABLE:  # the firmware drops the subframe for the error
                self.counters.read_errors += 1
                return bytes((READ_ERROR,)) + varuint(r) + varuint(UNKNOWN_REGISTER)
            out += encode_value(r, typ, self._value(i, s, r))
        return bytes(out)

    def _value(self, i: int, s: Servo, reg: int) -> float:
        if reg == Reg.MODE:
            return s.mode
        if reg == Reg.POSITION:
            return self.plant.q[i] / _TURN
        if reg == Reg.VELOCITY:
            return self.plant.dq[i] / _TURN
        if reg == Reg.TORQUE:
            return self.plant.tau[i]
        if reg == Reg.VOLTAGE:
            return s.voltage
        if reg == Reg.TEMPERATURE:
            return s.temperature
        return s.fault if s.mode == Mode.FAULT else 0

    def _command(self, s: Servo, mode: int, cmd: Command) -> None:
        if mode == Mode.STOPPED:
            s.mode, s.fault = Mode.STOPPED, 0
        elif mode == Mode.POSITION:
            if s.mode in (Mode.FAULT, Mode.TIMEOUT):
                self.counters.ignored_commands += 1
            elif s.condition:
                s.mode, s.fault = Mode.FAULT, s.condition
            else:
                s.take(cmd, self.plant.q[self._joint_of[s.node]] / _TURN, self.now())
                self.counters.commands += 1
        else:
            self.counters.ignored_commands += 1

    def _send(self, rx: can.Message, node: int, dest: int, data: bytes) -> None:
        arb = node << 8 | dest
        msg = can.Message(
            arbitration_id=arb, is_extended_id=arb > 0x7FF, data=pad(data), is_fd=True,
            bitrate_switch=rx.bitrate_switch,
        )  # fmt: skip
        try:
            self.bus.send(msg, timeout=0.01)
        except can.CanError:
            self.counters.send_errors += 1

    def _check_watchdogs(self) -> None:
        now = self.now()
        for s in self.servos:
            if s.mode == Mode.POSITION and self._deadline(s) < now:
                self._time_out(s)

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for s in self.servos:
                if s.mode == Mode.POSITION:
                    self._time_out(s)
            self._apply()
        if self.mode is TimeMode.REALTIME and not received:
            self.advance_realtime()

    def poll_s(self) -> float:
        return min(0.05, self.watchdog_s / 4)


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> MoteusNode:
    """The simulated servos of one group; ``servo.default_timeout_s`` is ``[sim]
    watchdog_timeout_s``."""
    return MoteusNode.from_sim(ctx, bus, plant, lockstep, ctx.section)
