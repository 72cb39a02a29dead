"""blepos.runtime.signals: SIGTERM and SIGINT reach the callback, however often they come, and never hang it.

The failure this guards against is CPython's: a Python-level handler runs in the main
thread between two bytecodes, maybe while that thread holds the lock inside a
``threading.Event`` it is waiting on or clearing; a handler calling that event's ``set()``
then waits for ever. The child below loops as the services' workers do (``clear()`` and a
short ``wait()`` on an event the stop callback sets); with a handler calling ``Event.set()``
itself, some of 200 such processes never stopped.
"""

from __future__ import annotations

import os
import random
import select
import signal
import subprocess
import sys
import textwrap

CHILD = textwrap.dedent(
    """
    import sys, threading
    from blepos.runtime.signals import on_signals

    n_wanted = int(sys.argv[1])
    got = threading.Event()
    wake = threading.Event()

    def stop():  # what ServiceRuntime.stop does: two events set
        got.set()
        wake.set()

    on_signals(stop)
    print("ready", flush=True)
    n = 0
    while n < n_wanted:
        wake.clear()
        wake.wait(0.0002)
        if got.is_set():
            got.clear()
            n += 1
            print(n, flush=True)
    """
)


def _line(proc: subprocess.Popen, timeout_s: float) -> str | None:
    """The child's next line, or None if it wrote none within ``timeout_s``."""
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    return proc.stdout.readline().strip() if ready else None


def test_every_signal_reaches_the_callback_and_none_hangs_the_loop():
    """300 SIGTERM/SIGINT, at random moments of the loop: each one is acknowledged within 10 s."""
    n = 300
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(n)], stdout=subprocess.PIPE, text=True, bufsize=1)
    try:
        assert _line(proc, 30.0) == "ready"
        rng = random.Random(7)
        for i in range(1, n + 1):
            # the next signal goes only when the child has answered this one: one in flight at a time
            os.kill(proc.pid, signal.SIGTERM if i % 2 else signal.SIGINT)
            got = _line(proc, 10.0)
            assert got == str(i), f"signal {i}: the child answered {got!r} (None: it hung)"
            select.select([], [], [], rng.uniform(0.0, 0.002))
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_later_call_replaces_the_callback_of_its_signals_only():
    """on_signals(b, [SIGUSR1]) after on_signals(a, [SIGUSR1, SIGUSR2]): USR1 calls b, USR2 still a."""
    code = textwrap.dedent(
        """
        import signal, threading, os
        from blepos.runtime.signals import on_signals
        calls, a_done, b_done = [], threading.Event(), threading.Event()
        on_signals(lambda: (calls.append("a"), a_done.set()), [signal.SIGUSR1, signal.SIGUSR2])
        on_signals(lambda: (calls.append("b"), b_done.set()), [signal.SIGUSR1])
        os.kill(os.getpid(), signal.SIGUSR2)
        assert a_done.wait(10), calls
        os.kill(os.getpid(), signal.SIGUSR1)
        assert b_done.wait(10), calls
        print(",".join(calls))
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "a,b"


def test_a_forked_child_stops_on_sigterm_as_by_default():
    """The watcher thread is not forked: a child forked after on_signals dies of SIGTERM (not ignored)."""
    code = textwrap.dedent(
        """
        import os, signal, time
        from blepos.runtime.signals import on_signals
        on_signals(lambda: None)
        pid = os.fork()
        if pid == 0:
            time.sleep(30)
            os._exit(0)
        time.sleep(0.2)
        os.kill(pid, signal.SIGTERM)
        _, status = os.waitpid(pid, 0)
        print(os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
