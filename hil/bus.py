"""Opening a python-can bus from config, with one clear line when it cannot be opened."""

from __future__ import annotations

import errno
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from .config import require
from .errors import BusError


@dataclass(frozen=True)
class BusConfig:
    """Any python-can interface by name; ``options`` go to ``can.Bus`` as keyword arguments."""

    interface: str = "virtual"
    channel: str = "hil0"
    bitrate: int | None = None  # also what the bus budget (hil check) is computed at
    fd: bool = False  # CAN FD frames on this bus
    data_bitrate: int | None = None  # CAN FD data phase (bit rate switch)
    budget_share: float = 0.7  # the share of the bus one cycle's frames may take
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        require(bool(self.interface), "bus.interface must not be empty")
        require(self.bitrate is None or self.bitrate > 0, "bus.bitrate must be positive")
        require(
            self.data_bitrate is None or (self.fd and self.data_bitrate > 0),
            "bus.data_bitrate needs fd = true and must be positive",
        )
        require(0 < self.budget_share <= 1, "bus.budget_share must be in (0, 1]")
        require(
            self.interface != "udp_multicast",
            "bus.interface 'udp_multicast' sends to the real network; it is not allowed here",
        )


def _hint(cfg: BusConfig, exc: BaseException) -> str:
    err = getattr(exc, "errno", None)
    if err is None and isinstance(exc.__cause__, OSError):
        err = exc.__cause__.errno
    text = str(exc) or type(exc).__name__
    if cfg.interface == "socketcan":
        if err == errno.EAFNOSUPPORT or "Address family not supported" in text:
            return (
                "this kernel has no SocketCAN (AF_CAN); use interface 'virtual' "
                "or a CAN-enabled kernel"
            )
        if err == errno.ENODEV or "No such device" in text:
            return (
                f"channel {cfg.channel!r} does not exist; for a virtual one: "
                f"ip link add dev {cfg.channel} type vcan && ip link set up {cfg.channel}"
            )
        if err == errno.ENETDOWN or "Network is down" in text:
            return f"channel {cfg.channel!r} is down: ip link set up {cfg.channel}"
        if err in (errno.EPERM, errno.EACCES):
            return "permission denied opening the CAN socket"
    return text


#: where Linux shows a network interface's mtu (``/sys/class/net/NAME/mtu``)
SYSFS_NET = Path("/sys/class/net")
CANFD_MTU = 72  # linux/can.h: sizeof(struct canfd_frame)


def fd_mtu_problem(cfg: BusConfig) -> str | None:
    """Why a SocketCAN channel cannot carry the CAN FD frames ``cfg`` asks for, or None:
    a classic interface (mtu 16) refuses each FD frame on send."""
    if not cfg.fd or cfg.interface != "socketcan":
        return None
    try:
        mtu = int((SYSFS_NET / cfg.channel / "mtu").read_text())
    except (OSError, ValueError):
        return None  # not a local interface we can see: python-can will say
    if mtu >= CANFD_MTU:
        return None
    return (
        f"channel {cfg.channel!r} carries classic CAN only (mtu {mtu}) but fd = true: "
        f"ip link set {cfg.channel} down; ip link set {cfg.channel} mtu 72 (vcan), or "
        f"... type can fd on dbitrate N (a CAN FD controller)"
    )


def open_bus(cfg: BusConfig, receive_own_messages: bool = False) -> can.BusABC:
    """Open the configured bus or raise :class:`BusError` naming interface, channel and fix."""
    problem = fd_mtu_problem(cfg)
    if problem is not None:
        raise BusError(f"cannot open CAN interface {cfg.interface!r}: {problem}")
    if cfg.interface not in can.interfaces.VALID_INTERFACES:
        known = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
        raise BusError(f"unknown CAN interface {cfg.interface!r} (python-can knows: {known})")
    kwargs: dict[str, Any] = dict(cfg.options)
    if cfg.bitrate is not None:
        kwargs["bitrate"] = cfg.bitrate
    if cfg.fd:
        kwargs["fd"] = True
        if cfg.data_bitrate is not None:
            kwargs["data_bitrate"] = cfg.data_bitrate
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    try:
        return can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
    except Exception as exc:  # python-can raises many types (CanError, OSError, ImportError...)
        raise BusError(
            f"cannot open CAN interface {cfg.interface!r} channel {cfg.channel!r}: "
            f"{_hint(cfg, exc)}"
        ) from None
