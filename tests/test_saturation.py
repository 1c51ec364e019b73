"""Definition 1 of the paper and the properties eq. (15) relies on."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.errors import ConfigError
from hil.saturation import LinTanh, Sat, Tanh, make_saturation

bounds = st.floats(min_value=1e-3, max_value=1e4)
reals = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
fractions = st.floats(min_value=0.01, max_value=0.99)


def all_kinds(m: float, frac: float):
    return [Sat(m), Tanh(m), LinTanh(m, frac * m)]


@given(bounds, fractions, reals)
def test_definition_1(m, frac, x):
    for s in all_kinds(m, frac):
        y = s(x)
        assert abs(y) <= m  # (b)
        if abs(x) > 1e-300:  # (a): ς σ(ς) > 0; subnormal x/M underflows to 0 in floats
            assert y != 0.0 and (y > 0) == (x > 0)
        assert s.bound == m


@given(bounds, fractions, reals, reals)
def test_nondecreasing_and_lipschitz_with_dmax(m, frac, a, b):
    lo, hi = min(a, b), max(a, b)
    for s in all_kinds(m, frac):
        assert s(lo) <= s(hi)
        # D+σ <= σ'_M implies |σ(b) - σ(a)| <= σ'_M |b - a|
        assert s(hi) - s(lo) <= s.dmax * (hi - lo) * (1 + 1e-12) + 1e-12


@given(bounds, fractions, reals, reals)
def test_adaptation_saturations_strictly_increasing(m, frac, a, b):
    """σ_a must be strictly increasing (paper, after eq. 7), where floats can tell."""
    s = LinTanh(m, frac * m)
    lo, hi = min(a, b), max(a, b)
    if hi - lo > 1e-6 * max(1.0, abs(lo), abs(hi)) and max(abs(lo), abs(hi)) < frac * m + 5 * m:
        assert s(lo) < s(hi)


@given(bounds, fractions, st.floats(min_value=-0.999, max_value=0.999))
def test_lintanh_inverse(m, frac, r):
    s = LinTanh(m, frac * m)
    y = r * m
    x = s.inverse(y)
    assert math.isclose(s(x), y, rel_tol=1e-9, abs_tol=1e-9 * m)


def test_lintanh_is_identity_inside_and_c1_at_the_knee():
    s = LinTanh(50.0, 45.0)  # M_a1, L_a1 = 0.9 M_a1 of the paper
    for x in (-45.0, -10.0, 0.0, 3.3, 45.0):
        assert s(x) == x
    h = 1e-6
    for knee in (45.0, -45.0):
        slope_out = (s(knee + h) - s(knee)) / h if knee > 0 else (s(knee) - s(knee - h)) / h
        assert slope_out == pytest.approx(1.0, abs=1e-5)
    assert s(1e9) == pytest.approx(50.0)
    assert s(-1e9) == pytest.approx(-50.0)


def test_inverse_outside_the_range_is_refused():
    with pytest.raises(ValueError):
        LinTanh(3.0, 2.7).inverse(3.0)
    with pytest.raises(TypeError):
        Sat(1.0).inverse(0.5)


def test_bad_parameters():
    with pytest.raises(ConfigError):
        Sat(0.0)
    with pytest.raises(ConfigError):
        LinTanh(1.0, 1.0)
    with pytest.raises(ConfigError):
        make_saturation("cubic", 1.0)
    with pytest.raises(ConfigError):
        make_saturation("lintanh", 1.0, 1.5)
