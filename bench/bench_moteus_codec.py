"""moteus frames per cycle: this stack's struct codec against mjbots' ``moteus`` package.

Per frame, µs: the host's position command with its query (``encode_position`` vs
``Controller.make_position(..., query=True)``, NOP padding not included for the
package), the reply's decode (``decode_reply`` vs ``moteus.protocol.parse_registers``),
and the package's whole ``parse_message`` as its transport uses it. The loop sends one
command and decodes one reply per servo and cycle, so a 6-servo arm at 400 Hz spends
6 × (encode + decode) of each 2.5 ms period here. Prints figures; asserts nothing::

    pip install moteus   # optional: without it only this stack's figures
    python bench/bench_moteus_codec.py [--n 20000]
"""

from __future__ import annotations

import argparse
import timeit

import can

from hil.protocols import moteus as mp


def per_call_us(fn, n: int) -> float:
    best = min(timeit.repeat(fn, number=n, repeat=5))
    return best / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20000, help="calls per timing")
    args = ap.parse_args()
    reply = mp.encode_reply(mp.Reply(10, 0.25, -1.5, 2.0, 24.0, 31.0, 0))
    rows = [
        (
            "struct codec: encode command",
            per_call_us(lambda: mp.encode_position(1.25, 15.0), args.n),
        ),
        ("struct codec: decode reply", per_call_us(lambda: mp.decode_reply(reply), args.n)),
        ("struct codec: parse any frame", per_call_us(lambda: mp.parse(reply), args.n)),
    ]
    try:
        import moteus
    except ImportError:
        print("moteus package not installed: its figures left out (pip install moteus)")
    else:
        c = moteus.Controller(id=1)
        msg = can.Message(arbitration_id=0x100, data=reply, is_fd=True)

        def pkg_encode() -> bytes:
            cmd = c.make_position(
                feedforward_torque=1.25, kp_scale=0.0, kd_scale=0.0, maximum_torque=15.0,
                query=True,
            )  # fmt: skip
            return bytes(cmd.data)

        rows += [
            ("moteus package: make_position", per_call_us(pkg_encode, args.n // 4)),
            ("moteus package: parse_registers",
             per_call_us(lambda: moteus.protocol.parse_registers(reply), args.n // 4)),
            ("moteus package: parse_message",
             per_call_us(lambda: moteus.protocol.parse_message(msg), args.n // 4)),
        ]  # fmt: skip
    for name, us in rows:
        print(f"{name:<36} {us:8.2f} us/frame")


if __name__ == "__main__":
    main()
