"""Ctrl-C that always stops a run: SIGINT raises ``KeyboardInterrupt`` as usual and also marks a request
that the frame consumers check.

Python swallows a ``KeyboardInterrupt`` raised from the signal handler when it lands inside a weakref
callback or a ``__del__`` (it prints "Exception ignored in ..." and carries on), and the run would
go on. So the handler also sets a flag, the consumers call :func:`stop_if_interrupted` at each frame,
and while :func:`interruptible` is active the unraisable hook stays quiet about a swallowed
``KeyboardInterrupt``: the flag stops the run at its next frame, and the user sees one line.

The flag is process state by nature (a signal reaches a process); :func:`interruptible` clears it on
entry and exit, so one run's Ctrl-C never leaks into the next.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from typing import Iterator

__all__ = ["interruptible", "request_interrupt", "clear_interrupt", "interrupt_requested", "stop_if_interrupted"]


class _Request:
    requested = False


def interrupt_requested() -> bool:
    """Whether SIGINT reached this process since :func:`interruptible` (or a worker's start)."""
    return _Request.requested


def request_interrupt(signum: int | None = None, frame: object = None) -> None:
    """Mark the request only: the SIGINT handler of worker processes (the run stops at its next frame)."""
    _Request.requested = True


def clear_interrupt() -> None:
    _Request.requested = False


def stop_if_interrupted() -> None:
    """Raise ``KeyboardInterrupt`` if SIGINT was requested (call it at each frame)."""
    if _Request.requested:
        raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """In the main thread, while the default SIGINT handler is installed: SIGINT raises
    ``KeyboardInterrupt`` and marks the request, so one that was swallowed still stops the run at the
    next :func:`stop_if_interrupted`. Elsewhere (a thread, a custom handler) nothing changes."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return

    def handler(signum: int, frame: object) -> None:
        _Request.requested = True
        raise KeyboardInterrupt

    earlier_hook = sys.unraisablehook

    def quiet_about_interrupts(unraisable: object) -> None:
        if isinstance(getattr(unraisable, "exc_value", None), KeyboardInterrupt):
            return  # swallowed where it landed; the flag stops the run at its next frame
        earlier_hook(unraisable)

    _Request.requested = False
    previous = signal.signal(signal.SIGINT, handler)
    sys.unraisablehook = quiet_about_interrupts
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = earlier_hook
        _Request.requested = False
