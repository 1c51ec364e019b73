"""The moteus drive profile (mjbots, CAN-FD register protocol): frames in
:mod:`hil.protocols.moteus`.

Torque only: each cycle every servo gets one frame, position mode with kp scale = kd
scale = 0, the feed-forward torque ``u`` (N m at the servo's output; gear and sign in
``[transmission]``) and the torque limit ``tau_max`` (register 0x025), with the reply
flag and the query of mode, position, velocity, torque, voltage, temperature and fault.
There is no SYNC; the cycle is the MIT profile's:

* cycle k's ``send_torques`` sends command k; each servo applies it and answers with its
  measurement at that instant (position and velocity in revolutions, converted to rad);
* cycle k+1's ``collect`` takes those replies: the position used at cycle k+1 is the
  reply to command k, sampled one period before cycle k+1 starts (one period of delay
  against a SYNC profile, one frame each way per servo and cycle).

A cycle with no command (a dry run) polls in ``begin_cycle`` with a query-only frame,
which changes nothing on the servo. Every reply carries the mode: 10 (position) is
ENABLED, 0 (stopped) DISABLED, 1 (fault) a drive FAULT with the fault code (0x00f,
named), 11 (position timeout: ``servo.default_timeout_s`` without a command) TIMEOUT;
either latches the loop, and start-up refuses it. ``reset`` sends stop mode, which
clears a fault on the servo. A reply with no frame of ours outstanding is stale; a
second, different one is another node sending as the servo (SPOOFED_FEEDBACK), a copy
is counted and never a position (:mod:`hil.drives.polled`); a command to one of our
servos that this host did not send is another master.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import can

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import HOST, BusNode, FrameLayout, SignalLayout
from ..errors import ConfigError, ProtocolError
from ..plugins import DriveContext, DriveProfile
from ..protocols.moteus import (
    FAULTS,
    INT8,
    NOP,
    QUERY,
    SCALES,
    Mode,
    MoteusConfig,
    Reg,
    Reply,
    arbitration_id,
    decode_reply,
    encode_position,
    encode_query,
    encode_stop,
    split_id,
)
from ..protocols.state import DriveState
from .base import DriveFault
from .polled import REQUEST_RESPONSE, RequestIO

_TURN = 2.0 * math.pi
_STATE: dict[int, DriveState] = {
    Mode.POSITION: DriveState.ENABLED,
    Mode.STOPPED: DriveState.DISABLED,
    Mode.FAULT: DriveState.FAULT,
    Mode.TIMEOUT: DriveState.TIMEOUT,
}
#: frame lengths on the wire (padded): a command with its query, the reply
COMMAND_BYTES = len(encode_position(0.0, 1.0))
REPLY_BYTES = 24


def fault_text(mode: int, code: int) -> str:
    if mode == Mode.TIMEOUT:
        return "position timeout (mode 11: no command within servo.default_timeout_s)"
    if mode == Mode.FAULT:
        return f"fault {code} ({FAULTS.get(code, 'unknown fault code')})"
    return f"mode {mode}"


class MoteusIO(RequestIO[bytes]):
    """Host side of one group of moteus servos (see the module docstring for the cycle)."""

    unit, reply_name, enabled_mode = "servo", "moteus reply", "position mode"
    rest_frame = reset_frame = encode_stop()  # with the query; clears a fault whose cause went
    _query = encode_query()
    hint = "is each servo powered, on this CAN-FD bus at the bitrates, with this id?"

    def __init__(
        self,
        bus: can.BusABC,
        cfg: MoteusConfig,
        max_torque: Sequence[float],
        joints: Sequence[int] | None = None,
    ) -> None:
        super().__init__(bus, len(cfg.node_ids), joints)
        self.cfg = cfg
        self.nodes = cfg.node_ids
        self.max_torque = tuple(max_torque)
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        n = self.n
        #: Feedback beyond position, at the servo (motor side): rad/s, N m, °C.
        self.dq: list[float] | None = [0.0] * n
        self.tau_meas: list[float] | None = [0.0] * n
        self.temp_c: list[float] | None = [math.nan] * n
        self.mode = [-1] * n  # the latest reply's mode register
        self.fault_code = [0] * n
        self._msgs = []
        for node in self.nodes:
            arb = arbitration_id(cfg.source_id, node, True)
            self._msgs.append(
                can.Message(
                    arbitration_id=arb, is_extended_id=arb > 0x7FF, is_fd=True,
                    bitrate_switch=cfg.bitrate_switch,
                )
            )  # fmt: skip

    # ---------------------------------------------------------------- send
    def _frame(self, j: int, data: bytes, supersede: bool = True) -> None:
        m = self._msgs[j]
        m.data = bytearray(data)
        m.dlc = len(data)
        self.requested(j, supersede=supersede)
        self.send(m)

    def to_every_drive(self, data: bytes, supersede: bool = False) -> None:
        """``data`` to every servo; a start-up, enable or disable frame is answered in turn
        (the exchange waits for its own reply), a poll gives up the last cycle's."""
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, data, supersede)

    def send_torque_frames(self, tau: Sequence[float]) -> None:
        self.frames_sent()
        lim = self.max_torque
        for j in range(self.n):
            t = tau[j]
            if not -lim[j] <= t <= lim[j]:  # the loop's clamp keeps tau in range: a bug
                self.counters.bad_frames += 1
                self.event("error", "torque_refused", f"{self.label(j)}: torque {t!r}; sent 0")
                t = 0.0
            self._frame(j, encode_position(t, lim[j]))

    def poll(self) -> None:
        """A query-only frame: the servo's mode and command stand."""
        self.to_every_drive(self._query, supersede=True)

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        src, dst, _ = split_id(msg.arbitration_id)
        j = self._joint_of.get(src)
        if (
            j is not None
            and dst == self.cfg.source_id
            and msg.is_fd  # a servo answers our CAN-FD frames in CAN-FD
            and not msg.arbitration_id >> 16  # the 13-bit prefix: 0, as ours
            and not msg.is_remote_frame
        ):
            try:
                r = decode_reply(msg.data)
            except ProtocolError as exc:
                self.counters.bad_frames += 1
                self.event("warning", "bad_frame", f"{self.label(j)}: {exc}")
                return
            self._on_reply(j, r)
        elif dst in self._joint_of and msg.arbitration_id >> 16 == 0:
            self.foreign_master(msg, f"moteus command to servo {dst}")
        else:
            self.counters.foreign_frames += 1

    def _on_reply(self, j: int, r: Reply) -> None:
        if self.paired(j, r) is None:
            return
        self.mode[j] = r.mode
        self.fault_code[j] = r.fault
        state = _STATE.get(r.mode)
        if state is None:  # 2-4 preparing, or a mode this host never commands
            state = DriveState.BOOT if 2 <= r.mode <= 4 else DriveState.FAULT
        if state is not self.drive_state[j] or not self.heard[j]:
            if state in (DriveState.FAULT, DriveState.TIMEOUT) and self.drive_fault is None:
                text = f"servo {self.nodes[j]} of {self.label(j)}: {fault_text(r.mode, r.fault)}"
                self.event("error", "servo_fault", text)
                self.drive_fault = DriveFault(j, self.nodes[j], state, r.fault, text)
            self.report_drive_state(j, self.nodes[j], state, r.fault)
        dq, tau, temp = self.dq, self.tau_meas, self.temp_c
        assert dq is not None and tau is not None and temp is not None
        dq[j] = r.velocity * _TURN
        tau[j] = r.torque
        temp[j] = r.temperature
        self.take_position(j, r.position * _TURN)

    # ---------------------------------------------------------------- start-up and modes
    def state_text(self, j: int) -> str:
        return fault_text(self.mode[j], self.fault_code[j])

    def enter_mode(self, timeout_s: float) -> bool:
        """Position mode with zero torque, then a query: a reply reports the mode before
        its frame's command took effect. A servo in fault stays there (refused)."""
        self.frames_sent()
        for j in range(self.n):
            self._frame(j, encode_position(0.0, self.max_torque[j]), supersede=False)
        return self.wait_until(self._answered_all, timeout_s) and self.exchange(
            self._query, timeout_s
        )


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> MoteusIO:
    return MoteusIO(bus, ctx.section, ctx.tau_max, ctx.joints)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle and servo: the command with its query and the reply (CAN-FD; the id is
    29-bit when the reply flag makes it exceed 0x7ff, the reply's 11-bit)."""
    n = len(ctx.joints)
    brs = ctx.section.bitrate_switch
    return [
        FrameSpec(COMMAND_BYTES, n, extended=True, fd=True, brs=brs, what="moteus command"),
        FrameSpec(REPLY_BYTES, n, fd=True, brs=brs, what="moteus reply"),
    ]


def check(ctx: DriveContext) -> None:
    """The group's bus must carry CAN-FD frames."""
    cfg = ctx.cfg
    for g in cfg.groups:
        if tuple(j - 1 for j in g.joints) == ctx.joints and not cfg.bus_of(g).fd:
            name = f"[buses.{g.bus}]" if g.bus else "[bus]"
            raise ConfigError(f"{cfg.path}: {name}: moteus servos need CAN-FD: set fd = true")


def measures(ctx: DriveContext) -> tuple[str, ...]:
    """Every reply's query: velocity (0x002), torque (0x003), the board's temperature (0x00e)."""
    return ("dq", "tau_meas", "temp_c")


def torque_limit(ctx: DriveContext) -> tuple[float, ...]:
    """Every position command carries ``maximum_torque = tau_max``."""
    return ctx.tau_max


def can_ids(ctx: DriveContext) -> list[CanId]:
    """A servo takes any frame whose low 7 bits name it and whose prefix (bits 16-28) is
    0, 11- or 29-bit ("whether or not a frame is extended is not considered", moteus
    ``docs/protocol/can.md``); it answers ``servo << 8 | host``, 29-bit above 0x7ff."""
    host = ctx.section.source_id
    out = []
    for n in ctx.section.node_ids:
        out.append(CanId(n, f"every moteus frame to servo {n}", mask=0x07F))
        out.append(CanId(n, f"every moteus frame to servo {n}", extended=True, mask=0x1FFF007F))
        ours = arbitration_id(host, n, True)
        out.append(CanId(ours, f"the moteus command to servo {n}", extended=True, role="torque"))
        reply = arbitration_id(n, host, False)
        out.append(
            CanId(reply, f"moteus servo {n}'s replies", extended=reply > 0x7FF, role="state")
        )
    return out


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """The host's fixed frames (CAN-FD) and the servos' replies, per servo. All three of
    the host's frames go to one id, so the command is multiplexed by its first three
    bytes: the position command (32 bytes: τ_ff, kp and kd scale 0, the torque limit, as
    floats, then the query and NOP padding), the stop (12) and the query alone (6); the
    two short ones decode as truncated frames. Units at the servo: rev, rev/s, N m."""
    host = ctx.section.source_id
    out = []
    for n, j in zip(ctx.section.node_ids, ctx.joints):
        servo = BusNode(f"MOTEUS_{n}", f"moteus servo {n}, joint {j + 1}")
        reply = arbitration_id(n, host, False)
        out += [
            FrameLayout(f"MOTEUS_CMD_{n}", arbitration_id(host, n, True), COMMAND_BYTES,
                        _COMMAND, (HOST,), (servo,), extended=True, fd=True,
                        comment="position mode with the default query, a stop, or the query"),
            FrameLayout(f"MOTEUS_REPLY_{n}", reply, REPLY_BYTES, _REPLY, (servo,), (HOST,),
                        extended=reply > 0x7FF, fd=True, comment="the answer to the query"),
        ]  # fmt: skip
    return out


def _head(frame: bytes) -> int:
    return int.from_bytes(frame[:3], "little")


_POSITION, _STOP, _QUERY = _head(encode_position(0.0, 1.0)), _head(encode_stop()), _head(QUERY)
_QUERY_NAME = {int.from_bytes(QUERY, "little"): "MODE_POS_VEL_TORQUE_VOLT_TEMP_FAULT"}
_WRITE_F4 = int.from_bytes(encode_position(0.0, 1.0)[3:6], "little")
_NOPS = int.from_bytes(bytes((NOP,)) * 4, "little")


def _float(name: str, start: int, unit: str, mux: int | None = None) -> SignalLayout:
    return SignalLayout(name, start, 32, is_float=True, unit=unit,
                        mux_ids=() if mux is None else (mux,))  # fmt: skip


def _int8(name: str, start: int, reg: Reg, unit: str) -> SignalLayout:
    return SignalLayout(name, start, 8, signed=True, scale=SCALES[reg][INT8], unit=unit,
                        comment="-128: NaN")  # fmt: skip


_COMMAND = (
    SignalLayout("head", 0, 24, multiplexer=True,
                 choices={_POSITION: "POSITION", _STOP: "STOP", _QUERY: "QUERY"},
                 comment="write int8 x1 to 0x000 (mode 10 or 0), or the query's first read"),
    SignalLayout("registers", 24, 24, choices={_WRITE_F4: "WRITE_F32_X4_FROM_0x022"},
                 mux_ids=(_POSITION,)),
    _float("feedforward_torque", 48, "Nm", _POSITION),
    _float("kp_scale", 80, "", _POSITION),
    _float("kd_scale", 112, "", _POSITION),
    _float("maximum_torque", 144, "Nm", _POSITION),
    SignalLayout("query", 176, 48, choices=_QUERY_NAME, mux_ids=(_POSITION,)),
    SignalLayout("padding", 224, 32, choices={_NOPS: "NOP"}, mux_ids=(_POSITION,)),
    SignalLayout("stop_query", 24, 48, choices=_QUERY_NAME, mux_ids=(_STOP,)),
    SignalLayout("stop_padding", 72, 24, choices={_NOPS & 0xFFFFFF: "NOP"}, mux_ids=(_STOP,)),
    SignalLayout("query_rest", 24, 24, mux_ids=(_QUERY,),
                 comment="float x3 from 0x001, int8 x3 from 0x00d"),
)  # fmt: skip
_REPLY = (
    SignalLayout("mode", 16, 8, signed=True, choices={int(m): m.name for m in Mode}),
    _float("position", 40, "rev"),
    _float("velocity", 72, "rev/s"),
    _float("torque", 104, "Nm"),
    _int8("voltage", 152, Reg.VOLTAGE, "V"),
    _int8("temperature", 160, Reg.TEMPERATURE, "degC"),
    SignalLayout("fault", 168, 8, choices=FAULTS),
)  # fmt: skip


PROFILE = DriveProfile(
    "moteus",
    "moteus",
    MoteusConfig,
    make_io,
    "firmware_sim.moteus_node:make_node",
    "moteus (mjbots) over CAN-FD: position mode with kp = kd = 0, feed-forward torque",
    frames,
    check,
    measures=measures,
    timing=REQUEST_RESPONSE,
    torque_limit=torque_limit,
    can_ids=can_ids,
    layouts=layouts,
)
