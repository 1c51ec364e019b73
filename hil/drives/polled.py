"""Drives without SYNC: positions that arrive after the cycle's frames went out.

A request/response drive (MIT) answers each command with a measurement; a drive with
cyclic feedback (ODrive's encoder estimates) sends one per period. Either way the frames
sent at cycle k bring the positions of cycle k + 1: a reading that arrives between
``send_torques`` and the next ``begin_cycle`` is kept for that cycle, one that arrives
during ``collect`` counts at once. A cycle in which nothing went out (a dry run) asks
for fresh readings with the profile's :meth:`PolledIO.poll`.

The replies carry no sequence number, so a reply is paired with its request by order and
by when it is read (:meth:`PolledIO.requested`, :meth:`PolledIO.paired`): a drive answers
its requests in order, one reply each. Before a request goes out, everything queued is
read (:meth:`PolledIO.frames_sent`) and none of it can be taken for the new request's
answer. What is read there answered an earlier request: a reply that came after its
cycle's deadline (counted stale, its position never used) or a copy of a reply already
taken. A copy (a CAN bridge looping frames, a second interface on the wire, CAN's own
double reception after an error in a frame's last bit) is counted (``duplicate_frames``);
copies of one drive's replies for :data:`DUPLICATE_LIMIT` requests in a row latch
DUPLICATE_FEEDBACK: another node repeats that drive's frames, and a copy that came a
little later would be taken for the next request's answer, with nothing in it to tell.

A request still unanswered when the next goes out is given up (``lost_replies``), but its
reply may yet come, late (a drive or a bus held up for more than a period): the first reply
after the new request is taken for the new request's answer, and one more reply, for each
request given up, is expected (``late_replies``: counted stale, never a position, never
compared), as many as the loop tolerates cycles without a position
(:meth:`PolledIO.expect_lag`, the run's ``safety.stale_limit``). Without that, a late reply
taken for the next request's answer made that request's own reply "a second, different
one": a slow drive latched SPOOFED_FEEDBACK. The replies expected stay expected until they
come: a drive that keeps lagging answers each request before the next goes out, and the
backlog comes only when it catches up. Another node's frames after a reply truly lost may
take their place (as many, at most): none of them is a position, and a copy or a forgery
after them is caught as before.

Request/response drives (:class:`RequestIO`: MIT, Robstride, moteus) also share their
start-up: every mode change is one frame to each drive, done once each has answered.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from collections import deque
from collections.abc import Sequence
from typing import Any, Generic, TypeVar

import can

from ..errors import StartupError
from ..plugins import LoopTiming
from ..protocols.state import DriveState
from ..safety import FaultReason
from .base import JointIO

_F = TypeVar("_F")

#: Requests in a row whose replies from one drive came twice before DUPLICATE_FEEDBACK
#: latches. One copy is CAN's double reception (a receiver that took a frame before an
#: error in its last bit made the sender repeat it) or a glitch; three in a row on the
#: same drive is a node repeating its frames. Drained before each request, a copy is never
#: a position, so the few cycles to decide cost nothing.
DUPLICATE_LIMIT = 3
#: The most frames one drain before a request reads: a babbling node cannot hold the loop
#: there (what is left is read by the next collect, as before the drain).
_DRAIN_MAX = 256
#: The fewest replies of given-up requests expected at once (and requests unanswered kept);
#: a run expects as many as its loop tolerates cycles without a position
#: (:meth:`PolledIO.expect_lag`): a drive held up longer latches FEEDBACK_LOST first, and
#: later replies than that were lost, so frames after them are another node's.
LATE_REQUESTS = 4
#: While an exchange of start-up, enable, disable or reset waits, its frame goes out again
#: this often to the drives that have not answered: a drive powered on (or its twin
#: started) after the first frame answers the next. Each frame is a mode change the drive
#: makes once however often it hears it.
ASK_AGAIN_S = 0.5


#: A request/response drive's loop timing (MIT, moteus, Robstride): command k's reply is
#: cycle k+1's position, so the torque computed from a sample acts from the next command
#: on, one period after its sample (README, the cycle).
REQUEST_RESPONSE = LoopTiming(1, 0, "request/response: command k's reply is cycle k+1's position")


class PolledIO(JointIO):
    nodes: Sequence[int]  # each joint's drive, by its node id
    unit = "drive"  # what start-up errors call a drive: motor, servo, axis
    reply_name = "reply"  # what a drive answers with, as errors name it: "MIT reply"

    def __init__(self, bus: can.BusABC, n: int, joints: Sequence[int] | None = None) -> None:
        super().__init__(bus, n, joints)
        self._arrived = [False] * n  # a reading since the last frames, not yet a cycle's
        self._none_arrived = [False] * n
        self._next_q = [0.0] * n
        self._collecting = False
        self._sent = False  # frames went out since the last begin_cycle
        self._draining = False  # reading what came before a request: no position taken
        self._awaited = False  # a collect waited since the last request (the shutdown's
        # zero cycle has none: its replies, read as the DISABLE goes out, are not late)
        self._copied = [False] * n  # a copy of the drive's reply since its last request
        self._copy_run = [0] * n  # requests in a row whose reply came twice
        #: Per drive, the kinds of our requests not yet answered, oldest first.
        self._pending: list[deque[int]] = [deque() for _ in range(n)]
        self._answered: list[object] = [None] * n  # the reply taken for the newest
        self._late = [0] * n  # replies of requests given up that may still come
        self._late_limit = LATE_REQUESTS
        for key in ("lost_replies", "late_replies", "unsolicited_replies"):
            self.counters.extra[key] = 0

    @abstractmethod
    def poll(self) -> None:
        """Ask every drive for a reading without changing what it does."""

    @abstractmethod
    def state_text(self, j: int) -> str:
        """Drive ``j``'s state, once heard, as start-up errors name it."""

    def _states(self) -> str:
        """Each drive's state as start-up errors name it."""
        return ", ".join(
            f"{self.label(i)} ({self.unit} {n}): "
            + (self.state_text(i) if self.heard[i] else "silent")
            for i, n in enumerate(self.nodes)
        )

    def frames_sent(self, request: bool = True) -> None:
        """This cycle's frames are going out: readings from here on are the next cycle's.

        Before a ``request`` (frames the drives answer), what is queued is read first and
        the copies since the last request are counted.
        """
        if request:
            self._drain()
            self._count_copies()
            self._awaited = False
            self.asked_at = time.perf_counter()
        self._collecting = False
        self._sent = True
        self._arrived[:] = self._none_arrived

    def _drain(self) -> None:
        """Read everything queued: the answers of earlier requests, which none of the next
        request's may be taken for (the next collect would otherwise start with them)."""
        recv, dispatch = self.bus.recv, self.on_frame
        self._draining = True
        try:
            for _ in range(_DRAIN_MAX):
                msg = recv(0.0)
                if msg is None:
                    break
                dispatch(msg)
        finally:
            self._draining = False

    def expect_lag(self, cycles: int) -> None:
        self._late_limit = max(LATE_REQUESTS, cycles)

    def requested(self, j: int, kind: int = 0, supersede: bool = True) -> None:
        """A frame drive ``j`` answers goes out (``kind``: what :meth:`paired` returns for
        its reply). With ``supersede``, requests it has not answered are given up: their
        replies, if they still come, are late (a mode change does not: each is answered)."""
        pending = self._pending[j]
        if supersede and pending:
            self._give_up(j)
        elif len(pending) >= self._late_limit:
            pending.popleft()
        pending.append(kind)
        self._answered[j] = None

    def _give_up(self, j: int) -> None:
        """Drive ``j``'s unanswered requests are lost; their replies, if they come, late."""
        pending = self._pending[j]
        lost = len(pending)
        self.counters.extra["lost_replies"] += lost
        self._late[j] = min(self._late[j] + lost, self._late_limit)
        pending.clear()

    def paired(self, j: int, reply: object) -> int | None:
        """The kind of our request that ``reply`` (what identifies it: its decoded fields)
        from drive ``j`` answers, or None where it answers none: a late reply of a request
        given up, a reply before any request, a copy of the one taken (counted, see
        :meth:`duplicate`) or a second, different one (SPOOFED_FEEDBACK)."""
        pending = self._pending[j]
        if pending:
            self._answered[j] = reply
            return pending.popleft()
        extra = self.counters.extra
        if self._late[j]:
            self._late[j] -= 1
            extra["late_replies"] += 1
            self.counters.stale_frames += 1
        elif self._answered[j] is None:
            extra["unsolicited_replies"] += 1
            self.counters.stale_frames += 1
        elif self._answered[j] != reply:
            self.spoofed(
                j,
                f"{self.label(j)}: a second, different {self.reply_name} from "
                f"{self.unit} {self.nodes[j]} for one request",
            )
        else:
            self.duplicate(j)
        return None

    def duplicate(self, j: int) -> None:
        """A reply identical to the one taken for drive ``j``'s request: a copy."""
        self.counters.duplicate_frames += 1
        self._copied[j] = True

    def _count_copies(self) -> None:
        """A drive whose replies came twice for :data:`DUPLICATE_LIMIT` requests in a row
        latches DUPLICATE_FEEDBACK naming it; a warning for each request while it goes on
        (latched again after a reset)."""
        copied, run = self._copied, self._copy_run
        for j in range(self.n):
            if not copied[j]:
                run[j] = 0
                continue
            copied[j] = False
            run[j] += 1
            if run[j] >= DUPLICATE_LIMIT:
                self.report_bus_fault(
                    FaultReason.DUPLICATE_FEEDBACK,
                    j,
                    "duplicate_feedback",
                    f"{self.label(j)} ({self.unit} {self.nodes[j]}): every reply came twice, "
                    f"{DUPLICATE_LIMIT} requests in a row: another node repeats the drive's "
                    "frames (a CAN bridge looping them, a second interface on the wire)",
                )

    def take_position(self, j: int, q: float) -> None:
        if self._draining:  # it answered an earlier request: superseded, or late
            if self._awaited:  # after the collect that waited for it
                self.counters.stale_frames += 1
            return
        if self._collecting:
            self.q[j] = q
            if not self.fresh[j]:
                self.fresh[j] = True
                self._n_fresh += 1
        else:
            self._next_q[j] = q
            self._arrived[j] = True

    def begin_cycle(self, cycle: int) -> None:
        if not self._sent:
            self.poll()
        self._sent = False
        n_fresh = 0
        for j in range(self.n):
            got = self._arrived[j]
            self.fresh[j] = got
            if got:
                self.q[j] = self._next_q[j]
                n_fresh += 1
        self._n_fresh = n_fresh
        self._collecting = True

    def collect(self, cycle: int, timeout_s: float) -> bool:
        self._awaited = True  # a reply read after this, in a drain, came past its deadline
        return super().collect(cycle, timeout_s)


