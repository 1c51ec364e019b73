"""DBC description of a rig's frames, from the layouts its drive profiles declare.

The DBC lets bus tools (``cantools``, SavvyCAN, candump decoders) show frames by
name. Every built-in profile declares its frames as data (:mod:`hil.catalogue`,
``DriveProfile.layouts``) next to the codec that packs them, and this module turns
any set of layouts into one DBC without knowing a protocol; the default protocol's
come from its codec's own table (:data:`hil.protocols.default.LAYOUTS`), so the two
cannot drift. ``config/hil_protocol.dbc`` is the output for the default
:class:`WireConfig`; regenerate it with ``python -m hil.dbc config/hil_protocol.dbc``.
cantools is imported lazily: only ``hil dbc`` needs it.
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .catalogue import HOST, BusNode, FrameLayout, SignalLayout
from .errors import ConfigError
from .protocols.default import WireConfig, frame_layouts


def _signal(s: SignalLayout, receivers: list[str], mux: str | None) -> Any:
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    choices: Any = None if s.choices is None else OrderedDict(s.choices)
    return Signal(
        name=s.name,
        start=s.start,
        length=s.length,
        byte_order=s.byte_order,
        is_signed=s.signed,
        conversion=BaseConversion.factory(
            scale=s.scale, offset=s.offset, choices=choices, is_float=s.is_float
        ),
        minimum=s.minimum,
        maximum=s.maximum,
        unit=s.unit or None,
        comment=s.comment or None,
        receivers=receivers,
        is_multiplexer=s.multiplexer,
        multiplexer_ids=list(s.mux_ids) or None,
        multiplexer_signal=mux if s.mux_ids else None,
    )


def _message(f: FrameLayout) -> Any:
    from cantools.database.can import Message

    receivers = [n.name for n in f.receivers]
    mux = next((s.name for s in f.signals if s.multiplexer), None)
    signals = [_signal(s, receivers, mux) for s in f.signals]
    return Message(
        frame_id=f.frame_id,
        name=f.name,
        length=f.length,
        signals=signals,
        comment=f.comment or None,
        senders=[n.name for n in f.senders],
        is_extended_frame=f.extended,
        is_fd=f.fd,
    )


def _nodes(frames: Sequence[FrameLayout]) -> list[BusNode]:
    """The host, then every other node in the order the frames first name it."""
    out = {HOST.name: HOST}
    for f in frames:
        for n in (*f.senders, *f.receivers):
            out.setdefault(n.name, n)
    return list(out.values())


def _check_unique(frames: Sequence[FrameLayout], where: str) -> None:
    """One message per id and per name, as a DBC requires (two buses of a rig may put two
    frames on one id: one DBC per bus then)."""
    ids: dict[tuple[int, bool], str] = {}
    names: set[str] = set()
    for f in frames:
        key = (f.frame_id, f.extended)
        if key in ids:
            raise ConfigError(
                f"{where}: {ids[key]} and {f.name} both use CAN id {f.frame_id:#x}: one DBC "
                "describes one bus (hil dbc --bus NAME)"
            )
        if f.name in names:
            raise ConfigError(f"{where}: two frames are named {f.name}")
        ids[key] = f.name
        names.add(f.name)


def build(frames: Sequence[FrameLayout], where: str = "hil dbc") -> str:
    """The DBC text of ``frames``: one message each, by id."""
    from cantools.database import Database
    from cantools.database.can import Node

    _check_unique(frames, where)
    ordered = sorted(frames, key=lambda f: (f.frame_id, f.extended))
    db = Database(
        messages=[_message(f) for f in ordered],
        nodes=[Node(n.name, comment=n.comment or None) for n in _nodes(frames)],
        version="",
        dbc_specifics=_fd_specifics() if any(f.fd for f in frames) else None,
    )
    return str(db.as_dbc_string()).replace("\r\n", "\n")


def _fd_specifics() -> Any:
    """A CAN-FD bus (``BusType``), so that cantools marks each FD frame (``VFrameFormat``)."""
    from cantools.database.can.formats.dbc import (
        DbcAttribute,
        DbcAttributeDefinition,
        DbcSpecifics,
    )

    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    return DbcSpecifics(
        attributes=OrderedDict(BusType=DbcAttribute("CAN FD", bus_type)),
        attribute_definitions=OrderedDict(BusType=bus_type),
    )


def build_dbc(cfg: WireConfig) -> str:
    """The default protocol's DBC for ``cfg``: one message per frame kind and node."""
    return build(frame_layouts(cfg))


def write_text(text: str, path: Path | str) -> Path:
    """Write a DBC to ``path`` (cp1252, the encoding DBC readers assume)."""
    path = Path(path)
    path.write_text(text, encoding="cp1252", newline="\n")
    return path


def write_dbc(cfg: WireConfig, path: Path | str) -> Path:
    return write_text(build_dbc(cfg), path)


def rig_layouts(path: Path, bus: str | None = None) -> tuple[list[FrameLayout], list[int]]:
    """Every drive group's frame layouts of a run config (those on ``bus`` alone when given:
    ``""`` is ``[bus]``), and the node ids; a profile that declares none is refused in
    one line naming it."""
    from .runconfig import load_run_config
    from .templates import resolve

    cfg = load_run_config(resolve(path))
    frames: list[FrameLayout] = []
    nodes: list[int] = []
    for g, (prof, ctx) in zip(cfg.groups, cfg.contexts()):
        if bus is not None and (g.bus or "") != bus:
            continue
        if prof.layouts is None:
            raise ConfigError(
                f"{path}: drive profile {prof.name!r} declares no frame layouts "
                "(DriveProfile.layouts): hil dbc cannot describe its frames"
            )
        frames += prof.layouts(ctx)
        nodes += list(ctx.section.node_ids)
    if not frames:
        raise ConfigError(f"{path}: no drive group is on bus {bus!r}")
    return frames, nodes


def cmd_dbc(args: Any) -> int:
    """``hil dbc``: the DBC of the user's own profiles, ids, nodes and scales."""
    from .errors import LogError

    if args.config is None:
        wire = WireConfig()
        text, nodes = build_dbc(wire), list(wire.node_ids)
    else:
        frames, nodes = rig_layouts(args.config, args.bus)
        text = build(frames, str(args.config))
    try:
        write_text(text, args.out)
    except OSError as exc:
        raise LogError(f"{args.out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {args.out} (nodes {', '.join(str(n) for n in nodes)})")
    return 0


def add_dbc_parser(sub: Any) -> None:
    p = sub.add_parser("dbc", help="write the DBC of a config's drive frames")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="run config whose drive groups' frames (ids, nodes, scales) to describe"
        " (default: the default protocol's defaults)",
    )
    p.add_argument(
        "--bus",
        default=None,
        help="only the groups on this [buses.NAME] ('' for [bus]): one DBC per bus",
    )
    p.add_argument(
        "--out", type=Path, default=Path("hil_protocol.dbc"), help="(default: hil_protocol.dbc)"
    )
    p.set_defaults(func=cmd_dbc)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m hil.dbc OUT.dbc   (writes the default protocol)")
    write_dbc(WireConfig(), sys.argv[1])
