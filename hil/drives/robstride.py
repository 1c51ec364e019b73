"""The Robstride drive profile (RS01–RS04, the private protocol): frames in
:mod:`hil.protocols.robstride`.

Request/response, as the MIT profile (:mod:`hil.drives.mit`): cycle k's
``send_torques`` sends one operation-control frame per motor (torque only, kp = kd = 0);
each motor answers with a feedback frame measured as the command arrives, and that is
cycle k+1's position (one period of delay). A cycle in which no command went out (a dry
run, ``hil calibrate``) polls with a stop frame (type 4, faults kept): answered with
feedback, it sends no torque and leaves a stopped motor stopped.

Unlike the MIT reply, the feedback names the motor's mode (reset, calibration, run) and
its fault bits, so the drive state is read from every answer: a fault bit is a drive
FAULT (named), a motor that leaves run mode is seen at once. A type-21 fault frame is a
FAULT too. Velocity, torque and temperature of each answer fill ``dq``, ``tau_meas``,
``temp_c`` (motor side). A frame on a standard id is not ours (counted foreign); a
host-to-motor frame on one of our motors' ids is another master (the types of
``_HOST_KINDS``, saving, baud rate, active reporting and protocol change among them); a
feedback frame with no frame of ours outstanding is stale, a copy of the one taken
(counted, never a position: :mod:`hil.drives.polled`), or, differing from it, spoofed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import can

from ..budget import FrameSpec
from ..canids import CanId
from ..catalogue import BIG, HOST, BusNode, FrameLayout, SignalLayout, be_start, ranged
from ..errors import ProtocolError
from ..plugins import DriveContext, DriveProfile
from ..protocols.robstride import (
    CONTROL,
    ENABLE,
    FAULT_FEEDBACK,
    FAULT_WORD_BITS,
    FEEDBACK,
    GET_ID,
    MODE_RESET,
    MODE_RUN,
    MODELS,
    MODES,
    SET_ZERO,
    STOP,
    Codec,
    Feedback,
    RobstrideConfig,
    decode_fault_frame,
    fault_text,
    make_id,
    mode_frame,
    split_id,
)
from ..protocols.state import DriveState
from .base import check_motor_torque
from .polled import REQUEST_RESPONSE, RequestIO

#: Frames only a host sends to a motor; this one never sends GET_ID (type 0), so one to its
#: motors is another master's, which also keeps the motor's CAN timeout fed. 7 sets the
#: motor's id, 17/18 read and write a parameter, 22 saves the parameters, 23 changes the
#: baud rate, 24 turns active reporting on or off, 25 changes the protocol (to MIT or
#: CANopen): none of them this host's.
_HOST_KINDS = frozenset({GET_ID, CONTROL, ENABLE, STOP, SET_ZERO, 7, 17, 18, 22, 23, 24, 25})


class RobstrideIO(RequestIO[tuple[int, int]]):
    """Host side of one group of Robstride motors (see the module docstring).

    Its mode frames are ``(type, data byte 0)``.
    """

    unit, reply_name, enabled_mode = "motor", "Robstride feedback", "run mode"
    rest_frame, enable_frame = (STOP, 0), (ENABLE, 0)
    reset_frame = (STOP, 1)  # stop with the fault-clear byte
    hint = (
        "is each motor powered, on this bus at 1 Mbit/s, with this id, in the private "
        "protocol, answering host id {cfg.host_id}?"
    )

    def __init__(
        self, bus: can.BusABC, cfg: RobstrideConfig, joints: Sequence[int] | None = None
    ) -> None:
        super().__init__(bus, len(cfg.node_ids), joints)
        self.cfg = cfg
        self.nodes = cfg.node_ids
        self.codecs = [Codec(MODELS[m]) for m in cfg.models]
        self._joint_of = {node: i for i, node in enumerate(self.nodes)}
        n = self.n
        self.dq = self._dq = [0.0] * n  # the same lists: typed as measured here
        self.dq_limit = [MODELS[m].v_max for m in cfg.models]
        self.tau_meas = self._tau = [0.0] * n
        self.temp_c = self._temp = [float("nan")] * n
        self.mode = [-1] * n
        self._held = [c.encode_torque(node, 0.0) for c, node in zip(self.codecs, self.nodes)]
        self._msgs = [can.Message(is_extended_id=True, dlc=8) for _ in self.nodes]

    # ---------------------------------------------------------------- send
    def _frame(self, j: int, frame: tuple[int, bytes], command: bool) -> None:
        m = self._msgs[j]
        m.arbitration_id, data = frame
        m.data = bytearray(data)
        self.requested(j, supersede=command)  # a mode change is answered in turn
        self.send(m)

    def to_every_drive(self, frame: tuple[int, int]) -> None:
        kind, byte0 = frame
        self.frames_sent()
        for j, node in enumerate(self.nodes):
            self._frame(j, mode_frame(kind, self.cfg.host_id, node, byte0), False)

    def send_torque_frames(self, tau: Sequence[float]) -> None:
        self.frames_sent()
        for j, node in enumerate(self.nodes):
            try:
                frame = self.codecs[j].encode_torque(node, tau[j])
            except ProtocolError as exc:  # the loop's clamp keeps tau in range: a bug
                self.counters.bad_frames += 1
                self.event("error", "torque_refused", f"{self.label(j)}: {exc}; sent 0")
                frame = self.codecs[j].encode_torque(node, 0.0)
            self._held[j] = frame
            self._frame(j, frame, True)

    def poll(self) -> None:
        """A stop frame (faults kept): answered with feedback, no torque sent."""
        self.frames_sent()
        for j, node in enumerate(self.nodes):
            self._frame(j, mode_frame(STOP, self.cfg.host_id, node), True)

    # ---------------------------------------------------------------- receive
    def on_frame(self, msg: can.Message) -> None:
        self.counters.rx_frames += 1
        if msg.is_error_frame:
            self.error_frame(msg)
            return
        if not msg.is_extended_id:
            self.counters.foreign_frames += 1
            return
        kind, area2, target = split_id(msg.arbitration_id)
        if target in self._joint_of and kind in _HOST_KINDS:
            self.foreign_master(msg, f"Robstride type {kind} to motor {target}")
            return
        if target != self.cfg.host_id or kind not in (FEEDBACK, FAULT_FEEDBACK):
            self.counters.foreign_frames += 1
            return
        j = self._joint_of.get(area2 & 0xFF)
        if j is None:
            self.counters.foreign_frames += 1
            return
        if msg.is_remote_frame:
            self.foreign_master(msg, "Robstride feedback")
            return
        try:
            if kind == FAULT_FEEDBACK:
                word, _warning = decode_fault_frame(msg.data)
                if word:
                    self._fault(j, word, fault_text(word, FAULT_WORD_BITS))
                return
            fb = self.codecs[j].decode_feedback(msg.arbitration_id, msg.data)
        except ProtocolError as exc:
            self.counters.bad_frames += 1
            self.event("warning", "bad_frame", f"{self.label(j)}: {exc}")
            return
        self._on_feedback(j, fb)

    def _fault(self, j: int, code: int, text: str) -> None:
        self.event("error", "motor_fault", f"{self.label(j)} (motor {self.nodes[j]}): {text}")
        first = self.drive_fault is None
        self.report_drive_state(j, self.nodes[j], DriveState.FAULT, code)
        if first and self.drive_fault is not None:  # the fault's name in the loop's reason
            self.drive_fault = replace(self.drive_fault, text=f"{self.drive_fault.text} ({text})")

    def _on_feedback(self, j: int, fb: Feedback) -> None:
        key = (fb.p, fb.v, fb.t, fb.mode)
        if self.paired(j, key) is None:
            return
        self.mode[j] = fb.mode
        if fb.faults:
            self._fault(j, fb.faults, fault_text(fb.faults))
        else:
            state = DriveState.ENABLED if fb.mode == MODE_RUN else DriveState.DISABLED
            if state is not self.drive_state[j] or not self.heard[j]:
                self.report_drive_state(j, self.nodes[j], state, 0)
        self._dq[j] = fb.v
        self._tau[j] = fb.t
        self._temp[j] = fb.temp_c
        self.take_position(j, fb.p)

    # ---------------------------------------------------------------- start-up and modes
    def state_text(self, j: int) -> str:
        return f"{MODES.get(self.mode[j], self.mode[j])} mode"

    def set_zero(self, timeout_s: float) -> bool:
        """The present positions become the mechanical zero (type 6; only while stopped)."""
        return self.set_zero_all((SET_ZERO, 1), timeout_s)


# --------------------------------------------------------------------------- the plug-in


def make_io(ctx: DriveContext, bus: can.BusABC) -> RobstrideIO:
    return RobstrideIO(bus, ctx.section, ctx.joints)


def frames(ctx: DriveContext) -> list[FrameSpec]:
    """Per cycle and motor: one operation-control frame and its feedback (29-bit ids)."""
    n = len(ctx.joints)
    return [
        FrameSpec(8, n, extended=True, what="Robstride operation control"),
        FrameSpec(8, n, extended=True, what="Robstride feedback"),
    ]


def check(ctx: DriveContext) -> None:
    """``tau_max`` within each model's torque range and above ten steps of its field."""
    models = ctx.section.models
    check_motor_torque(ctx, [Codec(MODELS[m]).field for m in models], models)


