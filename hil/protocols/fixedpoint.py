"""Fixed-point fields of motor protocols that scale ``[lo, hi]`` onto ``bits`` (MIT, Robstride).

Both firmware families decode with ``x · (hi − lo) / (2^bits − 1) + lo`` in float32 and
encode by truncation, so no code decodes to 0 and the codes beside zero are
``∓span / (2^bits − 1) / 2``. :class:`TorqueField` picks, for a torque request, the code
whose decoded torque is nearest to but not larger in magnitude than the request (where a
code allows it): a sent torque never exceeds ``T_i``.
"""

from __future__ import annotations

import functools
import math
import struct
from array import array
from collections.abc import Callable

import numpy as np

from ..errors import ProtocolError

_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """``x`` rounded to float32, as the firmware holds it."""
    return float(_F32.unpack(_F32.pack(x))[0])


def uint_to_float(x: int, lo: float, hi: float, bits: int) -> float:
    """The firmware's decode, step by step in float32 (``math_ops.cpp``)."""
    span = f32(f32(hi) - f32(lo))
    return f32(f32(f32(f32(float(x)) * span) / f32(float((1 << bits) - 1))) + f32(lo))


@functools.lru_cache(maxsize=64)
def code_values(lo: float, hi: float, bits: int) -> array:
    """Every code's :func:`uint_to_float`, computed once per field in numpy float32 (each
    operation rounded as the firmware's C ``float``; 512 KiB for 16 bits): a reply's
    fields are decoded every cycle for every motor, by look-up."""
    f = np.float32
    codes = np.arange(1 << bits, dtype=f)
    values = codes * (f(hi) - f(lo)) / f((1 << bits) - 1) + f(lo)
    return array("d", values.astype(np.float64).tobytes())


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """The firmware's encode: truncation, and no range check (the caller must give one)."""
    span = f32(f32(hi) - f32(lo))
    return int(f32(f32(f32(f32(x) - f32(lo)) * f32(float((1 << bits) - 1))) / span))


class TorqueField:
    """A symmetric ``±t_max`` torque field of ``bits`` bits, as the firmware decodes it.

    ``table`` holds every code's torque (:func:`code_values`), so the search costs lookups.
    """

    def __init__(self, t_max: float, bits: int, what: str) -> None:
        self.t_max = t_max
        self.bits = bits
        self.top = (1 << bits) - 1
        self.what = what
        self.zero_hi = 1 << (bits - 1)  # smallest positive code
        self.zero_lo = self.zero_hi - 1  # smallest-magnitude negative one
        self.table = code_values(-t_max, t_max, bits)
        value: Callable[[int], float] = self.table.__getitem__
        self.value = value
        self.floor = max(abs(value(self.zero_lo)), value(self.zero_hi))

    def code(self, tau: float) -> int:
        """The code sent for torque ``tau`` (N m): never larger in magnitude than ``tau``
        where a code allows it (toward zero), and never beyond ``±t_max``."""
        t, top, value = self.t_max, self.top, self.value
        if not -t <= tau <= t:  # also NaN
            raise ProtocolError(f"{self.what}: torque {tau!r} N m outside ±{t:g} N m")
        if tau >= 0.0:
            x = min(top, int((tau + t) * top / (2 * t)))
            while x > self.zero_hi and value(x) > tau:
                x -= 1
            while x < top and value(x + 1) <= tau:
                x += 1
            return max(x, self.zero_hi)
        x = max(0, math.ceil((tau + t) * top / (2 * t)))
        while x < self.zero_lo and value(x) < tau:
            x += 1
        while x > 0 and value(x - 1) >= tau:
            x -= 1
        return min(x, self.zero_lo)
