"""Stopping on SIGTERM and SIGINT without a deadlock.

CPython runs a signal handler in the main thread between two bytecodes, and that
thread may then be holding a lock: the one inside a ``threading.Event`` while it
is in ``wait()`` or ``clear()``, for instance. A handler that calls ``set()`` on
that event waits for the lock its own thread holds, for ever. The services'
loops wait on such events all the time, so a SIGTERM could, rarely, leave a
service hung at shutdown (tests/test_signals.py stops such loops).

:func:`on_signals` installs a handler that takes no lock: it writes the signal's
number to a pipe. A watcher thread reads the pipe and calls the callback, where
waiting for a lock is harmless.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable

__all__ = ["on_signals", "STOP_SIGNALS"]

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)

_callbacks: dict[int, Callable[[], object]] = {}
_write_fd: int | None = None
_setup = threading.Lock()


def on_signals(callback: Callable[[], object], signals: Iterable[int] = STOP_SIGNALS) -> None:
    """Call ``callback()`` in a watcher thread each time one of ``signals`` arrives.

    Call it from the main thread (as :func:`signal.signal`). A later call for the
    same signal replaces its callback. The callback runs outside any signal
    handler, so it may set events, take locks and log.
    """
    global _write_fd
    with _setup:
        if _write_fd is None:
            r, w = os.pipe()
            os.set_blocking(w, False)
            threading.Thread(target=_watch, args=(r,), name="blepos-signals", daemon=True).start()
            _write_fd = w
        for s in signals:
            _callbacks[int(s)] = callback
            signal.signal(s, _handler)


def _after_fork_in_child() -> None:
    # the watcher thread does not survive a fork: a forked child stops on these signals as by default
    global _write_fd
    for signum in list(_callbacks):
        signal.signal(signum, signal.SIG_DFL)
    _callbacks.clear()
    _write_fd = None


os.register_at_fork(after_in_child=_after_fork_in_child)


def _handler(signum: int, _frame) -> None:
    # takes no lock: the watcher thread does the rest
    try:
        os.write(_write_fd, bytes((signum,)))
    except OSError:  # the pipe is full: signals are waiting in it already
        pass


def _watch(read_fd: int) -> None:
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        for signum in data:
            cb = _callbacks.get(signum)
            if cb is not None:
                cb()
