"""The plug-in API: everything a drive profile, a controller or a robot model needs.

A plug-in package registers through entry points (``hil.drive_profiles``,
``hil.controllers``, ``hil.robot_models``; docs/extending.md) and imports from here
alone; the simulated twin of a drive profile imports :mod:`firmware_sim.extend`. The rest
of ``hil`` is internal: its modules may move, and nothing a plug-in needs starts with an
underscore.

Versioning (:data:`API_VERSION`, ``(major, minor)``): a minor version adds names; a name
is removed or changed only in a major version, after at least one minor version in which
using it warns (:class:`DeprecationWarning`, naming what replaces it), as python-can's
``deprecated_args_alias`` does. 1.0 renamed the hooks 0.x spelled with an underscore:
:meth:`JointIO.on_frame` (was ``_dispatch``); the twin's ``integrate_to``,
``advance_realtime``, ``watchdogs``, ``expire`` and ``from_host``; 0.x's names still work
and warn, until 2.0. 1.0 also opened :class:`RequestIO` (a drive that answers each frame
of ours) and :class:`PolledIO` (replies paired with requests by time), their hooks named
without the underscore they had inside the package, and the frame layouts a profile
declares for ``hil dbc`` (:class:`FrameLayout`, :class:`SignalLayout`, :class:`BusNode`).
"""

from __future__ import annotations

from .budget import FrameSpec
from .canids import ROLES, CanId
from .catalogue import HOST, BusNode, FrameLayout, SignalLayout
from .config import RobotConfig, Vec, all_positive, require, same_length
from .controllers.base import Controller, Gains
from .drives.base import (
    IOCounters,
    JointIO,
    check_motor_torque,
    check_position_range,
    check_torque_range,
)
from .drives.polled import REQUEST_RESPONSE, PolledIO, RequestIO
from .errors import (
    BusError,
    ConfigError,
    HilError,
    ProtocolError,
    StartupError,
    TuningError,
)
from .model import RobotModel, make_model
from .plugins import (
    API_VERSION,
    ControllerPlugin,
    DriveContext,
    DriveProfile,
    LoopTiming,
    RobotModelPlugin,
)
from .protocols.default import FaultCode
from .protocols.state import DriveState
from .saturation import Sat
from .tuning import TuningReport

__all__ = [
    "API_VERSION",
    "HOST",
    "REQUEST_RESPONSE",
    "ROLES",
    "BusError",
    "BusNode",
    "CanId",
    "ConfigError",
    "Controller",
    "ControllerPlugin",
    "DriveContext",
    "DriveProfile",
    "DriveState",
    "FaultCode",
    "FrameLayout",
    "FrameSpec",
    "Gains",
    "HilError",
    "IOCounters",
    "JointIO",
    "LoopTiming",
    "PolledIO",
    "ProtocolError",
    "RequestIO",
    "RobotConfig",
    "RobotModel",
    "RobotModelPlugin",
    "Sat",
    "SignalLayout",
    "StartupError",
    "TuningError",
    "TuningReport",
    "Vec",
    "all_positive",
    "check_motor_torque",
    "check_position_range",
    "check_torque_range",
    "make_model",
    "require",
    "same_length",
]
