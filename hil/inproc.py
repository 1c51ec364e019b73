"""``hil_inproc``: an in-process python-can bus with optional synchronous delivery.

Like python-can's ``virtual`` bus (every bus on a channel sees every other's
frames), but a receiver may install a ``handler`` that is called in the
sender's thread. Lockstep runs use that to put the simulated drives inline
behind the host's sends: one thread, no hand-offs, the same frames, codec and
drive logic, deterministic and several times faster. Registered with
python-can as interface ``hil_inproc``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can

_CHANNELS: dict[Any, list[InProcBus]] = {}
_LOCK = threading.Lock()


class InProcBus(can.BusABC):
    def __init__(
        self, channel: Any = "hil", receive_own_messages: bool = False, **kwargs: Any
    ) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"hil in-process channel {channel!r}"
        self.receive_own_messages = receive_own_messages
        self.handler: Callable[[can.Message], None] | None = None
        self._queue: deque[can.Message] = deque()
        self._ready = threading.Condition()
        self._open = True
        with _LOCK:
            _CHANNELS.setdefault(channel, []).append(self)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("bus is shut down")
        ts = time.time()
        for bus in tuple(_CHANNELS.get(self.channel_id, ())):
            if bus is self and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=ts,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                dlc=msg.dlc,
                data=bytes(msg.data),
                channel=self.channel_id,
                is_rx=bus is not self,
                check=False,
            )
            bus._deliver(copy)

    def _deliver(self, msg: can.Message) -> None:
        if self.handler is not None:
            self.handler(msg)
            return
        with self._ready:
            self._queue.append(msg)
            self._ready.notify()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        q = self._queue
        if q:
            return q.popleft(), False
        with self._ready:
            if not q and not self._ready.wait_for(lambda: bool(q), timeout):
                return None, False
            return q.popleft(), False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            with _LOCK:
                peers = _CHANNELS.get(self.channel_id, [])
                if self in peers:
                    peers.remove(self)
                if not peers:
                    _CHANNELS.pop(self.channel_id, None)
        super().shutdown()
