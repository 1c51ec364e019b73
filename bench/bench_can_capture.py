"""Per-frame cost of raw CAN capture (:mod:`hil.canlog`) in the loop's thread.

Sends the loop's frames (a SYNC and two 8-byte torques per cycle) on an in-process bus
with no receiver, bare and through :class:`CaptureBus`, and the ring's ``put`` alone; the
ring is drained between rounds as the recorder would. Prints microseconds per frame.

    python bench/bench_can_capture.py [--frames N]
"""

from __future__ import annotations

import argparse
import time

import can

import hil.inproc  # noqa: F401 - registers hil_inproc
from hil.canlog import CaptureBus, FrameRing


def per_frame_us(send: object, msgs: list[can.Message], rounds: int, drain: object) -> float:
    assert callable(send) and callable(drain)
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        for m in msgs:
            send(m)
        best = min(best, (time.perf_counter() - t) / len(msgs))
        drain()
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30000, help="frames per round (default 30000)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds; the best is printed")
    args = ap.parse_args()
    ring = FrameRing(args.frames)
    bare = can.Bus(interface="hil_inproc", channel="bench-capture")
    cap = CaptureBus(can.Bus(interface="hil_inproc", channel="bench-capture-2"), ring)
    kinds = [
        can.Message(arbitration_id=0x10, data=bytes(4), is_extended_id=False),
        can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x202, data=bytes(8), is_extended_id=False),
    ]
    msgs = [kinds[k % 3] for k in range(args.frames)]

    def drain() -> None:
        for _ in ring.drain():
            pass

    def nothing() -> None:
        pass

    b = per_frame_us(bare.send, msgs, args.rounds, nothing)
    c = per_frame_us(cap.send, msgs, args.rounds, drain)
    p = per_frame_us(lambda m: ring.put(0.0, m, 0, 0), msgs, args.rounds, drain)
    print(f"send, bare hil_inproc bus:        {b:6.3f} us/frame")
    print(f"send through CaptureBus:          {c:6.3f} us/frame (+{c - b:.3f} us)")
    print(f"FrameRing.put alone:              {p:6.3f} us/frame")
    print(f"dropped: {ring.dropped} (must be 0: drained between rounds)")
    bare.shutdown()
    cap.shutdown()
    ring.close()


if __name__ == "__main__":
    main()
