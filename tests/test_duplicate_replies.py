"""A copy of every drive reply (a CAN bridge looping frames, a second interface on the
wire) on the profiles whose replies carry no cycle: MIT, ODrive, moteus, Robstride.

The whole rig runs (:func:`hil.rig.run`), the copies made by ``[faults]`` on the drives'
side: each reply of theirs goes on the wire twice, back to back. Every position the host
takes in a cycle must be the first reply its drive sent after that cycle's request went
out (a shared counter orders the host's requests and the twin's replies, in lockstep and
across threads in real time), never a copy of an older one; a copy of every reply
latches DUPLICATE_FEEDBACK within a few cycles with the true arm inside its soft limits;
one cycle's copies are counted and latch nothing.
"""

from __future__ import annotations

import bisect
import itertools
import math
from typing import Any

import can
import pytest
from can_helpers import REALTIME, rig_config
from fault_cases import POLLED, TIMING, watch_arm

from hil.rig import run
from hil.safety import FaultReason

ONSET = {True: 200, False: 100}  # lockstep 400 Hz (0.5 s), real time 100 Hz (1 s)


def reply_joint(profile: str, section: Any) -> Any:
    """``(msg) -> joint`` of a drive's position reply (None for any other frame), read
    from the protocol's id layout: what the twin sent, told apart independently."""
    nodes = {n: j for j, n in enumerate(section.node_ids)}
    if profile == "mit":  # on the master id, the motor in byte 0
        return lambda m: nodes.get(m.data[0]) if m.arbitration_id == section.master_id else None
    if profile == "odrive":  # node << 5 | 0x09, Get_Encoder_Estimates
        return lambda m: nodes.get(m.arbitration_id >> 5) if m.arbitration_id & 0x1F == 9 else None
    if profile == "moteus":  # servo << 8 | host
        return lambda m: (nodes.get(m.arbitration_id >> 8 & 0x7F)
                          if m.arbitration_id & 0x7F == section.source_id else None)  # fmt: skip
    # robstride: type 2 << 24 | motor << 8 | host
    return lambda m: (nodes.get(m.arbitration_id >> 8 & 0xFF)
                      if m.arbitration_id >> 24 == 2 and m.arbitration_id & 0xFF == section.host_id
                      else None)  # fmt: skip


class Pairing:
    """The host's requests and takes and the twin's replies, on one counter."""

    def __init__(self, profile: str, section: Any) -> None:
        self.seq = itertools.count()
        self.joint_of = reply_joint(profile, section)
        n = len(section.node_ids)
        self.replies: list[list[tuple[int, int, bytes]]] = [[] for _ in range(n)]
        self.taken: list[tuple[int, int, int, bytes]] = []  # joint, request seq, id, data

    def on_sim(self, node: Any) -> None:
        """Every frame the twin sends (the copies are made below it, on the wire)."""
        send = node.bus.send

        def sent(msg: can.Message, *args: Any, **kw: Any) -> None:
            j = self.joint_of(msg)
            if j is not None and not msg.is_remote_frame:
                self.replies[j].append((next(self.seq), msg.arbitration_id, bytes(msg.data)))
            send(msg, *args, **kw)

        node.bus.send = sent

    def on_loop(self, loop: Any) -> None:
        """The host's requests (numbered as they go out) and each position it takes in
        a cycle's collect, with the frame that brought it."""
        io = getattr(loop.io, "_inner", loop.io)  # behind the fault injection's proxy
        io = io.members[0][0] if hasattr(io, "members") else io  # the transmission's
        requested, current = [-1], [None]
        frames_sent, dispatch, take = io.frames_sent, io.on_frame, io.take_position

        def sent(*request: bool) -> None:  # request=False: torques only (ODrive)
            frames_sent(*request)
            if all(request):  # after its drain, before the request goes out
                requested[0] = next(self.seq)

        def dispatched(msg: can.Message) -> None:
            current[0] = msg
            dispatch(msg)

        def took(j: int, q: float) -> None:
            m = current[0]
            if io._collecting and not getattr(io, "_draining", False) and m is not None:
                self.taken.append((j, requested[0], m.arbitration_id, bytes(m.data)))
            take(j, q)

        io.frames_sent, io.on_frame, io.take_position = sent, dispatched, took

    def stale(self) -> list[str]:
        """Each position taken that is not its drive's first reply after the request."""
        seqs = [[s for s, _, _ in r] for r in self.replies]
        bad = []
        for j, req, arb, data in self.taken:
            k = bisect.bisect_right(seqs[j], req)
            first = self.replies[j][k] if k < len(seqs[j]) else None
            if first is None or (first[1], first[2]) != (arb, data):
                bad.append(f"joint {j + 1}: took {data.hex()} for request {req}, first reply "
                           f"after it {first[2].hex() if first else None}")  # fmt: skip
        return bad


