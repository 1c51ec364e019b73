"""The decoders' look-up tables against the firmware's decode computed step by step.

:func:`hil.protocols.fixedpoint.uint_to_float` is the firmware's ``uint_to_float``
(Katz's ``math_ops.cpp``, Robstride's ``uint16_to_float``) with every operation rounded to
float32 as C's ``float``; the tables the host decodes replies with must hold exactly its
value for every code of every field a motor model has.
"""

from __future__ import annotations

import pytest

from hil.protocols import mit, robstride
from hil.protocols.fixedpoint import code_values, uint_to_float

FIELDS = sorted(
    {(m.p_max, 16) for m in mit.MODELS.values()}
    | {(m.v_max, 12) for m in mit.MODELS.values()}
    | {(m.t_max, 12) for m in mit.MODELS.values()}
    | {(lim, 16) for m in robstride.MODELS.values() for lim in (m.p_max, m.v_max, m.t_max)}
)


@pytest.mark.parametrize(("lim", "bits"), FIELDS)
def test_every_code_decodes_as_the_firmware_does(lim, bits):
    table = code_values(-lim, lim, bits)
    assert len(table) == 1 << bits
    bad = [x for x in range(1 << bits) if table[x] != uint_to_float(x, -lim, lim, bits)]
    assert not bad, (lim, bits, bad[:5])


def test_a_replys_fields_come_from_the_tables():
    """An MIT reply and a Robstride feedback frame read through the tables give the
    reference decode of their codes."""
    m = mit.MODELS["AK80-9"]
    codec = mit.Codec(m)
    p, v, t = 0xBEEF, 0x9A5, 0x1C3
    data = bytes((7, p >> 8, p & 0xFF, v >> 4, (v & 0xF) << 4 | t >> 8, t & 0xFF))
    r = codec.decode_reply(data)
    assert (r.motor, r.p, r.v) == (
        7,
        uint_to_float(p, -m.p_max, m.p_max, 16),
        uint_to_float(v, -m.v_max, m.v_max, 12),
    )
    assert r.t == uint_to_float(t, -m.t_max, m.t_max, 12)
    rm = robstride.MODELS["RS03"]
    rc = robstride.Codec(rm)
    codes = (0x0001, 0xFFFE, 0x8123)
    data = b"".join(c.to_bytes(2, "big") for c in codes) + (300).to_bytes(2, "big")
    fb = rc.decode_feedback(robstride.make_id(robstride.FEEDBACK, 5, 0xFD), data)
    assert (fb.p, fb.v, fb.t) == tuple(
        uint_to_float(c, -lim, lim, 16) for c, lim in zip(codes, (rm.p_max, rm.v_max, rm.t_max))
    )
    assert fb.temp_c == pytest.approx(30.0)
