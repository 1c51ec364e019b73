"""The paper's three controllers behind one interface."""

from __future__ import annotations

from collections.abc import Sequence

from ..config import ControllerGains, L00Gains, SpsdcGaGains
from ..model import RobotModel
from .base import Controller
from .l00 import L00
from .sk97 import Sk97
from .spsdc_ga import SpsdcGa

__all__ = ["L00", "Controller", "Sk97", "SpsdcGa", "make_controller"]


def make_controller(
    model: RobotModel, gains: ControllerGains, period_s: float, q_d: Sequence[float]
) -> Controller:
    if isinstance(gains, SpsdcGaGains):
        return SpsdcGa(model, gains, period_s, q_d)
    if isinstance(gains, L00Gains):
        return L00(model, gains, period_s, q_d)
    return Sk97(model, gains, period_s, q_d)