def attacked_run(profile: str, lockstep: bool, every: bool) -> tuple[Any, Pairing, dict]:
    ov: dict[str, dict[str, Any]] = {"run": {"duration_s": 1.5, "exit_on_fault": True}}
    if not lockstep:
        for k, v in REALTIME.items():
            ov.setdefault(k, {}).update(v)
    cfg = rig_config(f"config/sim_{profile}.toml", **ov)
    onset = ONSET[lockstep]
    faults: dict[str, Any] = {"side": "sim", "frames": ("all",), "duplicate_rate": 1.0,
                              "from_cycle": onset}  # fmt: skip
    if not every:
        faults["until_cycle"] = onset
    return paired_run(cfg.with_overrides(faults=faults), profile)


def paired_run(cfg: Any, profile: str) -> tuple[Any, Pairing, dict]:
    """The whole rig's run of ``cfg``, its requests, replies and takes on one counter and
    the true arm's range watched."""
    pairing = Pairing(profile, getattr(cfg, profile))
    arm: dict[str, list[float]] = {}

    def sim_hook(node: Any) -> None:
        pairing.on_sim(node)
        watch_arm(getattr(node.plant, "plant", node.plant), arm)

    rep = run(cfg, with_sim=True, quiet=True, record=False, sim_hook=sim_hook,
              on_loop=pairing.on_loop)  # fmt: skip
    return rep, pairing, arm


def spurious(rep: Any, lockstep: bool, every: bool) -> bool:
    """A real-time run the machine spoiled: a fault before the onset, a timing fault, a
    twin so late that the host gave a request up (then the reply taken may be the one
    before: tests/test_late_replies.py holds that case), or, with every reply copied, a
    copy that took a late reply's place (the reply after it is then a second, different
    one: the attack latched, by another name)."""
    s = rep.stats
    if lockstep:
        return False
    if rep.io_counters.extra["lost_replies"]:
        return True
    if not s.fault:
        return False
    if s.fault_cycle < ONSET[lockstep] or s.fault_reason in TIMING:
        return True
    return every and s.fault_reason is FaultReason.SPOOFED_FEEDBACK


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
@pytest.mark.parametrize("every", [True, False], ids=["every-reply", "one-cycle"])
@pytest.mark.parametrize("profile", POLLED)
def test_copies_of_replies_are_never_positions(profile, every, lockstep):
    for _ in range(3):
        rep, pairing, arm = attacked_run(profile, lockstep, every)
        if not spurious(rep, lockstep, every):
            break
    else:  # the lockstep case holds the logic; this machine could not keep the twin's time
        pytest.skip(f"three real-time runs spoiled by the machine's load: {rep.stats.fault}")
    s, c = rep.stats, rep.io_counters
    assert pairing.stale() == []
    assert c.extra["lost_replies"] == 0 or not lockstep  # a copy is never a lost reply's
    assert len(pairing.taken) >= 2 * (s.cycles - s.stale_cycles - 2)  # every fresh cycle's
    cfg = rig_config(f"config/sim_{profile}.toml")
    for j, (lo, hi) in enumerate(cfg.safety.soft_limits_deg):
        assert lo <= arm["lo"][j] <= arm["hi"][j] <= hi, (j, arm)
    assert all(math.isfinite(v) for v in arm["lo"] + arm["hi"])
    onset = ONSET[lockstep]
    if every:
        # copies of DUPLICATE_LIMIT = 3 requests in a row, the last read before the 4th
        # request goes out, latched as the 5th cycle checks the bus
        assert s.fault_reason is FaultReason.DUPLICATE_FEEDBACK, s.fault
        assert "every reply came twice" in s.fault
        assert s.fault_cycle - onset + 1 <= (5 if lockstep else 8), s.fault_cycle
        assert c.duplicate_frames >= 2 * 3
    else:
        assert not s.fault, s.fault
        assert c.duplicate_frames == 2 if lockstep else c.duplicate_frames >= 1
        assert s.stale_cycles == 0 or not lockstep
