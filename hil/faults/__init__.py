"""Fault injection on the simulated rig: the ``[faults]`` table (:mod:`.table`), a faulty CAN
bus (:mod:`.faulty_bus`), the run's hooks (:mod:`.injector`), ``--inject`` (:mod:`.inject`).

Everything is off by default. :class:`FaultyBus` wraps any python-can bus (the host's,
the simulated drives', or both) and, for the frames that side sends, drops, delays,
duplicates, reorders or corrupts them, puts unknown ids and a babbling node on the wire,
and feeds error frames (bus-off) or send failures to the side it wraps. The simulated
drives' own faults (a drive faulting or rebooting, the node dying) are in
:mod:`firmware_sim.faults`; a second node on the bus (an impersonator, a second master)
is :mod:`hil.rogue`; the loop's (a stalled cycle, a non-finite controller state, a
stalled telemetry process, a full log disk) are installed by :class:`FaultInjector`,
which is what :func:`hil.rig.run` builds from ``cfg.faults``.

Triggers are control cycles (slot numbers: cycle ``k`` starts at ``t = k T_s``, in real
time and in lockstep alike); cycle 0 is start-up and is never disturbed. Each injection
announces itself once as an ``inject_<name>`` event (level ``warning``) in the loop's
event stream, so the log says what was injected and when; detection latency is the
latched fault's cycle minus that onset.
"""

from .faulty_bus import FaultCounters, FaultyBus
from .inject import apply_injections
from .injector import FaultInjector
from .table import CAN_ERR_BUSOFF, FRAME_KINDS, FaultConfig, InjectEvent

__all__ = [
    "CAN_ERR_BUSOFF",
    "FRAME_KINDS",
    "FaultConfig",
    "FaultCounters",
    "FaultInjector",
    "FaultyBus",
    "InjectEvent",
    "apply_injections",
]
