"""Shared setup for the vcan test stage (tests that need a SocketCAN vcan0).

Every test collected under this folder gets the ``vcan`` marker. Where no
SocketCAN ``vcan0`` is usable they are skipped; ``tests/vcan/run_in_vm.sh``
provides one (on the host if it has SocketCAN, else inside a QEMU VM).

Fixtures:
    vcan_channel  -> "vcan0"
    candump       -> a started ``Candump`` recorder (``candump -L vcan0`` into a
                     file in tmp_path); ``candump.stop()`` returns the log path,
                     ``candump.frames()`` parses it.
    module_candump -> the same, shared by the tests of one module.
    cansend       -> ``cansend("123#DEADBEEF")`` runs ``cansend vcan0 123#DEADBEEF``.
    hil           -> ``hil(name, *args)`` starts ``python -m hil.cli *args`` (rig.py); all
                     are killed at teardown.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest
from rig import CandumpFrame, parse_candump_line

VCAN_CHANNEL = "vcan0"
HERE = Path(__file__).resolve().parent

# Frames with this 29-bit id are sync markers the candump recorder sends to
# itself (to know candump is listening and has written everything); frames()
# leaves them out.
SYNC_ID = 0x1FFFFFFF
_CAN_EFF_FLAG = 0x80000000
_CAN_FRAME = struct.Struct("=IB3x8s")

# Generous: the VM stage runs under software emulation on a loaded machine.
TIMEOUT = float(os.environ.get("VCAN_TEST_TIMEOUT", "120"))


def vcan_unavailable_reason(channel: str = VCAN_CHANNEL) -> str | None:
    """None if a CAN_RAW socket can bind to ``channel``, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "socket.AF_CAN does not exist on this platform"
    try:
        sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel has no CAN_RAW sockets ({exc})"
    try:
        sock.bind((channel,))
    except OSError as exc:
        return f"cannot bind a CAN_RAW socket to {channel} ({exc})"
    finally:
        sock.close()
    return None


def pytest_configure(config: pytest.Config) -> None:
    # pyproject declares it too; registering here keeps --strict-markers happy
    # when only this folder is run.
    config.addinivalue_line("markers", "vcan: needs a SocketCAN vcan0 (tests/vcan/run_in_vm.sh)")


@pytest.hookimpl(tryfirst=True)  # before `-m vcan` deselects unmarked items
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    ours = [item for item in items if HERE in Path(str(item.path)).resolve().parents]
    if not ours:
        return
    reason = vcan_unavailable_reason()
    skip = None
    if reason is not None:
        why = f"vcan0 not available ({reason}): run tests/vcan/run_in_vm.sh"
        skip = pytest.mark.skip(reason=why)
    for item in ours:
        item.add_marker(pytest.mark.vcan)
        if skip is not None:
            item.add_marker(skip)


def _require_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} not found: install can-utils (tests/vcan/run_in_vm.sh does)")
    return path


def parse_candump_log(path: Path | str) -> list[CandumpFrame]:
    """Parse a ``candump -L`` log (:func:`rig.parse_candump_line`, a line each)."""
    frames = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        if line.strip():
            try:
                frames.append(parse_candump_line(line))
            except (ValueError, AssertionError) as exc:
                raise type(exc)(f"{path}:{lineno}: {exc}") from None
    return frames


