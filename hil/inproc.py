"""``hil_inproc``: an in-process python-can bus with optional synchronous delivery.

Like python-can's ``virtual`` bus (every bus on a channel sees every other's
frames), but a receiver may install a ``handler`` that is called in the
sender's thread. Lockstep runs use that to put the simulated drives inline
behind the host's sends: one thread, no hand-offs, the same frames, codec and
drive logic, deterministic and several times faster. Registered with
python-can as interface ``hil_inproc``.

The send path is on every control cycle, so it is kept lean: each bus's peer
tuple is rebuilt only when a bus on its channel opens or closes, a received copy is built slot
by slot instead of through ``Message.__init__`` (a quarter of the cost), and a
queued receiver is notified only when it is actually waiting.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

_CHANNELS: dict[Any, tuple[InProcBus, ...]] = {}
_LOCK = threading.Lock()
_new = can.Message.__new__
_Message = can.Message
_perf = time.perf_counter
_HANDLER_S = [0.0]  # seconds spent inside handlers, this process, all channels
_DEPTH = [0]  # handlers running, one inside another's send: only the outermost is timed


def handler_seconds() -> float:
    """Seconds spent so far inside inline handlers (the simulated drives' and plant's work).

    The loop subtracts the span of a cycle from its own to time the host's path alone. A
    handler that runs inside another's send (two inline nodes on one channel) is inside the
    outer one's span, counted once; inline nodes are one thread's (the loop's).
    """
    return _HANDLER_S[0]


def _set_channel(channel: Any, buses: tuple[InProcBus, ...]) -> None:
    """The channel's buses, each given the others (under ``_LOCK``): a send reads only its
    own tuple."""
    if buses:
        _CHANNELS[channel] = buses
    else:
        _CHANNELS.pop(channel, None)
    for bus in buses:
        bus._peers = tuple(b for b in buses if b is not bus)


class InProcBus(can.BusABC):
    def __init__(
        self, channel: Any = "hil", receive_own_messages: bool = False, **kwargs: Any
    ) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"hil in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.handler: Callable[[can.Message], None] | None = None
        # Frames that reach this bus while its handler runs wait for it to return: two
        # inline nodes answering each other's frames must not recurse without bound.
        self._pending: deque[can.Message] = deque()
        self._handling = False
        self._queue: deque[can.Message] = deque()
        self._ready = threading.Condition()
        self._waiters = 0  # receivers about to wait, counted under the condition's lock
        self._open = True
        self._peers: tuple[InProcBus, ...] = ()  # the channel's other buses
        with _LOCK:
            _set_channel(channel, (*_CHANNELS.get(channel, ()), self))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("bus is shut down")
        ts = time.time()
        channel = self.channel_id
        if self.receive_own_messages:
            self._deliver(msg, ts, channel, False)
        for bus in self._peers:
            bus._deliver(msg, ts, channel, True)

    def _deliver(self, msg: can.Message, timestamp: float, channel: Any, is_rx: bool) -> None:
        """A copy of ``msg`` to this bus's handler or queue: its own Message, built slot by
        slot, so a sender reusing ``msg`` cannot change it."""
        c = _new(_Message)
        c.timestamp = timestamp
        c.arbitration_id = msg.arbitration_id
        c.is_extended_id = msg.is_extended_id
        c.is_remote_frame = msg.is_remote_frame
        c.is_error_frame = msg.is_error_frame
        c.is_fd = msg.is_fd
        c.bitrate_switch = msg.bitrate_switch
        c.error_state_indicator = msg.error_state_indicator
        c.dlc = msg.dlc
        c.data = bytearray(msg.data)
        c.channel = channel
        c.is_rx = is_rx
        handler = self.handler
        if handler is not None:
            if self._handling:
                self._pending.append(c)
                return
            self._handling = True
            depth = _DEPTH
            depth[0] += 1
            t = _perf()
            try:
                handler(c)
                pending = self._pending
                while pending:
                    handler(pending.popleft())
            finally:
                self._handling = False
                depth[0] -= 1
                if not depth[0]:
                    _HANDLER_S[0] += _perf() - t
            return
        self._queue.append(c)
        if self._waiters:  # read after the append: a receiver that saw an empty queue waits
            with self._ready:
                self._ready.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Frames already queued are returned without the base class's timing and logging."""
        q = self._queue
        if q and self._filters is None:
            return q.popleft()
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        q = self._queue
        if q:
            return q.popleft(), False
        with self._ready:
            self._waiters += 1
            try:
                if not q and not self._ready.wait_for(lambda: bool(q), timeout):
                    return None, False
            finally:
                self._waiters -= 1
            return q.popleft(), False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            with _LOCK:
                _set_channel(
                    self.channel_id,
                    tuple(b for b in _CHANNELS.get(self.channel_id, ()) if b is not self),
                )
                self._peers = ()
        super().shutdown()
