"""The default protocol's drive state machine, as one table.

The simulated drive (:mod:`firmware_sim.drive`) runs exactly :data:`TRANSITIONS`, and
``docs/protocol.md`` shows it (:mod:`hil.protocol_doc`), so a firmware engineer reads the
machine the rig is tested against; ``tests/test_protocol_doc.py`` fails when they differ.
"""

from __future__ import annotations

import enum

from .default import Command, DriveState


class Event(enum.Enum):
    BOOTED = "booted"
    ENABLE = "enable"
    DISABLE = "disable"
    RESET = "reset"
    WATCHDOG = "watchdog"
    FAULT = "fault"


#: After ENABLE the first set-point may take this long (the host is still starting its loop);
#: torque is zero until then, so the grace costs nothing in safety.
ENABLE_GRACE_S = 0.25

STATE_DOCS: dict[DriveState, str] = {
    DriveState.BOOT: "powering up; takes no command; torque off",
    DriveState.DISABLED: "healthy, torque off; takes DRIVE_LIMIT and ENABLE",
    DriveState.ENABLED: "applies each fresh TORQUE_CMD, held to its torque limit; the "
    "watchdog runs",
    DriveState.FAULT: "latched fault, torque off until RESET",
    DriveState.TIMEOUT: "the watchdog expired (no fresh TORQUE_CMD in time), torque off "
    "until RESET",
}

EVENT_DOCS: dict[Event, str] = {
    Event.BOOTED: "the drive's power-up is done (the simulated drive: when its node starts, "
    "or restarts after an injected death)",
    Event.ENABLE: "DRIVE_COMMAND ENABLE to this node or to 0 (all)",
    Event.DISABLE: "DRIVE_COMMAND DISABLE to this node or to 0",
    Event.RESET: "DRIVE_COMMAND RESET to this node or to 0",
    Event.WATCHDOG: "ENABLED and no TORQUE_CMD answering the latest SYNC for "
    "`sim.watchdog_timeout_s` (after ENABLE: at least 0.25 s); code WATCHDOG_TIMEOUT",
    Event.FAULT: "a fault the drive detects: a second, different TORQUE_CMD for one cycle "
    "(SETPOINT_CONFLICT, two masters) or an internal one",
}

#: (state, event) -> next state; a pair not listed is refused and changes nothing.
TRANSITIONS: dict[tuple[DriveState, Event], DriveState] = {
    (DriveState.BOOT, Event.BOOTED): DriveState.DISABLED,
    (DriveState.DISABLED, Event.ENABLE): DriveState.ENABLED,
    (DriveState.ENABLED, Event.ENABLE): DriveState.ENABLED,
    (DriveState.ENABLED, Event.DISABLE): DriveState.DISABLED,
    (DriveState.DISABLED, Event.DISABLE): DriveState.DISABLED,
    (DriveState.ENABLED, Event.WATCHDOG): DriveState.TIMEOUT,
    (DriveState.BOOT, Event.FAULT): DriveState.FAULT,
    (DriveState.DISABLED, Event.FAULT): DriveState.FAULT,
    (DriveState.ENABLED, Event.FAULT): DriveState.FAULT,
    (DriveState.TIMEOUT, Event.FAULT): DriveState.FAULT,
    (DriveState.FAULT, Event.RESET): DriveState.DISABLED,
    (DriveState.TIMEOUT, Event.RESET): DriveState.DISABLED,
    (DriveState.DISABLED, Event.RESET): DriveState.DISABLED,
}

COMMAND_EVENTS = {Command.ENABLE: Event.ENABLE, Command.DISABLE: Event.DISABLE,
                  Command.RESET: Event.RESET}  # fmt: skip


def effect(state: DriveState, event: Event) -> str:
    """What the drive does on the transition out of ``state`` on ``event``, besides the state."""
    nxt = TRANSITIONS[(state, event)]
    if nxt is state:
        return "nothing (already there)"
    out = []
    if nxt is DriveState.ENABLED:
        out.append("torque from the next fresh TORQUE_CMD; watchdog armed for "
                   f"max(watchdog_timeout_s, {ENABLE_GRACE_S:g} s)")  # fmt: skip
    else:
        out.append("torque zero")
    if event is Event.WATCHDOG:
        out.append("fault code WATCHDOG_TIMEOUT")
    if nxt in (DriveState.FAULT, DriveState.TIMEOUT):
        out.append("EMCY with the code, then a HEARTBEAT")
    if event is Event.RESET:
        out.append("fault code cleared; EMCY with code NONE (fault cleared)")
    if event is Event.BOOTED:
        out.append("a HEARTBEAT")
    return "; ".join(out)
