"""The MIT-protocol drive profile (T-Motor AK, CubeMars): frames in :mod:`hil.protocols.mit`.

The protocol has no SYNC: a motor answers each frame on its id with one reply measured
when the frame arrives. The cycle, one command per motor per cycle:

* cycle k's ``send_torques`` sends command k (torque only, kp = kd = 0); each motor
  applies it and answers with its position at that instant;
* cycle k+1's ``collect`` takes those replies: the position the controller uses at
  cycle k+1 is the reply to command k, sampled one period before cycle k+1 starts.

So the sampling instant is one period earlier than on a SYNC profile (where the
position of cycle k is sampled at SYNC k): one period of delay, for half the frames of
a poll-then-command cycle (measured beside the default profile in the README). A cycle
in which no command went out (a dry run) polls in ``begin_cycle`` with the held
command (zero torque until one was sent; in rest mode the firmware ignores a command
and answers it all the same).

The reply carries no mode, so a motor counts as ENABLED once it has answered the
enter-motor-mode frame without an error code, DISABLED once it has answered exit. With
8-byte replies (CubeMars) a non-zero error code is a drive FAULT. A reply with no frame
of ours outstanding is counted stale; a second, different one for the same frame is
another node sending as the motor (SPOOFED_FEEDBACK); a frame on a motor's id that this
host did not send, or an RTR there, is another master (FOREIGN_MASTER). A motor answers
its frames in order, so a reply answers the oldest frame of ours it has not answered; a
command still unanswered when the next goes out is counted lost (``lost_replies``). A
copy of a reply is counted and never a position (:mod:`hil.drives.polled`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import can

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import HOST, BusNode, FrameLayout, SignalLayout, be_start, ranged
from ..errors import ProtocolError
from ..plugins import DriveContext, DriveProfile
from ..protocols.mit import (
    ENTER_MOTOR_MODE,
    ERRORS,
    EXIT_MOTOR_MODE,
    MODELS,
    SET_ZERO,
    Codec,
    MitConfig,
    Reply,
)
from ..protocols.state import DriveState
from .base import check_motor_torque
from .polled import REQUEST_RESPONSE, RequestIO

_CMD, _ENTER, _EXIT, _ZERO = range(4)
_KIND = {ENTER_MOTOR_MODE: _ENTER, EXIT_MOTOR_MODE: _EXIT, SET_ZERO: _ZERO}


class MitIO(RequestIO[bytes]):
    """Host side of one group of MIT motors (see the module docstring for the cycle)."""

    unit, reply_name, enabled_mode, fault_word = "motor", "MIT reply", "motor mode", "an error"
    rest_frame = reset_frame = EXIT_MOTOR_MODE  # the protocol has no fault reset
    enable_frame = ENTER_MOTOR_MODE
    hint = (
        "is each motor powered, on this bus at the bitrate, with this CAN id, answering on "
        "master id {cfg.master_id}?"
    )

    def __init__(self, bus: can.BusABC, cfg: MitConfig, joints: Sequence[int] | None = None):
        super().__init__(bus, len(cfg.node_ids), joints)
        self.cfg = cfg
        self.nodes = cfg.node_ids
        self.codecs = [Codec(MODELS[m]) for m in cfg.models]
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        n = self.n
        #: Optional feedback beyond position, motor side: velocity (rad/s), torque (N m),
        #: temperature (°C, 8-byte replies only), from each joint's latest reply.
        self.velocity = [0.0] * n
        self.torque = [0.0] * n
        self.temperature: list[int | None] = [None] * n
        self.dq, self.tau_meas = self.velocity, self.torque  # JointIO's names, same lists
        self.dq_limit = [MODELS[m].v_max for m in cfg.models]
        if cfg.reply_bytes == 8:  # byte 6, taken as °C (its offset not checked here)
            self.temp_c = [float("nan")] * n
        self._held = [codec.encode_torque(0.0) for codec in self.codecs]
        self._msgs = [
            can.Message(arbitration_id=node, is_extended_id=False, dlc=8) for node in self.nodes
        ]

    # ---------------------------------------------------------------- send
    def _frame(self, j: int, data: bytes, kind: int) -> None:
        m = self._msgs[j]
        m.data = bytearray(data)
        self.requested(j, kind, supersede=kind == _CMD)  # a mode change is answered in turn
        self.send(m)

    def to_every_drive(self, data: bytes) -> None:
        kind = _KIND[data]
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, data, kind)

    def send_torque_frames(self, tau: Sequence[float]) -> None:
        self.frames_sent()
        for j in range(self.n):
            try:
                data = self.codecs[j].encode_torque(tau[j])
            except ProtocolError as exc:  # the loop's clamp keeps tau in range: a bug
                self.counters.bad_frames += 1
                self.event("error", "torque_refused", f"{self.label(j)}: {exc}; sent 0")
                data = self.codecs[j].encode_torque(0.0)
            self._held[j] = data
            self._frame(j, data, _CMD)

    def poll(self) -> None:
        """The held command (zero torque until one was sent; in rest mode the firmware
        ignores a command and answers it all the same)."""
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, self._held[j], _CMD)

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        arb = msg.arbitration_id
        if msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        if arb in self._joint_of:
            self.foreign_master(msg, f"MIT command to motor {arb}")
            return
        if arb != self.cfg.master_id:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame:
            self.foreign_master(msg, "MIT reply")
            return
        data = msg.data
        j = self._joint_of.get(data[0]) if len(data) else None
        if j is None:
            self.counters.foreign_frames += 1
            return
        try:
            r = self.codecs[j].decode_reply(data, self.cfg.reply_bytes)
        except ProtocolError as exc:
            self.counters.bad_frames += 1
            self.event("warning", "bad_frame", f"{self.label(j)}: {exc}")
            return
        self._on_reply(j, r)

    def _on_reply(self, j: int, r: Reply) -> None:
        kind = self.paired(j, (r.p, r.v, r.t))
        if kind is None:
            return
        node = self.nodes[j]
        if r.error:
            text = ERRORS.get(r.error, "unknown error")
            self.event("error", "motor_error", f"{self.label(j)} (motor {node}): {text}")
            self.report_drive_state(j, node, DriveState.FAULT, r.error)
        elif kind == _ENTER:
            self.report_drive_state(j, node, DriveState.ENABLED, 0)
        elif kind == _EXIT:
            self.report_drive_state(j, node, DriveState.DISABLED, 0)
        elif not self.heard[j]:
            self.heard[j] = True
        self.velocity[j] = r.v
        self.torque[j] = r.t
        self.temperature[j] = r.temperature
        if self.temp_c is not None and r.temperature is not None:
            self.temp_c[j] = float(r.temperature)
        self.take_position(j, r.p)

    # ---------------------------------------------------------------- start-up and modes
    def state_text(self, j: int) -> str:
        return self.drive_state[j].name

    def set_zero(self, timeout_s: float) -> bool:
        """The present positions become zero (``FF…FE``; only while disabled)."""
        return self.set_zero_all(SET_ZERO, timeout_s)


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> MitIO:
    return MitIO(bus, ctx.section, ctx.joints)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle and motor: one 8-byte command and its reply (11-bit ids)."""
    n = len(ctx.joints)
    return [
        FrameSpec(8, n, what="MIT command"),
        FrameSpec(ctx.section.reply_bytes, n, what="MIT reply"),
    ]


