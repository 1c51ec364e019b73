"""The two-process rig of the vcan stage, shared by its modules: ``hil sim`` and ``hil run``
as separate ``python -m hil.cli`` processes on vcan0, a per-test config written from a
shipped one, the bus watched through candump's log, the sim's final report.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config"
TIMEOUT = float(os.environ.get("VCAN_TEST_TIMEOUT", "120"))
#: Keys that name a file relative to the config: made absolute in the copy in tmp_path.
_PATH_KEYS = (("run", "robot"), ("run", "controller"), ("cia402", "eds"))

# Generous wall-clock timeouts for a slow, software-emulated guest on a loaded machine (a
# lockstep cycle normally takes milliseconds).
LOCKSTEP = {
    "run": {"lockstep_rx_timeout_s": 10.0, "startup_timeout_s": 90.0, "shutdown_timeout_s": 5.0},
    "sim": {"silence_timeout_s": 60.0},
    "telemetry": {"start_timeout_s": 120.0},  # the log's recorder process: 20 s is too short
}
VCAN_BUS = {"bus": {"interface": "socketcan", "channel": "vcan0"}}


# --------------------------------------------------------------------------- configs


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {v!r}")


def merged(*layers: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The sections of ``layers``, later keys winning."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for name, fields in layer.items():
            out.setdefault(name, {}).update(fields)
    return out


def write_config(
    path: Path, base: Path, drop: tuple[str, ...] = (), **sections: dict[str, Any]
) -> Path:
    """``base`` without its tables ``drop``, with ``sections`` merged in, its file names
    made absolute, logs beside it."""
    data = {k: v for k, v in tomllib.loads(base.read_text()).items() if k not in drop}
    for section, key in _PATH_KEYS:
        if key in data.get(section, {}):
            data[section][key] = str((base.parent / data[section][key]).resolve())
    data.setdefault("log", {})["dir"] = str(path.parent)
    sections = dict(sections)
    gains = sections.pop("controller", None)
    if gains:  # the controller file's fields replaced, in a copy beside the config
        ctrl = tomllib.loads(Path(data["run"]["controller"]).read_text())
        ctrl["controller"].update(gains)
        copy = path.with_name(f"{path.stem}_controller.toml")
        copy.write_text(
            "[controller]\n"
            + "".join(f"{k} = {_toml_value(v)}\n" for k, v in ctrl["controller"].items())
        )
        data["run"]["controller"] = str(copy)
    for name, fields in sections.items():
        data.setdefault(name, {}).update(fields)
    lines = []
    for name, fields in data.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def load_cfg(path: Path):
    from hil.runconfig import load_run_config

    return load_run_config(path)


# --------------------------------------------------------------------------- processes


class HilProcess:
    """``python -m hil.cli ARGS`` in its own session, stdout and stderr into files."""

    def __init__(self, name: str, args: list[str], cwd: Path) -> None:
        self.name = name
        self.out_path = cwd / f"{name}.stdout"
        self.err_path = cwd / f"{name}.stderr"
        with self.out_path.open("wb") as out, self.err_path.open("wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hil.cli", *args],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=err,
                cwd=cwd,
                start_new_session=True,  # its own process group: cleanup() reaches its children
            )

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def describe(self) -> str:
        def tail(text: str) -> str:
            return "\n".join(text.splitlines()[-25:])

        return (
            f"--- {self.name} (pid {self.pid}, exit {self.proc.poll()}) stdout:\n"
            f"{tail(self.stdout())}\n--- {self.name} stderr:\n{tail(self.stderr())}"
        )

    def wait(self, timeout: float = TIMEOUT) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} did not exit within {timeout:g} s\n{self.describe()}")

    def kill(self, sig: signal.Signals) -> None:
        """``sig`` to this process only (not its children)."""
        os.kill(self.pid, sig)

    def cleanup(self) -> None:
        """SIGKILL whatever is left of the process group (e.g. an orphaned telemetry child)."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.pid, signal.SIGKILL)
        self.proc.wait()


Start = Callable[..., HilProcess]


def start_rig(start: Start, cfg: Path, out: Path, *run_args: str, lockstep: bool):
    """``hil sim`` and ``hil run`` at once (the run waits run.startup_timeout_s for the drives)."""
    ls = ["--lockstep"] if lockstep else []
    sim = start("sim", "sim", "--config", str(cfg), *ls)
    run = start("run", "run", "--config", str(cfg), *ls, "--out", str(out), "--no-telemetry",
                *run_args)  # fmt: skip
    return sim, run


def all_described(procs: tuple[HilProcess, ...] | list[HilProcess]) -> str:
    return "\n".join(p.describe() for p in procs)


