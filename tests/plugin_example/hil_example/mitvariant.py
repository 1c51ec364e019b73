"""An example request/response drive profile: an MIT-style torque motor with its own frames.

A made-up variant of the MIT mini-cheetah protocol, of the kind clones ship: every motor
answers each frame of ours with what it measured as the frame arrived, but it has mode
frames of its own and answers on an id of its own (``reply_base + node``) instead of the
common master id. It exercises the plug-in API's request/response base
(:class:`hil.extend.RequestIO`) and a twin built on :class:`firmware_sim.extend.BusNode`;
with its CAN ids and frame layouts declared (:func:`can_ids`, :func:`layouts`), it gets
the id-clash check, fault injection by role and ``hil dbc`` with no code of its own. All
frames are 8 bytes, 11-bit ids:

==========  ==================  ===========================================================
frame       id                  data (little-endian)
==========  ==================  ===========================================================
COMMAND     node                ``<h`` torque (``torque_lsb`` N m), 6 zero bytes
ENABLE      node                ``FF FF FF FF FF FF FF F0``
REST        node                ``FF FF FF FF FF FF FF F1`` (torque off; answered as any)
RESET       node                ``FF FF FF FF FF FF FF F2`` (clears a timeout)
REPLY       reply_base + node   ``<ihBB`` position (1e-5 rad), velocity (1e-3 rad/s),
                                state (0 rest, 1 enabled, 2 timed out), the frame answered
==========  ==================  ===========================================================

A motor enabled and not commanded for ``watchdog_s`` turns its torque off and reports
state 2 until RESET.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import can

from firmware_sim.extend import BusNode, NodeTiming, TimeMode
from hil.extend import (
    HOST,
    REQUEST_RESPONSE,
    CanId,
    DriveContext,
    DriveProfile,
    DriveState,
    FrameLayout,
    ProtocolError,
    RequestIO,
    SignalLayout,
    check_torque_range,
    require,
)
from hil.extend import BusNode as Node

ENABLE = b"\xff" * 7 + b"\xf0"
REST = b"\xff" * 7 + b"\xf1"
RESET = b"\xff" * 7 + b"\xf2"
COMMAND, ENABLED, RESTED, RESETTING = range(4)  # what a reply answers
_MODE = {ENABLE: ENABLED, REST: RESTED, RESET: RESETTING}
_CMD = struct.Struct("<h6x")
_REPLY = struct.Struct("<ihBB")
_STATE = {0: DriveState.DISABLED, 1: DriveState.ENABLED, 2: DriveState.TIMEOUT}
POS_LSB, VEL_LSB = 1e-5, 1e-3
TORQUE_MAX_RAW = 32767


@dataclass(frozen=True)
class MitVariantConfig:
    """The ``[mitvariant]`` table; joint ``i`` is motor ``node_ids[i]``."""

    node_ids: tuple[int, ...] = (1, 2)
    reply_base: int = 0x7C0
    torque_lsb: float = 0.01

    def __post_init__(self) -> None:
        require(len(self.node_ids) > 0, "node_ids must name at least one motor")
        require(
            all(1 <= n <= 0x3F for n in self.node_ids)
            and len(set(self.node_ids)) == len(self.node_ids),
            f"node_ids must be unique motor ids in 1..63, got {list(self.node_ids)}",
        )
        require(
            self.reply_base >= 0 and self.reply_base + max(self.node_ids) <= 0x7FF,
            "reply_base + every node id must be an 11-bit CAN id",
        )
        require(math.isfinite(self.torque_lsb) and self.torque_lsb > 0, "torque_lsb must be > 0")


def encode_command(tau: float, lsb: float) -> bytes:
    """Rounded toward zero: a motor never gets more than was asked."""
    raw = max(-TORQUE_MAX_RAW, min(TORQUE_MAX_RAW, int(tau / lsb)))
    return _CMD.pack(raw)


def decode_command(data: bytes | bytearray, lsb: float) -> float:
    if len(data) != _CMD.size:
        raise ProtocolError(f"COMMAND: expected 8 bytes, got {len(data)}")
    return _CMD.unpack(data)[0] * lsb


def encode_reply(q: float, dq: float, state: int, answered: int) -> bytes:
    raw_v = max(-32768, min(32767, round(dq / VEL_LSB)))
    return _REPLY.pack(round(q / POS_LSB), raw_v, state, answered)


def decode_reply(data: bytes | bytearray) -> tuple[float, float, int, int]:
    if len(data) != _REPLY.size:
        raise ProtocolError(f"REPLY: expected 8 bytes, got {len(data)}")
    p, v, state, answered = _REPLY.unpack(data)
    if state not in _STATE:
        raise ProtocolError(f"REPLY: state {state} is no motor state")
    return p * POS_LSB, v * VEL_LSB, state, answered


# --------------------------------------------------------------------------- host side


class MitVariantIO(RequestIO[bytes]):
    """The host's side: a command to each motor, each reply the next cycle's position."""

    unit, reply_name, enabled_mode = "motor", "reply", "torque mode"
    rest_frame, enable_frame, reset_frame = REST, ENABLE, RESET
    hint = "is each motor powered, on this bus, answering on {cfg.reply_base:#x} + its id?"

    def __init__(self, bus: can.BusABC, cfg: MitVariantConfig, joints: Sequence[int] | None = None):
        super().__init__(bus, len(cfg.node_ids), joints)
        self.cfg = cfg
        self.nodes = cfg.node_ids
        self._joint_of_reply = {cfg.reply_base + n: j for j, n in enumerate(self.nodes)}
        self._commands = set(self.nodes)
        self._velocity = [0.0] * self.n
        self.dq = self._velocity
        self._held = [encode_command(0.0, cfg.torque_lsb)] * self.n
        self._msgs = [
            can.Message(arbitration_id=n, is_extended_id=False, dlc=8) for n in self.nodes
        ]

    def _frame(self, j: int, data: bytes, kind: int) -> None:
        m = self._msgs[j]
        m.data = bytearray(data)
        self.requested(j, kind, supersede=kind == COMMAND)
        self.send(m)

    def to_every_drive(self, frame: bytes) -> None:
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, frame, _MODE[frame])

    def send_torque_frames(self, tau: Sequence[float]) -> None:
        self.frames_sent()
        for j in range(self.n):
            self._held[j] = encode_command(tau[j], self.cfg.torque_lsb)
            self._frame(j, self._held[j], COMMAND)

    def poll(self) -> None:
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, self._held[j], COMMAND)

    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        if msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        if msg.arbitration_id in self._commands:
            self.foreign_master(msg, f"command to motor {msg.arbitration_id}")
            return
        j = self._joint_of_reply.get(msg.arbitration_id)
        if j is None:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame:
            self.foreign_master(msg, "reply")
            return
        try:
            q, dq, state, answered = decode_reply(msg.data)
        except ProtocolError as exc:
            self.counters.bad_frames += 1
            self.event("warning", "bad_frame", f"{self.label(j)}: {exc}")
            return
        if self.paired(j, (q, dq, state, answered)) is None:
            return
        self.report_drive_state(j, self.nodes[j], _STATE[state], 0)
        self._velocity[j] = dq
        self.take_position(j, q)

    def state_text(self, j: int) -> str:
        return self.drive_state[j].name


# --------------------------------------------------------------------------- simulated twin


@dataclass
class _Motor:
    node: int
    t_max: float
    state: int = 0
    torque: float = 0.0
    last_rx: float = 0.0


class MitVariantNode(BusNode):
    """The motors of one group: torque only while enabled, bounded by ``T_i``, off when
    the watchdog expires (state 2 until RESET); each frame answered with the position
    sampled as it arrived. Lockstep time advances a period per command to the first motor."""

    def __init__(self, bus: can.BusABC, cfg: MitVariantConfig, plant: Any, timing: NodeTiming):
        super().__init__(bus, plant, timing)
        self.cfg = cfg
        self.motors = [_Motor(n, t) for n, t in zip(cfg.node_ids, plant.torque_bounds)]
        self._index = {n: j for j, n in enumerate(cfg.node_ids)}
        self._reply = [
            can.Message(arbitration_id=cfg.reply_base + n, is_extended_id=False, dlc=8)
            for n in cfg.node_ids
        ]
        self.bad_frames = 0

    def boot(self) -> None:
        """No heartbeat: the motors speak when spoken to."""

    def watchdogs(self) -> list[tuple[float, _Motor]]:
        return [(m.last_rx + self.watchdog_s, m) for m in self.motors if m.state == 1]

    def expire(self, drive: _Motor, deadline: float) -> None:
        drive.state, drive.torque = 2, 0.0
        self.plant.apply_joint(self._index[drive.node], 0.0)

    def from_host(self, msg: can.Message) -> bool:
        return not msg.is_extended_id and msg.arbitration_id in self._index

    def handle(self, msg: can.Message) -> None:
        j = self._index.get(msg.arbitration_id)
        if j is None or msg.is_extended_id or msg.is_remote_frame:
            return
        data, m = bytes(msg.data), self.motors[j]
        mode = _MODE.get(data)
        if self.mode is TimeMode.REALTIME:
            self.advance_realtime()
        elif mode is None and j == 0:
            self.step_lockstep()
        m.last_rx = self.now()
        if mode == ENABLED and m.state == 0:
            m.state = 1
        elif mode in (RESTED, RESETTING):
            m.state, m.torque = 0, 0.0
        elif mode is None:
            try:
                tau = decode_command(data, self.cfg.torque_lsb)
            except ProtocolError:
                self.bad_frames += 1
                return
            m.torque = max(-m.t_max, min(m.t_max, tau)) if m.state == 1 else 0.0
        self.plant.apply_joint(j, m.torque)
        reply = self._reply[j]
        reply.data = bytearray(
            encode_reply(
                self.plant.q[j], self.plant.dq[j], m.state, COMMAND if mode is None else mode
            )
        )
        try:
            self.bus.send(reply, timeout=0.01)
        except can.CanError:
            self.bad_frames += 1

    def timers(self, wall: float, received: bool) -> None:
        if self.host_silent(wall, received):
            for m in self.motors:
                if m.state == 1:
                    self.expire(m, self.now())
        elif self.mode is TimeMode.REALTIME and not received:
            self.advance_realtime()

    def poll_s(self) -> float:
        return min(0.05, self.watchdog_s / 4)


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> MitVariantIO:
    return MitVariantIO(bus, ctx.section, ctx.joints)


def make_node(ctx: DriveContext, bus: can.BusABC, plant: Any, lockstep: bool) -> MitVariantNode:
    return MitVariantNode.from_sim(ctx, bus, plant, lockstep, ctx.section)


def check(ctx: DriveContext) -> None:
    n = len(ctx.joints)
    lsb = ctx.section.torque_lsb
    what = [f"mitvariant.torque_lsb = {lsb:g} N m"] * n
    check_torque_range(ctx.cfg.path, ctx.tau_max, [lsb] * n, what, TORQUE_MAX_RAW)


def can_ids(ctx: DriveContext) -> list[CanId]:
    """Each motor's command id and its reply id, with their roles."""
    cfg = ctx.section
    out = []
    for n in cfg.node_ids:
        out.append(CanId(n, f"the mitvariant command to motor {n}", role="torque"))
        out.append(CanId(cfg.reply_base + n, f"mitvariant motor {n}'s replies", role="state"))
    return out


