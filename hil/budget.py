"""The bus budget: how much of each bus one control cycle takes, worst case.

A profile states the frames it puts on a bus per cycle (:class:`FrameSpec`); a
frame's worst-case length in bits is, for classic CAN (ISO 11898-1), with the
worst-case bit stuffing of Davis, Burns, Bril, Lukkien, "Controller Area Network
(CAN) schedulability analysis: Refuted, revisited and revised", Real-Time
Systems 35 (2007), eq. (1)::

    C = g + 8 s + 13 + floor((g + 8 s − 1) / 4)   bits,  g = 34 (11-bit id) or 54 (29-bit)

(13: the unstuffed CRC delimiter, ACK, EOF and the 3-bit interframe space). For
CAN FD (ISO 11898-1:2015) the arbitration and trailing fields run at the nominal
bitrate and, with bit rate switching, the data phase at the data bitrate; the
bound below takes dynamic stuffing at one bit in four up to the CRC, the stuff
count field with its parity and fixed stuff bit, and the CRC's fixed stuff bits
(one per four bits, CRC-17 up to 16 data bytes, CRC-21 above).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .errors import ConfigError

if TYPE_CHECKING:
    from .runconfig import RunConfig

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@dataclass(frozen=True)
class FrameSpec:
    """``count`` frames per cycle (a fraction for periodic ones, e.g. a heartbeat)."""

    data_bytes: int
    count: float = 1.0
    extended: bool = False
    fd: bool = False
    brs: bool = False  # FD bit rate switch: the data phase at the data bitrate
    what: str = ""

    def __post_init__(self) -> None:
        limit = 64 if self.fd else 8
        if not 0 <= self.data_bytes <= limit:
            raise ConfigError(f"frame {self.what!r}: {self.data_bytes} bytes (max {limit})")
        if self.fd and self.data_bytes not in FD_LENGTHS:
            raise ConfigError(f"frame {self.what!r}: {self.data_bytes} is not a CAN FD length")


def frame_time_s(f: FrameSpec, bitrate: int, data_bitrate: int | None = None) -> float:
    """Worst-case time of one frame on the wire, in seconds."""
    s = f.data_bytes
    if not f.fd:
        g = 54 if f.extended else 34
        bits = g + 8 * s + 13 + (g + 8 * s - 1) // 4
        return bits / bitrate
    # FD at the nominal rate: SOF, 11-bit id, RRS, IDE, FDF, res, BRS (17 bits); extended:
    # SOF, 11-bit base id, SRR, IDE, 18-bit id extension, RRS, FDF, res, BRS (36)
    head = 36 if f.extended else 17
    head += (head - 1) // 4
    crc = 17 if s <= 16 else 21
    data = 1 + 4 + 8 * s  # ESI, DLC, data
    data += data // 4  # dynamic stuffing up to the CRC
    data += 1 + 4  # the fixed stuff bit before the stuff count (3 bits and parity)
    data += crc + math.ceil(crc / 4)  # CRC with its fixed stuff bits
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK, ACK delimiter, EOF, IFS
    rate = (data_bitrate or bitrate) if f.brs else bitrate
    return (head + tail) / bitrate + data / rate


def cycle_time_s(frames: Iterable[FrameSpec], bitrate: int, data_bitrate: int | None) -> float:
    """Worst-case wire time of one cycle's frames."""
    return sum(f.count * frame_time_s(f, bitrate, data_bitrate) for f in frames)


@dataclass(frozen=True)
class BusLoad:
    bus: str
    bitrate: int
    wire_s: float  # per cycle
    period_s: float
    share: float  # allowed fraction of the bus

    @property
    def load(self) -> float:
        return self.wire_s / self.period_s

    @property
    def max_rate_hz(self) -> float:
        """The highest control rate whose frames fit in ``share`` of the bus."""
        return self.share / self.wire_s if self.wire_s else math.inf

    def line(self) -> str:
        return (
            f"{self.bus}: {self.wire_s * 1e6:.0f} us of frames per cycle at "
            f"{self.bitrate / 1e6:g} Mbit/s, {100 * self.load:.1f} % at {1 / self.period_s:g} Hz "
            f"(limit {100 * self.share:g} %; fits up to {self.max_rate_hz:.0f} Hz)"
        )


def bus_loads(cfg: RunConfig) -> tuple[list[BusLoad], list[str]]:
    """Each bus's worst-case load at the run's rate; notes for buses it cannot judge."""
    per_bus: dict[str, list[FrameSpec]] = {}
    notes: list[str] = []
    for (prof, ctx), g in zip(cfg.contexts(), cfg.groups):
        name = f"[buses.{g.bus}]" if g.bus else "[bus]"
        if prof.frames is None:
            notes.append(f"{name}: profile {prof.name!r} states no frames; budget not computed")
            continue
        per_bus.setdefault(name, []).extend(prof.frames(ctx))
    loads = []
    for name, frames in per_bus.items():
        bus = cfg.buses[name[7:-1]] if name.startswith("[buses.") else cfg.bus
        if bus.bitrate is None:
            notes.append(f"{name}: no bitrate configured ({bus.interface}); budget not computed")
            continue
        wire = cycle_time_s(frames, bus.bitrate, bus.data_bitrate)
        loads.append(BusLoad(name, bus.bitrate, wire, cfg.run.period_s, bus.budget_share))
    return loads, notes


def check_budget(cfg: RunConfig) -> None:
    """Refuse a rate whose frames take more than the configured share of a bus."""
    for load in bus_loads(cfg)[0]:
        if load.load > load.share:
            raise ConfigError(
                f"{cfg.path}: {load.line()}: over budget; lower run.period_s's rate to at most "
                f"{load.max_rate_hz:.0f} Hz, raise the bitrate or split the joints over buses"
            )