def stop_sims(sim: HilProcess) -> list[dict[str, Any]]:
    """SIGTERM ``hil sim``; its final reports, one per drive group: drive states and
    torques, plant, counters."""
    if sim.returncode is None:
        sim.kill(signal.SIGTERM)
    rc = sim.wait()
    assert rc == 0, sim.describe()
    reports = re.findall(r"^hil sim: final (\{.*\})$", sim.stdout(), re.M)
    assert reports, f"no final report from hil sim\n{sim.describe()}"
    return [json.loads(r) for r in reports]


def stop_sim(sim: HilProcess) -> dict[str, Any]:
    """:func:`stop_sims` of a rig with one drive group."""
    (report,) = stop_sims(sim)
    return report


def cycles_line(run: HilProcess) -> str:
    """``cycles N (S s at F Hz, wall W s)`` from ``hil run``'s summary."""
    m = re.search(r"^cycles .*$", run.stdout(), re.M)
    return m.group(0) if m else "(no summary)"


def summary(run: HilProcess) -> dict[str, int]:
    """The host's frame counters from ``hil run``'s summary."""
    m = re.search(
        r"^frames rx (\d+): foreign (\d+), bad (\d+), stale (\d+), duplicate (\d+), "
        r"error (\d+); send errors (\d+)$",
        run.stdout(),
        re.M,
    )
    assert m, f"no frame counters in hil run's summary\n{run.describe()}"
    keys = ("rx", "foreign", "bad", "stale", "duplicate", "error", "send_errors")
    return dict(zip(keys, map(int, m.groups())))


def fault_events(log) -> list[dict[str, Any]]:
    return [e for e in log.messages("/events") if e["code"].startswith("fault_")]


def record_lockstep_run(tmp: Path, cfg_path: Path, recorder: Any, label: str) -> dict[str, Any]:
    """``hil sim --lockstep`` and ``hil run --lockstep`` to the run's end, then ``recorder``
    (a candump) stopped: the loaded config, the run's log, hil run, hil sim's final reports
    (``sims``, one per drive group; ``sim``, the first) and candump's frames."""
    from hil.telemetry.mcap_io import read_log

    procs: list[HilProcess] = []

    def start(name: str, *args: str) -> HilProcess:
        procs.append(HilProcess(name, list(args), tmp))
        return procs[-1]

    out = tmp / "run.mcap"
    try:
        t0 = time.monotonic()
        sim, run = start_rig(start, cfg_path, out, lockstep=True)
        rc = run.wait(timeout=3 * TIMEOUT)
        wall = time.monotonic() - t0
        reports = stop_sims(sim)
        recorder.stop()
    finally:
        for p in procs:
            p.cleanup()
    assert rc == 0, all_described(procs)
    print(f"\n  {label} lockstep, {wall:.1f} s from start to exit: {cycles_line(run)}")
    return {
        "cfg": load_cfg(cfg_path),
        "log": read_log(out),
        "run": run,
        "sim": reports[0],
        "sims": reports,
        "frames": recorder.frames(),
    }


def assert_ran_every_cycle(result: dict[str, Any], duration_s: float) -> int:
    """A :func:`record_lockstep_run` that ran all its cycles, none missed or stale, with a
    complete log and no fault; its number of cycles."""
    run, log = result["run"], result["log"]
    steps = round(duration_s / result["cfg"].run.period_s)
    assert f"cycles {steps} " in run.stdout()
    assert "missed deadlines 0 (0 late wake-ups, 0 overruns), stale cycles 0" in run.stdout()
    assert log.complete and not fault_events(log)
    return steps


# --------------------------------------------------------------------------- the bus, live


@dataclass(frozen=True)
class CandumpFrame:
    timestamp: float
    channel: str
    arbitration_id: int
    is_extended_id: bool
    data: bytes
    is_remote_frame: bool = False
    is_fd: bool = False
    fd_flags: int = 0  # CAN FD: CANFD_BRS 0x1, CANFD_ESI 0x2


def parse_candump_line(line: str) -> CandumpFrame:
    """One line of ``candump -L``: ``(1700000000.123456) vcan0 123#DEADBEEF``, an RTR
    ``123#R``, a CAN FD frame ``00008001##1<data>`` (the digit after ``##``: its flags)."""
    if "DROPCOUNT" in line:
        raise AssertionError(f"candump lost frames: {line}")
    try:
        stamp, channel, frame = line.split()
        can_id, sep, payload = frame.partition("#")
        if not sep or not stamp.startswith("(") or not stamp.endswith(")"):
            raise ValueError("not a candump -L line")
        is_fd = payload.startswith("#")
        fd_flags = 0
        remote = False
        if is_fd:
            fd_flags = int(payload[1], 16)
            payload = payload[2:]
        elif payload.startswith("R"):
            remote, payload = True, ""
        return CandumpFrame(
            timestamp=float(stamp[1:-1]),
            channel=channel,
            arbitration_id=int(can_id, 16),
            is_extended_id=len(can_id) == 8,
            data=bytes.fromhex(payload),
            is_remote_frame=remote,
            is_fd=is_fd,
            fd_flags=fd_flags,
        )
    except (ValueError, IndexError) as exc:
        raise ValueError(f"cannot parse {line!r}: {exc}") from None


