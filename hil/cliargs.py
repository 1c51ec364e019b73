"""Command-line argument types: a bad value is one line naming the option, exit 2.

argparse turns a type function's :class:`argparse.ArgumentTypeError` into
``argument --duration: ...``; :class:`Parser` raises that as a :class:`UsageError`
(a :class:`ConfigError`) instead of printing the usage and exiting, so the CLI reports
it like every other bad input.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from .errors import ConfigError

#: What ``--plot`` can write: matplotlib picks the format from the extension.
PLOT_SUFFIXES = (".png", ".pdf", ".svg")


class UsageError(ConfigError):
    """The command line itself is wrong (an unknown option, a value of the wrong kind)."""


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are exceptions, reported by ``hil.cli.main`` as one line."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def seconds(hi: float, zero: str = "") -> Callable[[str], float]:
    """A time in ``(0, hi]`` s, or ``[0, hi]`` when ``zero`` says what 0 means."""

    def parse(text: str) -> float:
        v = _number(text)
        if not ((v >= 0 if zero else v > 0) and v <= hi):
            span = f"[0, {hi:.10g}] s (0: {zero})" if zero else f"(0, {hi:.10g}] s"
            raise argparse.ArgumentTypeError(f"must be in {span}, got {text}")
        return v

    return parse


def finite(text: str) -> float:
    """Any finite number (a time into a log, which may be negative)."""
    return _number(text)


def positive(text: str) -> float:
    """A finite number > 0 (a rate factor)."""
    v = _number(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def port_number(text: str) -> int:
    """A TCP port, 0 (any free one) to 65535."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535, got {text}")
    return v


def plot_path(text: str) -> Path:
    """A plot file whose extension names a format matplotlib writes."""
    p = Path(text)
    if p.suffix.lower() not in PLOT_SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: the format is taken from the extension: use {', '.join(PLOT_SUFFIXES)}"
        )
    return p


def log_path(text: str) -> Path:
    """An MCAP log file (``--out``): a name ending in .mcap, not a folder."""
    p = Path(text)
    if p.suffix.lower() != ".mcap" or p.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: give a log file name ending in .mcap")
    return p


def rig_name(text: str) -> str:
    """One Zenoh key segment, as ``[telemetry] rig`` must be."""
    from .telemetry.config import TelemetryConfig

    try:
        TelemetryConfig(rig=text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text