class Candump:
    """``candump -L <channel>`` running in the background, logging to a file.

    start() returns once candump provably receives (a sync frame it was sent
    shows up in the log); stop() first waits until a final sync frame is
    logged, so every frame sent before stop() is in the file.
    """

    def __init__(self, channel: str, path: Path):
        self.channel = channel
        self.path = Path(path)
        self._proc: subprocess.Popen | None = None
        self._file = None
        self._err = None
        self._sync_no = 0

    def _send_sync(self) -> bytes:
        self._sync_no += 1
        data = b"SYNC" + struct.pack(">I", self._sync_no)
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((self.channel,))
            sock.send(_CAN_FRAME.pack(SYNC_ID | _CAN_EFF_FLAG, len(data), data))
        return data

    def _wait_logged(self, what: str) -> None:
        """Send sync frames until one of them appears in the log."""
        deadline = time.monotonic() + TIMEOUT
        sent: set[str] = set()
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                err = self.path.with_suffix(".stderr").read_text(errors="replace").strip()
                status = self._proc.returncode
                raise RuntimeError(f"candump exited early with status {status}: {err}")
            sent.add(self._send_sync().hex().upper())
            time.sleep(0.05)
            text = self.path.read_text()
            if any(f"{SYNC_ID:08X}#{d}" in text for d in sent):
                return
        raise TimeoutError(f"candump did not log a sync frame within {TIMEOUT}s ({what})")

    def start(self) -> Candump:
        candump = _require_tool("candump")
        # -r: a large socket buffer (SO_RCVBUFFORCE as root), so a slow, emulated guest does
        # not lose frames; -d: a loss that still happens is written into the log, where
        # frames() refuses it instead of a comparison failing on a missing frame.
        cmd = [candump, "-L", "-d", "-r", str(1 << 23), self.channel]
        stdbuf = shutil.which("stdbuf")
        if stdbuf:  # candump's stdout is a file: make it line-buffered
            cmd = [stdbuf, "-oL", *cmd]
        # Closed by stop().
        self._file = open(self.path, "wb")  # noqa: SIM115
        self._err = open(self.path.with_suffix(".stderr"), "wb")  # noqa: SIM115
        self._proc = subprocess.Popen(cmd, stdout=self._file, stderr=self._err)
        try:
            self._wait_logged("start")
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> Path:
        """Stop candump (idempotent) and return the log path."""
        proc = self._proc
        if proc is None:
            return self.path
        try:
            if proc.poll() is None:
                self._wait_logged("stop")
        finally:
            self._proc = None
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)  # candump exits cleanly and flushes
                try:
                    proc.wait(timeout=TIMEOUT)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=TIMEOUT)
            self._file.close()
            self._err.close()
        return self.path

    def frames(self, include_sync: bool = False) -> list[CandumpFrame]:
        frames = parse_candump_log(self.path)
        if include_sync:
            return frames
        return [f for f in frames if not (f.is_extended_id and f.arbitration_id == SYNC_ID)]


@pytest.fixture
def vcan_channel() -> str:
    return VCAN_CHANNEL


@pytest.fixture
def candump(vcan_channel: str, tmp_path: Path):
    """A running ``candump -L vcan0`` recorder; call ``.stop()`` to get the log path."""
    recorder = Candump(vcan_channel, tmp_path / "candump.log").start()
    try:
        yield recorder
    finally:
        recorder.stop()


@pytest.fixture(scope="module")
def module_candump(tmp_path_factory: pytest.TempPathFactory):
    """Like ``candump`` but shared by a module's tests (one recorded run, several checks)."""
    path = tmp_path_factory.mktemp("candump") / "candump.log"
    recorder = Candump(VCAN_CHANNEL, path).start()
    try:
        yield recorder
    finally:
        recorder.stop()


@pytest.fixture
def cansend(vcan_channel: str):
    """``cansend("123#DEADBEEF")`` injects a frame with can-utils' cansend."""
    tool = _require_tool("cansend")

    def send(frame: str, channel: str = vcan_channel) -> None:
        subprocess.run([tool, channel, frame], check=True, timeout=TIMEOUT)

    return send


@pytest.fixture
def hil(tmp_path: Path):
    """``hil(name, *args)`` starts ``python -m hil.cli *args``; all are killed at teardown."""
    from rig import HilProcess

    procs: list[HilProcess] = []

    def start(name: str, *args: str) -> HilProcess:
        proc = HilProcess(name, list(args), tmp_path)
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        proc.cleanup()
