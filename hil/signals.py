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


#: Set by the first stop signal any handler took: a command stopping on it is not cut short
#: by the next (:func:`interrupts`).
_STOPPING = threading.Event()


@contextmanager
def on_stop_signals(handler: Callable[[int], None], then_ignore: bool = False) -> Iterator[None]:
    """``handler(signum)`` on each of :data:`STOP_SIGNALS` inside the block (main thread only:
    elsewhere Python cannot set a handler, and the block runs without); after it the
    previous handlers, or none (ignored) with ``then_ignore``."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def on_signal(signum: int, frame: object) -> None:
        try:
            handler(signum)
        finally:
            _STOPPING.set()

    for s in old:
        signal.signal(s, on_signal)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, signal.SIG_IGN if then_ignore else h)


def _interrupt(signum: int) -> None:
    """The first stop signal raises; a later one, while the command stops on the first
    (a run's shutdown, a bench's, the summary after), is let be."""
    if not _STOPPING.is_set():
        _STOPPING.set()
        raise KeyboardInterrupt(signal.Signals(signum).name)


def interrupts(then_ignore: bool = False) -> contextlib.AbstractContextManager[None]:
    """Every stop signal raises :class:`KeyboardInterrupt` (its signal's name), as Ctrl-C
    does, once: the first of the block's (one a command's own handler took included)."""
    _STOPPING.clear()
    return on_stop_signals(_interrupt, then_ignore)


def join_or_stop(thread: threading.Thread, stop: Callable[[], None]) -> None:
    """Wait for ``thread``; a stop signal meanwhile calls ``stop()`` and waits for the
    thread to end before it is raised on (a measuring thread left running held the
    process after Ctrl-C, and used buses already shut)."""
    try:
        thread.join()
    except KeyboardInterrupt:
        stop()
        thread.join()
        raise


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
