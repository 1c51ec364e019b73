"""One exception base for the whole stack.

Every error a user can cause or a rig can produce is a :class:`HilError`, so the
CLI can turn it into one line and a non-zero exit without a traceback. The
subclasses mix in the stdlib type a caller would naturally catch.
"""

from __future__ import annotations


class HilError(Exception):
    """Base of all errors raised on purpose by this package."""

    exit_code = 1


class ConfigError(HilError, ValueError):
    """A configuration file is malformed, incomplete or inconsistent."""

    exit_code = 2


class TuningError(ConfigError):
    """Gains break one of the paper's tuning inequalities (3a), (3b) or (5)."""


class ProtocolError(HilError, ValueError):
    """A CAN frame does not decode to a valid message."""


class BusError(HilError, OSError):
    """The CAN bus cannot be opened, written or read."""

    exit_code = 3


class FaultError(HilError, RuntimeError):
    """The safety layer latched a fault; nothing moves until an explicit reset."""

    exit_code = 4


class StartupError(HilError, RuntimeError):
    """The rig is not in a state that allows starting (drives missing, in fault, ...)."""

    exit_code = 5


class LogError(HilError, OSError):
    """A log cannot be written or read."""

    exit_code = 6


class CalibrationError(StartupError):
    """``hil calibrate`` could not measure a joint (it did not move, or no position came)."""
