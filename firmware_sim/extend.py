"""The plug-in API of the simulator: what a drive profile's simulated twin needs.

A twin serves one drive group on the bus (:class:`BusNode`: the time base, lockstep
steps, real-time integration with each watchdog cut at its own deadline, the heartbeat
schedule, the bus loop), its drives' state machine (:class:`Drive`), and counts what it
saw (:class:`NodeCounters`). Versioned with the host's plug-in API
(:data:`hil.plugins.API_VERSION`, re-exported by both), under the same deprecation policy.
"""

from __future__ import annotations

from hil.plugins import API_VERSION

from .bus_node import BusNode, NodeTiming, TimeMode
from .drive import Drive, Event, Setpoint
from .node import NodeCounters
from .plant import Plant

__all__ = [
    "API_VERSION",
    "BusNode",
    "Drive",
    "Event",
    "NodeCounters",
    "NodeTiming",
    "Plant",
    "Setpoint",
    "TimeMode",
]