def measures(ctx: DriveContext) -> tuple[str, ...]:
    return ("dq", "tau_meas", "temp_c")


def torque_limit(ctx: DriveContext) -> tuple[float, ...]:
    """The motor's own: its model's torque field ``±t_max`` (what its firmware applies)."""
    return tuple(Codec(MODELS[m]).field.t_max for m in ctx.section.models)


def can_ids(ctx: DriveContext) -> list[CanId]:
    """A motor reads every 29-bit frame whose target byte (bits 7-0) names it, whatever
    its type and data area 2, and answers the host with ``type << 24 | … | motor << 8 |
    host`` (:mod:`hil.protocols.robstride`: the manuals' id layout)."""
    host = ctx.section.host_id
    out = []
    for n in ctx.section.node_ids:
        out.append(CanId(n, f"every Robstride frame to motor {n}", extended=True, mask=0xFF))
        out.append(
            CanId(n << 8 | host, f"Robstride motor {n}'s frames to the host", extended=True,
                  mask=0xFFFF)
        )  # fmt: skip
        for kind, role in _TO_MOTOR:
            out.append(CanId(kind << 24 | n, f"Robstride type {kind} to motor {n}",
                             extended=True, mask=0x1F0000FF, role=role))  # fmt: skip
        for kind, role in _TO_HOST:
            out.append(CanId(kind << 24 | n << 8 | host, f"Robstride motor {n}'s type {kind}",
                             extended=True, mask=0x1F00FFFF, role=role))  # fmt: skip
    return out


