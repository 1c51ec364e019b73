"""Generalized saturation functions (Definition 1 of López-Araujo et al.).

A generalized saturation with bound ``M`` is non-decreasing, Lipschitz, satisfies
``s*σ(s) > 0`` for ``s != 0`` and ``|σ(s)| <= M``; its upper-right Dini derivative
is bounded by ``dmax`` (``σ'_M`` in the paper). They are plain-float callables
because they sit in the control loop's hot path.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

from .errors import ConfigError


class Saturation(ABC):
    """A scalar generalized saturation; ``bound`` is M and ``dmax`` is σ'_M."""

    bound: float
    dmax: float
    strictly_increasing: bool = False

    @abstractmethod
    def __call__(self, x: float) -> float: ...

    def inverse(self, y: float) -> float:
        raise TypeError(f"{type(self).__name__} is not invertible")


def _positive(name: str, value: float) -> float:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"saturation {name} must be a positive finite number, got {value!r}")
    return float(value)


class Sat(Saturation):
    """``M sat(x/M)``: the conventional saturation (paper eq. 15a, 15b)."""

    def __init__(self, bound: float) -> None:
        self.bound = _positive("bound", bound)
        self.dmax = 1.0

    def __call__(self, x: float) -> float:
        m = self.bound
        return m if x > m else (-m if x < -m else x)

    def __repr__(self) -> str:
        return f"Sat({self.bound:g})"


class Tanh(Saturation):
    """``M tanh(x/M)``: smooth, strictly increasing, unit slope at zero."""

    strictly_increasing = True

    def __init__(self, bound: float) -> None:
        self.bound = _positive("bound", bound)
        self.dmax = 1.0

    def __call__(self, x: float) -> float:
        return self.bound * math.tanh(x / self.bound)

    def inverse(self, y: float) -> float:
        if not -self.bound < y < self.bound:
            raise ValueError(f"{y} is outside the open range of {self!r}")
        return self.bound * math.atanh(y / self.bound)

    def __repr__(self) -> str:
        return f"Tanh({self.bound:g})"


class LinTanh(Saturation):
    """Identity on ``[-L, L]``, then a tanh tail towards ``±M`` (paper eq. 15c).

    Strictly increasing and C¹ (slope 1 on both sides of ``|x| = L``), which is
    what the adaptation saturations ``σ_a`` need.
    """

    strictly_increasing = True

    def __init__(self, bound: float, linear: float) -> None:
        self.bound = _positive("bound", bound)
        self.linear = _positive("linear limit L", linear)
        if not self.linear < self.bound:
            raise ConfigError(f"LinTanh needs 0 < L < M, got L={linear!r}, M={bound!r}")
        self.dmax = 1.0
        self._tail = self.bound - self.linear

    def __call__(self, x: float) -> float:
        lim = self.linear
        # min/max: rounding must never take |σ| past M (θ̂'s box is a safety bound).
        if x > lim:
            return min(self.bound, lim + self._tail * math.tanh((x - lim) / self._tail))
        if x < -lim:
            return max(-self.bound, -lim + self._tail * math.tanh((x + lim) / self._tail))
        return x

    def inverse(self, y: float) -> float:
        lim = self.linear
        if not -self.bound < y < self.bound:
            raise ValueError(f"{y} is outside the open range of {self!r}")
        if y > lim:
            return lim + self._tail * math.atanh((y - lim) / self._tail)
        if y < -lim:
            return -lim + self._tail * math.atanh((y + lim) / self._tail)
        return y

    def __repr__(self) -> str:
        return f"LinTanh({self.bound:g}, L={self.linear:g})"


def make_saturation(kind: str, bound: float, linear_fraction: float | None = None) -> Saturation:
    """Build a saturation from config words: ``sat``, ``tanh`` or ``lintanh``."""
    if kind == "sat":
        return Sat(bound)
    if kind == "tanh":
        return Tanh(bound)
    if kind == "lintanh":
        if linear_fraction is None or not 0.0 < linear_fraction < 1.0:
            raise ConfigError(f"lintanh needs a linear fraction in (0, 1), got {linear_fraction!r}")
        return LinTanh(bound, linear_fraction * bound)
    raise ConfigError(f"unknown saturation kind {kind!r} (expected sat, tanh or lintanh)")
