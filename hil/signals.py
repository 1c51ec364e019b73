"""The signals that end a command as Ctrl-C does: cleanly, torque zeroed, drives disabled.

SIGTERM (a service manager, ``kill``) and SIGHUP (the terminal or the SSH session went
away) are taken as Ctrl-C, where the OS has them: by default either would end the
process at once, its drives left to their watchdogs and its log unfinished.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


@contextmanager
def on_stop_signals(handler: Callable[[int], None]) -> Iterator[None]:
    """``handler(signum)`` on each of :data:`STOP_SIGNALS` inside the block (main thread only:
    elsewhere Python cannot set a handler, and the block runs without)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def on_signal(signum: int, frame: object) -> None:
        handler(signum)

    for s in old:
        signal.signal(s, on_signal)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _interrupt(signum: int) -> None:
    raise KeyboardInterrupt


def interrupts() -> contextlib.AbstractContextManager[None]:
    """Every stop signal raises :class:`KeyboardInterrupt`, as Ctrl-C does."""
    return on_stop_signals(_interrupt)


def start_helpers_deaf_to_hangup() -> None:
    """Python's multiprocessing resource tracker (the shared-memory rings' janitor), started
    now with SIGHUP ignored, which it keeps (SIG_IGN survives exec), as it ignores SIGINT
    and SIGTERM of its own. Started on demand, a hang-up to the process group killed it,
    and the run's end printed a traceback for every ring it no longer knew."""
    from multiprocessing import resource_tracker

    hup = getattr(signal, "SIGHUP", None)
    if hup is None or threading.current_thread() is not threading.main_thread():
        resource_tracker.ensure_running()
        return
    old = signal.signal(hup, signal.SIG_IGN)
    try:
        resource_tracker.ensure_running()
    finally:
        signal.signal(hup, old)
