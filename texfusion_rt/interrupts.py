"""Blocks that a signal's handler must not interrupt.

The command line turns SIGINT/SIGTERM/SIGHUP into exceptions raised in the main thread
(:mod:`texfusion_rt.cli.main`), so cleanup runs as for Ctrl-C. Such an exception can land between
any two steps of Python code, which some blocks cannot survive: two renames of one output
transaction (half the outputs new, half old), or ``threading.Thread.start`` (its wait for the new
thread enters a ``threading.Condition`` in Python code; an exception right after the lock is
taken leaves it taken, and the new thread hangs on it). :func:`signals_held` runs such a block
with the signals held back and delivers them when it ends.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import Iterator

# the signals that stop a run: the command line turns them into exceptions, batch workers ignore them
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back for the block: a signal that arrives meanwhile is sent
    again when the block ends, so its handler (or default action) runs after it.

    Python runs signal handlers in the main thread only, so only there can one interrupt the
    block; there a recorder stands in for the handlers (a thread's signal mask would not do:
    the kernel may deliver to any thread that does not block the signal)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    arrived: list[int] = []
    old = {}
    for sig in STOP_SIGNALS:
        if signal.getsignal(sig) is not None:  # None: a handler not set from Python; leave it
            old[sig] = signal.signal(sig, lambda signum, frame: arrived.append(signum))
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in dict.fromkeys(arrived):
            os.kill(os.getpid(), sig)
