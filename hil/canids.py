"""The CAN ids each drive group puts on its bus, and the check that no id means two things.

A drive profile declares, for its group of a run, every id its frames use in either
direction (:class:`CanId`: one id, or a block of ids where the protocol carries data or
a command number in some of the id's bits). Two groups on one bus whose ids overlap would
each take the other's frames for their own: a CiA 402 drive's TPDO1 read as an MIT
motor's reply, a moteus command answered by a Robstride motor as a request of its own.
:func:`check_ids` refuses that at load, so ``hil check`` does, naming both frames.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import can

from .errors import ConfigError

STD_MASK = 0x7FF
EXT_MASK = 0x1FFFFFFF
#: What a frame is for, whatever the protocol: the cycle's clock, a drive's position
#: (state), a set-point (torque), a poll for the position (request), a state-machine
#: command, the drive's life sign, its emergency, and set-up (SDO, limits).
ROLES = ("sync", "state", "torque", "request", "command", "heartbeat", "emcy", "config")


@dataclass(frozen=True)
class CanId:
    """Ids ``x`` with ``x & mask == value & mask`` (``mask`` None: every bit of the id's
    width), 29-bit where ``extended``. ``service`` names a broadcast with one meaning for
    every group that uses it (CiA 301's NMT and SYNC): equal services do not clash.
    ``role`` (one of :data:`ROLES`, or "" for ids the protocol reserves but this host does
    not use) is what fault injection's ``frames`` name; ``remote``: the role of a remote
    frame (RTR) on the id, as ODrive's poll of the position it then answers there."""

    value: int
    what: str
    extended: bool = False
    mask: int | None = None
    service: str = ""
    role: str = ""
    remote: bool = False

    def __post_init__(self) -> None:
        if self.role and self.role not in ROLES:
            raise ConfigError(f"CAN id {self.what!r}: role {self.role!r} is not one of {ROLES}")

    @property
    def width(self) -> int:
        """Every bit of the id's width (11 or 29)."""
        return EXT_MASK if self.extended else STD_MASK

    @property
    def bits(self) -> int:
        return self.width if self.mask is None else self.mask & self.width

    @property
    def exact(self) -> bool:
        """One id, not a block."""
        return self.bits == self.width

    def overlaps(self, other: CanId) -> bool:
        if self.extended != other.extended:
            return False
        if self.service and self.service == other.service:
            return False
        return ((self.value ^ other.value) & self.bits & other.bits) == 0

    def common(self, other: CanId) -> int:
        """One id both match (the bits either fixes; the rest 0)."""
        return (self.value & self.bits) | (other.value & other.bits)

    def text(self) -> str:
        free, v, x = self.width & ~self.bits, self.value & self.bits, self.extended
        if free == 0:
            return _hex(v, x)
        if free & (free + 1) == 0:  # the low bits free: a range
            return f"{_hex(v, x)}-{_hex(v | free, x)}"
        return f"ids with (id & {_hex(self.bits, x)}) = {_hex(v, x)}"

    def owner(self, group: str) -> str:
        """``group``, and the ids where this is more than one."""
        return group if self.exact else f"{group}: {self.text()}"


def _hex(v: int, extended: bool) -> str:
    return f"{v:#010x}" if extended else f"{v:#05x}"


def check_ids(where: str, groups: Iterable[tuple[str, str, Sequence[CanId]]]) -> None:
    """Refuse two groups on one bus with an id in common: ``groups`` are (bus, group
    name, its ids); one line names the id and both frames."""
    seen: list[tuple[str, str, CanId]] = []
    for bus, name, ids in groups:
        for a in ids:
            for other_bus, other, b in seen:
                if other_bus == bus and other != name and a.overlaps(b):
                    kind = "29-bit" if a.extended else "11-bit"
                    raise ConfigError(
                        f"{where}: CAN id {_hex(a.common(b), a.extended)} ({kind}) on {bus} has "
                        f"two meanings: {b.what} ({b.owner(other)}) and {a.what} "
                        f"({a.owner(name)}); move one group's ids or put it on a bus of its own"
                    )
        seen.extend((bus, name, a) for a in ids)


class RoleMap:
    """Each frame's role from the declared ids: the most specific one that matches it (a
    remote frame only those declared ``remote``) and has a role; None: none declared."""

    def __init__(self, ids: Iterable[CanId]) -> None:
        with_role = [c for c in ids if c.role]
        self.roles = frozenset(c.role for c in with_role)
        self._exact = {
            (c.value & c.width, c.extended, c.remote): c.role for c in with_role if c.exact
        }
        self._masked = sorted(
            (c for c in with_role if not c.exact),
            key=lambda c: -bin(c.bits).count("1"),
        )

    def role(self, msg: can.Message) -> str | None:
        if msg.is_error_frame:
            return None
        arb, ext, rtr = msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame
        got = self._exact.get((arb, ext, rtr))
        if got is not None:
            return got
        c = self._masked_match(arb, ext, rtr)
        return None if c is None else c.role

    def key(self, msg: can.Message) -> int:
        """The bits of the frame's id that say what it is (its most specific declared id
        with a role): the whole id, or less where the id carries data (a Robstride
        torque between its type and its motor)."""
        arb, ext = msg.arbitration_id, msg.is_extended_id
        if (arb, ext, msg.is_remote_frame) in self._exact:
            return arb
        c = self._masked_match(arb, ext, msg.is_remote_frame)
        return arb if c is None else arb & c.bits

    def _masked_match(self, arb: int, ext: bool, rtr: bool) -> CanId | None:
        for c in self._masked:
            if c.extended == ext and c.remote == rtr and (arb ^ c.value) & c.bits == 0:
                return c
        return None