class RequestIO(PolledIO, Generic[_F]):
    """A drive that answers each frame of ours: start-up, enable, disable and reset send
    the profile's frame (of type ``_F``) to every drive and wait for all the answers.

    The profile names its frames and the words of its errors in the class attributes
    below, and sends a frame to every drive in :meth:`to_every_drive`.
    """

    rest_frame: _F  # no torque, answered like any frame: start-up's first, disable's
    enable_frame: _F  # into the mode that obeys commands
    reset_frame: _F  # out of a fault (where the protocol can), without torque
    enabled_mode: str  # the mode the enable frame asks for: "motor mode"
    fault_word = "a fault"  # what a drive that stays faulted after a reset reports
    hint: str  # what to check when none answers at start-up; ``{cfg}`` is the profile's table
    cfg: Any  # the profile's table

    #: This host enabled the drives and has not disabled them since: torque frames go out.
    _host_enabled = False

    @abstractmethod
    def to_every_drive(self, frame: _F) -> None:
        """``frame`` to every drive (this cycle's frames: :meth:`frames_sent`)."""

    @abstractmethod
    def send_torque_frames(self, tau: Sequence[float]) -> None:
        """One torque frame per drive."""

    def send_torques(self, tau: Sequence[float], cycle: int) -> None:
        """Torque frames only while the drives are ours, enabled: after :meth:`disable` (a
        fault reaction over) the loop's zero torques go out as :meth:`poll`. A torque frame
        may itself enable a drive that is at rest (moteus: a position-mode command)."""
        if self._host_enabled:
            self.send_torque_frames(tau)
        else:
            self.poll()

    def _answered_all(self) -> bool:
        return not any(self._pending)

    def exchange(self, frame: _F, timeout_s: float) -> bool:
        """``frame`` to every drive until each has answered it (True) or ``timeout_s`` has
        passed; sent again every :data:`ASK_AGAIN_S` while one has not."""
        end = time.monotonic() + timeout_s
        while True:
            self.to_every_drive(frame)
            left = end - time.monotonic()
            if self.wait_until(self._answered_all, min(ASK_AGAIN_S, max(left, 0.0))):
                return True
            if left <= ASK_AGAIN_S:
                return False
            for j in range(self.n):
                if self._pending[j]:
                    self._give_up(j)

    def enter_mode(self, timeout_s: float) -> bool:
        """The enable exchange; whether every drive answered."""
        return self.exchange(self.enable_frame, timeout_s)

    def startup(self, timeout_s: float, enable: bool) -> None:
        """The rest frame first: every drive heard and its position read without any
        torque, none in fault."""
        self._host_enabled = False
        if not self.exchange(self.rest_frame, timeout_s):
            hint = self.hint.format(cfg=self.cfg)
            raise StartupError(
                f"no {self.reply_name} within {timeout_s:g} s: {self._states()}; {hint}"
            )
        if self.drive_fault is not None:
            raise StartupError(f"{self.unit}s not ready: {self.drive_fault.text}")
        if enable:
            self.enable(timeout_s)

    def enable(self, timeout_s: float) -> None:
        """Every drive answered, ENABLED, none in fault; otherwise refused."""
        if (
            not self.enter_mode(timeout_s)
            or self.drive_fault is not None
            or any(s is not DriveState.ENABLED for s in self.drive_state)
        ):
            why = self.drive_fault.text if self.drive_fault else self._states()
            raise StartupError(f"{self.unit}s did not enter {self.enabled_mode}: {why}")
        self._host_enabled = True

    def disable(self, timeout_s: float) -> None:
        self._host_enabled = False
        self.exchange(self.rest_frame, timeout_s)

    def reset(self, timeout_s: float) -> None:
        """The host forgets its fault; a drive whose fault persists reports it again."""
        self.clear_fault()
        self.exchange(self.reset_frame, timeout_s)
        if self.drive_fault is not None:
            text = self.drive_fault.text
            raise StartupError(f"{self.unit}s still report {self.fault_word}: {text}")

    def set_zero_all(self, frame: _F, timeout_s: float) -> bool:
        """The profile's set-zero ``frame`` to every drive; refused while one is enabled."""
        if any(s is DriveState.ENABLED for s in self.drive_state):
            raise StartupError(f"set zero refused: {self.unit}s are in {self.enabled_mode}")
        return self.exchange(frame, timeout_s)
