"""The last set-point before every DISABLE is zero, on every profile and every way out.

The host once left the last cycle's torque in force until DISABLE arrived (a drive held
e.g. 29.7 N m until then, or until its watchdog if DISABLE was lost): no zero-torque
set-point preceded DISABLE at the end of a run, and after a fault reaction the DISABLE
went out before that cycle's zero torques. Each exit path runs on each drive profile in
lockstep; the host's joint I/O calls are recorded in order, and on the default protocol
and MIT a tap decodes every frame the wire carried.
"""

from __future__ import annotations

import os
import signal
from typing import Any

import can
import pytest
from can_helpers import REALTIME, SIM_CONFIGS, rig_config
from fault_cases import TIMING

from hil.protocols.default import Codec, Command, FrameKind
from hil.protocols.mit import EXIT_MOTOR_MODE, MODELS, SPECIAL
from hil.protocols.mit import Codec as MitCodec
from hil.rig import run

PROFILES = SIM_CONFIGS
AT = 60  # the cycle a signal, an exception or a fault comes at: the arm is moving by then
EXITS = ("end", "fault-zero", "fault-damping", "signal", "exception")


def _config(path: str, how: str, tap: bool = False) -> Any:
    over: dict[str, dict[str, Any]] = {"run": {"duration_s": 0.4, "inline_sim": not tap}}
    if how.startswith("fault"):
        damping = how == "fault-damping"
        over["safety"] = {
            "fault_reaction": "damping" if damping else "zero",
            "reaction_time_s": 0.02 if damping else 0.0,  # zero: DISABLE in the fault's cycle
            "damping": [20.0, 2.0],
            "damping_torque_max": [40.0, 4.0],
        }
    return rig_config(path, **over)


def _exit_hooks(how: str, calls: list[tuple[str, tuple[float, ...]]]) -> Any:
    """An ``on_loop`` recording the joint I/O's set-points and DISABLEs, in order, and
    bringing the exit ``how`` about at cycle :data:`AT`."""

    def on_loop(loop: Any) -> None:
        io = loop.io
        send, disable, begin = io.send_torques, io.disable, io.begin_cycle

        def send_torques(tau: Any, cycle: int) -> None:
            calls.append(("tau", tuple(tau)))
            send(tau, cycle)

        def disabled(timeout_s: float) -> None:
            calls.append(("disable", ()))
            disable(timeout_s)

        def begin_cycle(k: int) -> None:
            if k == AT and how == "signal":
                os.kill(os.getpid(), signal.SIGINT)  # handled in the main thread: loop.stop()
            begin(k)

        io.send_torques, io.disable, io.begin_cycle = send_torques, disabled, begin_cycle
        if how == "exception" or how.startswith("fault"):
            step, nan = loop.controller.step, [float("nan")] * loop.n

            def failing(q: Any) -> Any:
                if loop.stats.cycles < AT:
                    return step(q)
                if how == "exception":
                    raise RuntimeError("controller bug")
                return nan  # a non-finite output latches NON_FINITE, on every profile

            loop.controller.step = failing

    return on_loop


def _run(cfg: Any, how: str, **kw: Any) -> list[tuple[str, tuple[float, ...]]]:
    calls: list[tuple[str, tuple[float, ...]]] = []
    if how == "exception":
        with pytest.raises(RuntimeError, match="controller bug"):
            run(cfg, with_sim=True, quiet=True, record=False, on_loop=_exit_hooks(how, calls), **kw)
    else:
        report = run(
            cfg, with_sim=True, quiet=True, record=False, on_loop=_exit_hooks(how, calls), **kw
        )
        assert bool(report.stats.fault) == how.startswith("fault")
        assert bool(report.interrupted) == (how == "signal")
    return calls


@pytest.mark.parametrize("how", EXITS)
@pytest.mark.parametrize("profile", PROFILES)
def test_every_disable_follows_a_zero_set_point(profile: str, how: str) -> None:
    calls = _run(_config(PROFILES[profile], how), how)
    disables = [k for k, (what, _) in enumerate(calls) if what == "disable"]
    assert disables, calls[-3:]
    assert any(any(t) for what, t in calls if what == "tau")  # torque was applied: a test
    for k in disables:
        last = next(t for what, t in reversed(calls[:k]) if what == "tau")
        assert all(v == 0.0 for v in last), f"DISABLE after set-point {last} ({how})"


def _tap(cfg: Any) -> tuple[list[can.Message], Any]:
    """A sim hook opening a listener on the run's channel; its frames after the run."""
    box: dict[str, Any] = {"frames": []}

    def hook(node: Any) -> None:
        if "bus" not in box:
            box["bus"] = can.Bus(interface="virtual", channel=cfg.bus.channel)

    return box["frames"], (box, hook)