def default_sync(arb: int, data: bytes) -> int | None:
    """The default protocol's SYNC counter (id 0x010, 4 bytes), else None."""
    return int.from_bytes(data, "little") if arb == 0x010 and len(data) == 4 else None


class BusWatch:
    """Reads the frames candump has logged so far, incrementally, as ``(timestamp, id,
    data)`` (:func:`parse_candump_line`: classic and CAN FD frames, 11- or 29-bit ids; an
    RTR has no data)."""

    def __init__(self, path: Path, sync: Callable[[int, bytes], int | None] = default_sync):
        self.path = path
        self._pos = 0
        self._sync = sync
        self.last_sync: int | None = None

    def poll(self) -> list[tuple[float, int, bytes]]:
        with self.path.open("rb") as fh:
            fh.seek(self._pos)
            chunk = fh.read()
        end = chunk.rfind(b"\n") + 1
        self._pos += end
        frames = []
        for line in chunk[:end].decode().splitlines():
            if line.strip():
                f = parse_candump_line(line)
                frames.append((f.timestamp, f.arbitration_id, f.data))
                counter = self._sync(f.arbitration_id, f.data)
                if counter is not None:
                    self.last_sync = counter
        return frames

    def wait_sync(self, cycle: int, *procs: HilProcess, timeout: float = TIMEOUT) -> None:
        """Until the host has sent SYNC ``cycle`` (or later); fails if a process ends first."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll()
            if self.last_sync is not None and self.last_sync >= cycle:
                return
            for p in procs:
                if p.returncode is not None:
                    pytest.fail(f"{p.name} ended before SYNC {cycle}\n" + all_described(procs))
            time.sleep(0.1)
        pytest.fail(
            f"no SYNC {cycle} within {timeout:g} s (last {self.last_sync})\n" + all_described(procs)
        )


# --------------------------------------------------------------------------- real time


# Real time in a software-emulated guest is a functional check (a lockstep run checks the
# numbers): 100 Hz, and the arm starts at its target. The plant runs on wall-clock time, so
# while a starved guest stalls the loop the drives hold the last set-point; from the paper's
# start (an 80 N m step) that throws the light link 2 into its soft limit, and the test would
# see that rather than the timing. Short limits turn a stall into a timing fault first.
#: At the real-time tests' 10 ms (an emulated guest's pace) the shipped gains limit-cycle
#: (ε = 3), and behind a period of delay (MIT, moteus, Robstride) K_P does too: hil check
#: refuses them there. A quarter of K_P and ε = 1.5 regulate at 10 ms with either delay
#: (measured in the CAN-free loop: within 1.3 deg after 4 s from the target).
REALTIME_GAINS = {"K_P": 0.25, "epsilon": 1.5}


def realtime_sections(base: Path) -> dict[str, dict[str, Any]]:
    run = tomllib.loads(base.read_text())["run"]
    ctrl = tomllib.loads((base.parent / run["controller"]).read_text())["controller"]
    return {
        "controller": {
            "K_P": [k * REALTIME_GAINS["K_P"] for k in ctrl["K_P"]],
            "epsilon": REALTIME_GAINS["epsilon"],
        },
        "run": {
            "period_s": 0.01,
            "rx_deadline_fraction": 0.9,
            "startup_timeout_s": 90.0,
            "shutdown_timeout_s": 5.0,
        },
        "safety": {"stale_limit": 5},
        "sim": {
            "time_mode": "realtime",
            "watchdog_timeout_s": 0.1,
            "q0_deg": tomllib.loads(base.read_text())["run"]["q_d_deg"],
        },
        "log": {"compression": "none"},  # less CPU for the recorder
        "telemetry": {"start_timeout_s": 120.0},
    }


# The loop must still be running when it is killed, however the emulated guest stalls: a
# watchdog longer than its stalls, and the loop's own checks (other tests' subject) as wide
# open as they may be (stale_limit × period ≤ 0.1 s, speed ≤ 3600 deg/s), so that an arm thrown
# about by a starved loop does not end the run first.
KILL_WATCHDOG_S = 1.0
KILLABLE = {
    "run": {"duration_s": 600.0},  # killed long before
    "safety": {
        "stale_limit": 10,  # 0.1 s at 100 Hz
        "soft_limits_deg": [[-3600.0, 3600.0], [-3600.0, 3600.0]],
        "max_speed_deg_s": 3600.0,
    },
    "sim": {"watchdog_timeout_s": KILL_WATCHDOG_S},
}


def start_holding_torque(
    start: Start,
    cfg_path: Path,
    watch: BusWatch,
    torque_of: Callable[[int, bytes], float | None],
    tmp: Path,
) -> tuple[HilProcess, HilProcess]:
    """A real-time rig whose loop is running with torque on the wire (``torque_of`` decodes a
    set-point frame, None for others): hil sim and hil run, ready for a SIGKILL of the run.

    A starved guest can stall the loop past its 0.1 s blind limit before that: it then
    latches FEEDBACK_LOST and sends zero torque, which is not the case to test; such a start
    is retried, and a guest too slow in 3 starts skips the test with the reason.
    """
    for _attempt in range(3):
        sim, run = start_rig(start, cfg_path, tmp / "run.mcap", "--no-log", lockstep=False)
        recent: list[float] = []
        deadline = time.monotonic() + 3 * TIMEOUT
        # 30 set-points per joint: 0.3 s in at 100 Hz, the drives enabled
        while run.returncode is None and sim.returncode is None and time.monotonic() < deadline:
            for _, arb, data in watch.poll():
                t = torque_of(arb, data)
                if t is not None:
                    recent.append(t)
            if len(recent) >= 60:
                time.sleep(0.2)  # the next 0.2 s of frames decide
                recent += [t for _, a, d in watch.poll() if (t := torque_of(a, d)) is not None]
                break
            time.sleep(0.1)
        if run.returncode is None and any(abs(t) > 0.1 for t in recent[-4:]):
            return sim, run
        if run.returncode is None:
            run.kill(signal.SIGKILL)
        code = run.wait()
        stop_sims(sim)
        if code not in (-signal.SIGKILL, 4):  # refused or failed: not the guest's slowness
            pytest.fail(f"the run did not start (exit {code}): {all_described([run, sim])}")
        faults = [ln for ln in run.stdout().splitlines() if "fault" in ln.lower()]
    pytest.skip(
        "in 3 starts the guest's loop latched a fault before it could be killed; the last: "
        + (" | ".join(faults[-3:]) or "no fault line (killed with no torque held)")
    )


def sigkill_past_the_timeout(
    start: Start,
    cfg_path: Path,
    candump: Any,
    torque_of: Callable[[int, bytes], float | None],
    tmp: Path,
) -> tuple[float, list[dict[str, Any]], list[tuple[float, int, Any]]]:
    """:func:`start_holding_torque`, a SIGKILL of hil run, and once the twins' timeout
    (``KILL_WATCHDOG_S``) is over hil sim and ``candump`` stopped: the kill's wall-clock
    time (candump's timestamps are wall-clock time too), hil sim's final reports and the
    frames in send order (:func:`bus_order`)."""
    sim, run = start_holding_torque(start, cfg_path, BusWatch(candump.path), torque_of, tmp)
    run.kill(signal.SIGKILL)
    t_kill = time.time()
    assert run.wait() == -signal.SIGKILL
    time.sleep(KILL_WATCHDOG_S + 1.0)  # past the timeout, with the guest's slack
    reports = stop_sims(sim)
    candump.stop()
    return t_kill, reports, bus_order(candump.frames())[0]


def assert_toward_zero(sent: float, want: float, step: float, floor: float, what: Any) -> None:
    """``sent``, a torque field's value for the loop's ``want``: toward zero, never beyond
    it (where a code allows: ``floor`` is the smallest magnitude a code carries), by less
    than one code ``step``, with its sign."""
    assert abs(sent) <= max(abs(want), floor) + 1e-9, (what, sent, want)
    assert abs(want) - abs(sent) < step, (what, sent, want)
    assert sent * want >= 0 or abs(want) < floor, (what, sent, want)


def bus_order(frames: list[Any]) -> tuple[list[tuple[float, int, Any]], int]:
    """candump's frames (``CandumpFrame``) as ``(timestamp, id, data)`` (data None: an RTR)
    in the order they were sent, and how many of them the log holds out of that order.

    On vcan a frame is stamped once, as it enters the kernel's receive path (``netif_rx``,
    in the sender's send call), then queued on that CPU and delivered to every socket from
    there. With several CPUs, two frames queued on different CPUs can reach candump's
    socket in the other order, or a frame can be answered by a process on another CPU
    before candump has it: the log's order is its socket's, not the bus's. The timestamps
    keep the send order (a reply is sent after its request was stamped), which a real bus,
    one frame at a time, would show; ties keep the log's order.
    """
    stamped = [
        (f.timestamp, f.arbitration_id, None if f.is_remote_frame else f.data) for f in frames
    ]
    ordered = sorted(stamped, key=lambda f: f[0])
    moved = sum(a is not b for a, b in zip(stamped, ordered))
    return ordered, moved
