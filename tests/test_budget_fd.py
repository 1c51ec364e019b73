"""The bus budget of CAN FD frames against frames built bit by bit from ISO 11898-1:2015.

Each frame here is its field list (SOF, identifier, RRS/SRR/IDE, FDF, res, BRS at the
nominal rate; ESI, DLC, data, stuff count, CRC at the data rate with bit rate switch),
with the stuffing rule applied literally to the stream SOF..data (after five equal bits
the complement), fixed stuff bits before the stuff count and after every fourth bit of
stuff count and CRC, then CRC delimiter, ACK, ACK delimiter, EOF and intermission. The
worst case a payload can reach is the greedy one (each free bit repeats the last bit
sent); :func:`hil.budget.frame_time_s` must bound it from above, and by no more than the
stuff bits it assumes where fixed bits of the frame rule them out.
"""

from __future__ import annotations

import pytest

from hil.budget import FD_LENGTHS, FrameSpec, frame_time_s

DLC = {n: i for i, n in enumerate(FD_LENGTHS)}
NOMINAL, DATA = 1_000_000, 5_000_000


def _bits(x: int, n: int) -> list[int]:
    return [(x >> (n - 1 - i)) & 1 for i in range(n)]


def frame_bits(
    ident: int, extended: bool, n_bytes: int, esi: int, greedy_id: bool
) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of the frame whose data maximise stuffing."""
    phase = [0, 0]
    last, run = -1, 0

    def send(b: int, p: int) -> None:
        nonlocal last, run
        phase[p] += 1
        run = run + 1 if b == last else 1
        last = b
        if run == 5:  # a stuff bit, the complement, starts a new run
            phase[p] += 1
            last, run = 1 - b, 1

    def free(b: int, p: int, greedy: bool) -> None:
        send(last if greedy and last >= 0 else b, p)

    send(0, 0)  # SOF
    for b in _bits(ident >> 18 if extended else ident, 11):
        free(b, 0, greedy_id)
    if extended:
        send(1, 0)  # SRR
        send(1, 0)  # IDE
        for b in _bits(ident & 0x3FFFF, 18):
            free(b, 0, greedy_id)
        send(0, 0)  # RRS
    else:
        send(0, 0)  # RRS
        send(0, 0)  # IDE
    for b in (1, 0, 1):  # FDF, res, BRS: the data rate from BRS's sample point
        send(b, 0)
    free(esi, 1, False)
    for b in _bits(DLC[n_bytes], 4):
        send(b, 1)
    for _ in range(8 * n_bytes):
        free(0, 1, True)
    crc = 17 if n_bytes <= 16 else 21
    fixed = 4 + crc  # stuff count (3 bits, parity) and CRC
    phase[1] += fixed + 1 + (fixed - 1) // 4  # a fixed stuff bit first, then every 4 bits
    phase[0] += 1 + 1 + 1 + 7 + 3  # CRC delimiter (counted at the nominal rate), ACK, EOF, IFS
    return phase[0], phase[1]


def worst_time(extended: bool, n_bytes: int) -> float:
    ids = [0, 0x7FF, 0x555, 0x0F0] if not extended else [0, 0x1FFFFFFF, 0x8001, 0x15555555]
    cands = [frame_bits(i, extended, n_bytes, e, False) for i in ids for e in (0, 1)]
    cands += [frame_bits(0, extended, n_bytes, e, True) for e in (0, 1)]
    cands += [frame_bits(0x7FF, extended, n_bytes, e, True) for e in (0, 1)]
    return max(n / NOMINAL + d / DATA for n, d in cands)


@pytest.mark.parametrize("extended", [False, True])
@pytest.mark.parametrize("n_bytes", FD_LENGTHS)
def test_fd_frame_time_bounds_the_worst_frame_tightly(extended, n_bytes):
    bound = frame_time_s(FrameSpec(n_bytes, extended=extended, fd=True, brs=True), NOMINAL, DATA)
    worst = worst_time(extended, n_bytes)
    assert bound >= worst
    # The bound takes one stuff bit per four bits of the arbitration field and of the data
    # phase; the fixed bits (RRS, IDE, FDF, res, BRS; SRR, IDE) break runs, which costs the
    # bound at most this much over the greedy frame: 1 nominal + 1 data bit (base), 4 + 1
    # (extended: SRR/IDE and RRS..BRS interrupt the 29-bit identifier's runs).
    slack = (4 if extended else 1) / NOMINAL + 1 / DATA
    assert bound - worst <= slack + 1e-12


def test_without_bit_rate_switch_the_whole_frame_is_at_the_nominal_rate():
    f = FrameSpec(64, fd=True, brs=False)
    assert frame_time_s(f, NOMINAL, DATA) == pytest.approx(frame_time_s(f, NOMINAL, NOMINAL))
    n, d = frame_bits(0, False, 64, 0, True)
    assert frame_time_s(f, NOMINAL, None) >= (n + d) / NOMINAL
