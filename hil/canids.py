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

from .errors import ConfigError

STD_MASK = 0x7FF
EXT_MASK = 0x1FFFFFFF


@dataclass(frozen=True)
class CanId:
    """Ids ``x`` with ``x & mask == value & mask`` (``mask`` None: every bit of the id's
    width), 29-bit where ``extended``. ``service`` names a broadcast with one meaning for
    every group that uses it (CiA 301's NMT and SYNC): equal services do not clash."""

    value: int
    what: str
    extended: bool = False
    mask: int | None = None
    service: str = ""

    @property
    def bits(self) -> int:
        width = EXT_MASK if self.extended else STD_MASK
        return width if self.mask is None else self.mask & width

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
        width = EXT_MASK if self.extended else STD_MASK
        free, v, x = width & ~self.bits, self.value & self.bits, self.extended
        if free == 0:
            return _hex(v, x)
        if free & (free + 1) == 0:  # the low bits free: a range
            return f"{_hex(v, x)}-{_hex(v | free, x)}"
        return f"ids with (id & {_hex(self.bits, x)}) = {_hex(v, x)}"

    def owner(self, group: str) -> str:
        """``group``, and the ids where this is more than one."""
        whole = EXT_MASK if self.extended else STD_MASK
        return group if self.bits == whole else f"{group}: {self.text()}"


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