def check(ctx: DriveContext) -> None:
    """``tau_max`` within each model's torque range and above ten steps of its field."""
    models = ctx.section.models
    check_motor_torque(ctx, [Codec(MODELS[m]).field for m in models], models)


def measures(ctx: DriveContext) -> tuple[str, ...]:
    """Velocity and torque in every reply; the temperature in CubeMars' 8-byte one."""
    return ("dq", "tau_meas", "temp_c") if ctx.section.reply_bytes == 8 else ("dq", "tau_meas")


def can_ids(ctx: DriveContext) -> list[CanId]:
    """Each motor's command id (its node id) and the master id every motor answers on."""
    cfg = ctx.section
    out = [CanId(n, f"the MIT command to motor {n}", role="torque") for n in cfg.node_ids]
    reply = f"the MIT motors' replies (master id {cfg.master_id:#05x})"
    return [*out, CanId(cfg.master_id, reply, role="state")]


def torque_limit(ctx: DriveContext) -> tuple[float, ...]:
    """The motor's own: its model's torque field ``±t_max`` (what its firmware applies)."""
    return tuple(Codec(MODELS[m]).field.t_max for m in ctx.section.models)


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """Each motor's command on its id and every reply on the master id (multiplexed by
    byte 0, the motor's id), big-endian bit fields over each model's ranges as the
    firmware scales them: ``x = raw · (max − min) / (2^bits − 1) + min`` (rad, rad/s, N m
    at the motor). The special commands (``FF…FC`` enter, ``FD`` exit, ``FE`` zero) are
    commands too to a DBC: every field at its top code."""
    cfg = ctx.section
    motors = [
        (n, MODELS[m], BusNode(f"MIT_{n}", f"MIT motor {n} ({m}), joint {j + 1}"))
        for n, m, j in zip(cfg.node_ids, cfg.models, ctx.joints)
    ]
    out = [
        FrameLayout(f"MIT_CMD_{n}", n, 8, (
            ranged("p_des", be_start(0), 16, -m.p_max, m.p_max, "rad"),
            ranged("v_des", be_start(2), 12, -m.v_max, m.v_max, "rad/s"),
            ranged("kp", be_start(3, 3), 12, 0.0, m.kp_max, "Nm/rad"),
            ranged("kd", be_start(5), 12, 0.0, m.kd_max, "Nm*s/rad"),
            ranged("t_ff", be_start(6, 3), 12, -m.t_max, m.t_max, "Nm"),
        ), (HOST,), (node,), comment="tau = kp (p_des - p) + kd (v_des - v) + t_ff; FF FF FF "
           "FF FF FF FF FC enters motor mode, ...FD exits it, ...FE sets the zero")
        for n, m, node in motors
    ]  # fmt: skip
    reply: list[SignalLayout] = [
        SignalLayout("motor", 0, 8, multiplexer=True,
                     choices={n: node.name for n, _, node in motors}),
    ]  # fmt: skip
    for n, m, _ in motors:
        fields = [
            ranged(f"p_{n}", be_start(1), 16, -m.p_max, m.p_max, "rad"),
            ranged(f"v_{n}", be_start(3), 12, -m.v_max, m.v_max, "rad/s"),
            ranged(f"t_{n}", be_start(4, 3), 12, -m.t_max, m.t_max, "Nm"),
        ]
        if cfg.reply_bytes == 8:
            fields += [
                SignalLayout(f"temperature_{n}", 48, 8, unit="degC"),
                SignalLayout(f"error_{n}", 56, 8, choices=ERRORS),
            ]
        reply += [replace(f, mux_ids=(n,)) for f in fields]
    out.append(FrameLayout("MIT_REPLY", cfg.master_id, cfg.reply_bytes, tuple(reply),
                           tuple(node for *_, node in motors), (HOST,),
                           comment="every motor's answer, byte 0 its id"))  # fmt: skip
    return out


PROFILE = DriveProfile(
    "mit",
    "mit",
    MitConfig,
    make_io,
    "firmware_sim.mit_node:make_node",
    "MIT mini-cheetah protocol (T-Motor AK, CubeMars): torque-only, request/response",
    frames,
    check,
    measures=measures,
    timing=REQUEST_RESPONSE,
    torque_limit=torque_limit,
    can_ids=can_ids,
    layouts=layouts,
)