_ANSWERED = {COMMAND: "COMMAND", ENABLED: "ENABLE", RESTED: "REST", RESETTING: "RESET"}


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """Each motor's COMMAND and REPLY for ``hil dbc`` (the mode frames share the command's id:
    they decode as a torque of -1 LSB, as any tool reading the id alone would)."""
    cfg, out = ctx.section, []
    for n, j in zip(cfg.node_ids, ctx.joints):
        motor = Node(f"MOTOR_{n}", f"mitvariant motor {n}, joint {j + 1}")
        torque = SignalLayout("Torque", 0, 16, signed=True, scale=cfg.torque_lsb, unit="N m")
        out.append(FrameLayout(f"COMMAND_{n}", n, 8, (torque,), (HOST,), (motor,)))
        reply = (
            SignalLayout("Position", 0, 32, signed=True, scale=POS_LSB, unit="rad"),
            SignalLayout("Velocity", 32, 16, signed=True, scale=VEL_LSB, unit="rad/s"),
            SignalLayout("State", 48, 8, choices={0: "REST", 1: "ENABLED", 2: "TIMED_OUT"}),
            SignalLayout(
                "Answered", 56, 8, choices={0: "COMMAND", 1: "ENABLE", 2: "REST", 3: "RESET"}
            ),
        )
        out.append(FrameLayout(f"REPLY_{n}", cfg.reply_base + n, 8, reply, (motor,), (HOST,)))
    return out


PROFILE = DriveProfile(
    "mitvariant",
    "mitvariant",
    MitVariantConfig,
    make_io,
    make_node,
    "an example: an MIT-style request/response motor with its own frames (tests/plugin_example)",
    check=check,
    measures=lambda ctx: ("dq",),
    timing=REQUEST_RESPONSE,
    can_ids=can_ids,
    layouts=layouts,
)
