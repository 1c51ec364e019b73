"""Frame layouts as data: what a drive profile's frames carry, bit by bit, for bus tools.

A profile declares, for its group of a run (``DriveProfile.layouts``), every frame this
host and its drives exchange that a DBC can describe: its id, length, sender and
receivers, and its signals in the drive's units and the config's scales (a motor
model's ranges, an encoder's counts per revolution, a rated torque). The model is
cantools' ``Message`` and ``Signal``, so :mod:`hil.dbc` turns a rig's layouts into one
DBC without knowing any protocol; nothing here imports cantools.

A DBC matches a frame by its exact id: what a protocol carries in its ids (Robstride's
torque in the id of an operation-control frame) cannot be described, and the profile
says so in its layouts' docstring.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

ByteOrder = Literal["little_endian", "big_endian"]
LITTLE: ByteOrder = "little_endian"
BIG: ByteOrder = "big_endian"


@dataclass(frozen=True)
class BusNode:
    """A node of the bus (the host, one drive), as the DBC names and comments it."""

    name: str
    comment: str = ""


HOST = BusNode("HOST", "the control host")


@dataclass(frozen=True)
class SignalLayout:
    """One signal: ``physical = raw · scale + offset``. ``start`` is the DBC's start bit
    (the least significant bit for little-endian, the most significant one, in the DBC's
    sawtooth numbering, for big-endian); ``is_float``: an IEEE float of ``length`` bits.
    ``multiplexer`` marks the signal that selects the others; a signal with ``mux_ids``
    is present only where the multiplexer has one of those values."""

    name: str
    start: int
    length: int
    byte_order: ByteOrder = LITTLE
    signed: bool = False
    is_float: bool = False
    scale: float = 1
    offset: float = 0
    minimum: float | None = None
    maximum: float | None = None
    unit: str = ""
    choices: Mapping[int, str] | None = None
    comment: str = ""
    multiplexer: bool = False
    mux_ids: tuple[int, ...] = ()


@dataclass(frozen=True)
class FrameLayout:
    """One frame on one id: its signals, who sends it and who reads it. ``length`` is
    the data length on this host's wire (a frame may be shorter than the vendor's
    maximum); ``fd``: a CAN-FD frame."""

    name: str
    frame_id: int
    length: int
    signals: tuple[SignalLayout, ...]
    senders: tuple[BusNode, ...]
    receivers: tuple[BusNode, ...]
    extended: bool = False
    fd: bool = False
    comment: str = ""


def scaled(lo: float, hi: float, bits: int) -> tuple[float, float]:
    """``(scale, offset)`` of a field that maps ``[lo, hi]`` onto ``bits`` unsigned bits,
    as MIT and Robstride firmware decode it: ``raw · (hi − lo) / (2^bits − 1) + lo``."""
    return (hi - lo) / ((1 << bits) - 1), lo


def ranged(name: str, start: int, bits: int, lo: float, hi: float, unit: str = "",
           comment: str = "", byte_order: ByteOrder = BIG) -> SignalLayout:  # fmt: skip
    """A ``[lo, hi]`` fixed-point field (:func:`scaled`), big-endian as those vendors pack it."""
    scale, offset = scaled(lo, hi, bits)
    return SignalLayout(name, start, bits, byte_order, scale=scale, offset=offset,
                        minimum=lo, maximum=hi, unit=unit, comment=comment)  # fmt: skip


def be_start(byte: int, bit: int = 7) -> int:
    """The DBC start bit of a big-endian field whose most significant bit is ``bit`` of
    data byte ``byte``."""
    return byte * 8 + bit