def _drain(box: dict[str, Any]) -> list[can.Message]:
    bus = box["bus"]
    while (m := bus.recv(timeout=0.1)) is not None:
        box["frames"].append(m)
    bus.shutdown()
    frames: list[can.Message] = box["frames"]
    return frames


def _default_wire(cfg: Any, frames: list[can.Message]) -> list[tuple[int, str, float]]:
    """(node, "tau" or "disable", torque) of every TORQUE frame and DISABLE, in wire order
    (a DISABLE is for every node)."""
    codec = Codec(cfg.protocol)
    out: list[tuple[int, str, float]] = []
    for m in frames:
        if m.arbitration_id == codec.cfg.command_id:
            msg = codec.decode(m.arbitration_id, m.data)
            if msg.command is Command.DISABLE:  # type: ignore[union-attr]
                out += [(n, "disable", 0.0) for n in cfg.protocol.node_ids]
            continue
        try:
            kind, node = codec.node_of(m.arbitration_id)
        except Exception:
            continue
        if kind is FrameKind.TORQUE:
            msg = codec.decode(m.arbitration_id, m.data)
            out.append((node, "tau", codec.raw_to_torque(msg.raw)))  # type: ignore[union-attr]
    return out


def _mit_wire(cfg: Any, frames: list[can.Message]) -> list[tuple[int, str, float]]:
    """(motor, "tau" or "disable", torque) of every MIT command and exit frame, in order."""
    mit = cfg.contexts()[0][1].section
    codecs = {n: MitCodec(MODELS[m]) for n, m in zip(mit.node_ids, mit.models)}
    out: list[tuple[int, str, float]] = []
    for m in frames:
        c = codecs.get(m.arbitration_id)
        if c is None or len(m.data) != 8:
            continue
        data = bytes(m.data)
        if data == EXIT_MOTOR_MODE:
            out.append((m.arbitration_id, "disable", 0.0))
        elif data not in SPECIAL:  # 12 bits hold no exact 0: the code of 0 N m is the zero
            t = 0.0 if data == c.encode_torque(0.0) else c.decode_command(data).t_ff
            out.append((m.arbitration_id, "tau", t))
    return out


@pytest.mark.parametrize("how", EXITS)
@pytest.mark.parametrize("profile", ["hil", "mit"])
def test_on_the_wire_the_torque_before_each_disable_is_zero(profile: str, how: str) -> None:
    cfg = _config(PROFILES[profile], how, tap=True)
    _, (box, hook) = _tap(cfg)
    _run(cfg, how, sim_hook=hook)
    frames = _drain(box)
    wire = (_default_wire if profile == "hil" else _mit_wire)(cfg, frames)
    nodes = {n for n, _, _ in wire}
    assert nodes
    for node in nodes:
        seq = [(what, t) for n, what, t in wire if n == node]
        assert any(t != 0.0 for what, t in seq if what == "tau")
        ks = [k for k, (what, _) in enumerate(seq) if what == "disable"]
        assert ks, f"node {node}: no DISABLE on the wire"
        for k in ks:
            before = [t for what, t in seq[:k] if what == "tau"]  # none: start-up's rest frame
            assert not before or before[-1] == 0.0, f"node {node}: {before[-3:]} before DISABLE"
        assert any(t for what, t in seq[: ks[-1]] if what == "tau")  # the run's own DISABLE


@pytest.mark.parametrize("profile", ["mit", "moteus", "odrive", "robstride"])
def test_the_zero_cycle_reads_the_last_answers_before_its_request(profile: str) -> None:
    """The shutdown's zero cycle is a cycle: it reads the last request's answers before
    its own goes out, so a run that ended cleanly gave no reply up (before, every MIT and
    Robstride run in real time counted each motor's last reply lost, and a drain later
    counted it stale). Real time, where replies take time to come; a run in which the
    machine's load held a reply up before the shutdown is run again (its own count then
    says nothing of the shutdown's)."""
    realtime = {**REALTIME["run"], "duration_s": 0.3}
    before: dict[str, int] = {}

    def on_loop(loop: Any) -> None:
        shutdown = loop.shutdown

        def counted() -> None:
            c = loop.io.counters
            before.update(c.extra, stale=c.stale_frames)
            shutdown()

        loop.shutdown = counted

    for _ in range(3):
        before.clear()

        cfg = rig_config(PROFILES[profile], run=realtime, gains=REALTIME["gains"])
        rep = run(cfg, with_sim=True, quiet=True, record=False, on_loop=on_loop)
        s = rep.stats
        if not before.get("lost_replies") and not (s.fault and s.fault_reason in TIMING):
            break  # else the machine's load held a reply up, or faulted the run: again
    else:
        pytest.skip(f"three real-time runs spoiled by the machine's load: {before}")
    c = rep.io_counters
    assert before, "the shutdown never ran"
    assert not rep.stats.fault, rep.stats.fault
    assert (c.extra["lost_replies"], c.stale_frames) == (
        before["lost_replies"], before["stale"]), c  # fmt: skip
