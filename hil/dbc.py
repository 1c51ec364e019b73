"""DBC description of the wire protocol, generated from :data:`hil.protocols.default.LAYOUTS`.

The DBC lets bus tools (``cantools``, SavvyCAN, candump decoders) show frames by
name; generating it from the codec's own tables means the two cannot drift.
``config/hil_protocol.dbc`` is the output for the default :class:`WireConfig`;
regenerate it with ``python -m hil.dbc config/hil_protocol.dbc``. cantools is
imported lazily so that :mod:`hil.protocols.default` stays dependency-free.
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from pathlib import Path
from typing import Any

from .protocols.default import LAYOUTS, Field, WireConfig, frame_ids

HOST = "HOST"


def _drive(node: int) -> str:
    return f"DRIVE_{node}"


def _signal(f: Field, start: int, cfg: WireConfig, receivers: list[str]) -> Any:
    from cantools.database.can import Signal
    from cantools.database.conversion import BaseConversion

    scale = getattr(cfg, f.scale_attr) if f.scale_attr else 1
    choices: OrderedDict[int, Any] | None = None
    lo, hi = f.lo, f.hi
    if f.choices is not None:
        choices = OrderedDict((int(m), m.name) for m in f.choices)
        lo, hi = min(choices), max(choices)
    return Signal(
        name=f.signal_name,
        start=start,
        length=f.bits,
        byte_order="little_endian",
        is_signed=f.signed,
        conversion=BaseConversion.factory(scale=scale, offset=0, choices=choices),
        minimum=lo * scale,
        maximum=hi * scale,
        unit=f.unit or None,
        comment=f.doc,
        receivers=receivers,
    )


def build_dbc(cfg: WireConfig) -> str:
    """The DBC text for ``cfg``: one message per frame kind and configured node."""
    from cantools.database import Database
    from cantools.database.can import Message, Node

    drives = [_drive(n) for n in cfg.node_ids]
    messages = []
    for (kind, node), arb in sorted(frame_ids(cfg).items(), key=lambda item: item[1]):
        layout = LAYOUTS[kind]
        if layout.from_host:
            sender, receivers = HOST, [_drive(node)] if layout.per_node else drives
        else:
            sender, receivers = _drive(node), [HOST]
        signals = []
        start = 0
        for f in layout.fields:
            if not f.reserved:
                signals.append(_signal(f, start, cfg, receivers))
            start += f.bits
        messages.append(
            Message(
                frame_id=arb,
                name=layout.frame_name(node),
                length=layout.packer.size,
                signals=signals,
                comment=layout.doc,
                senders=[sender],
            )
        )
    nodes = [Node(HOST, comment="the control host")]
    nodes += [Node(_drive(n), comment=f"drive of joint {i}") for i, n in enumerate(cfg.node_ids, 1)]
    db = Database(messages=messages, nodes=nodes, version="")
    return db.as_dbc_string().replace("\r\n", "\n")


def write_dbc(cfg: WireConfig, path: Path | str) -> Path:
    """Write :func:`build_dbc` to ``path`` (cp1252, the encoding DBC readers assume)."""
    path = Path(path)
    path.write_text(build_dbc(cfg), encoding="cp1252", newline="\n")
    return path


def config_wire(path: Path) -> WireConfig:
    """The ``[protocol]`` settings of a run config (ConfigError when it has none in use)."""
    from .errors import ConfigError
    from .runconfig import load_run_config
    from .templates import resolve

    wire = load_run_config(resolve(path)).sections.get("protocol")
    if not isinstance(wire, WireConfig):
        raise ConfigError(
            f"{path}: no drive speaks the default protocol ([protocol]); CiA 402 drives are "
            "described by their EDS"
        )
    return wire


def cmd_dbc(args: Any) -> int:
    """``hil dbc``: the DBC of the user's own ids, nodes and scales, not the defaults'."""
    from .errors import LogError

    wire = WireConfig() if args.config is None else config_wire(args.config)
    try:
        write_dbc(wire, args.out)
    except OSError as exc:
        raise LogError(f"{args.out}: cannot write: {exc.strerror or exc}") from None
    print(f"wrote {args.out} (nodes {', '.join(str(n) for n in wire.node_ids)})")
    return 0


def add_dbc_parser(sub: Any) -> None:
    p = sub.add_parser("dbc", help="write the DBC of a config's default-protocol settings")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="run config whose [protocol] ids, nodes and scales to describe (default: the"
        " protocol's defaults)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("hil_protocol.dbc"), help="(default: hil_protocol.dbc)"
    )
    p.set_defaults(func=cmd_dbc)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python -m hil.dbc OUT.dbc   (writes the default protocol)")
    write_dbc(WireConfig(), sys.argv[1])