def layouts(ctx: DriveContext) -> list[FrameLayout]:
    """What a DBC can describe of the private protocol: the frames whose id is fixed.
    Each motor's feedback (type 2) in run and in reset mode without faults (angle,
    velocity, torque over its model's ranges, big-endian; temperature), its fault frame
    (type 21), and the host's enable, stop and set-zero (types 3, 4, 6). A DBC matches
    exact ids, and this protocol carries data in the id: the operation-control frame
    (type 1) has the torque in data area 2, so each torque is an id of its own and no
    DBC message describes it; a feedback frame with a fault bit set, or in calibration
    mode, has an id of its own too and is not described either."""
    cfg = ctx.section
    out = []
    for n, name, j in zip(cfg.node_ids, cfg.models, ctx.joints):
        m = MODELS[name]
        motor = BusNode(f"ROBSTRIDE_{n}", f"Robstride motor {n} ({name}), joint {j + 1}")
        to_motor, to_host = ((HOST,), (motor,)), ((motor,), (HOST,))
        feedback = (
            ranged("angle", be_start(0), 16, -m.p_max, m.p_max, "rad"),
            ranged("velocity", be_start(2), 16, -m.v_max, m.v_max, "rad/s"),
            ranged("torque", be_start(4), 16, -m.t_max, m.t_max, "Nm"),
            SignalLayout("temperature", be_start(6), 16, BIG, scale=0.1, unit="degC"),
        )
        out += [
            FrameLayout(f"RS_FEEDBACK_{mode.upper()}_{n}",
                        make_id(FEEDBACK, code << 14 | n, cfg.host_id), 8, feedback, *to_host,
                        extended=True, comment=f"type 2 in {mode} mode, no fault bit set")
            for code, mode in ((MODE_RUN, "run"), (MODE_RESET, "reset"))
        ]  # fmt: skip
        out.append(FrameLayout(f"RS_FAULT_{n}", make_id(FAULT_FEEDBACK, n, cfg.host_id), 8, (
            SignalLayout("fault", 0, 32, comment=_bits(FAULT_WORD_BITS)),
            SignalLayout("warning", 32, 32),
        ), *to_host, extended=True, comment="type 21 fault feedback"))  # fmt: skip
        out += [
            FrameLayout(f"RS_{what}_{n}", make_id(kind, cfg.host_id, n), 8,
                        (SignalLayout(arg, 0, 8),), *to_motor, extended=True,
                        comment=f"type {kind}")
            for kind, what, arg in _MODE_FRAMES
        ]  # fmt: skip
    return out


def _bits(table: dict[int, str]) -> str:
    return ", ".join(f"bit {b} {name}" for b, name in table.items())


_MODE_FRAMES = ((ENABLE, "ENABLE", "data0"), (STOP, "STOP", "clear_faults"),
                (SET_ZERO, "SET_ZERO", "set_zero"))  # fmt: skip


#: The communication types this host sends and the motors answer with, and their roles.
_TO_MOTOR = ((CONTROL, "torque"), (ENABLE, "command"), (STOP, "command"), (SET_ZERO, "command"))
_TO_HOST = ((FEEDBACK, "state"), (FAULT_FEEDBACK, "emcy"))


PROFILE = DriveProfile(
    "robstride",
    "robstride",
    RobstrideConfig,
    make_io,
    "firmware_sim.robstride_node:make_node",
    "Robstride RS01-RS04 private protocol (29-bit ids): torque-only, request/response",
    frames,
    check,
    measures=measures,
    timing=REQUEST_RESPONSE,
    torque_limit=torque_limit,
    can_ids=can_ids,
    layouts=layouts,
)
