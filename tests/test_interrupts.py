"""Interrupts: SIGINT/SIGTERM/SIGHUP raise in the main thread (texfusion_rt.cli.main), and
whatever they interrupt must still clean up, and end: SIMS's work-ahead thread, and the command
line's exit status and its watchdog on the cleanup."""

from __future__ import annotations

import gc
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from texfusion_rt.sims import Prefetcher


class _SignalAtEvent:
    """A profile function that sends SIGINT to this process at the k-th point of the thread that
    sets it where CPython runs a signal's handler: a function's entry ("call"), right after a
    C function returns ("c_return") and right after a Python function's last instruction
    ("return"). The handler (the default: KeyboardInterrupt) runs there, or, where the signals are
    held back, when the hold ends: as a real SIGINT or SIGTERM would. ``where`` names the point."""

    EVENTS = ("call", "c_return", "return")

    def __init__(self, k: int):
        self.k = k
        self.seen = 0
        self.where = ""

    def __call__(self, frame, event, arg):
        if event not in self.EVENTS:
            return
        self.seen += 1
        if self.seen == self.k:
            name = getattr(arg, "__qualname__", repr(arg)) if event == "c_return" else frame.f_code.co_name
            self.where = f"{event} of {name} ({frame.f_code.co_filename}:{frame.f_lineno})"
            signal.raise_signal(signal.SIGINT)


def _slow_double(pos: int) -> int:
    time.sleep(0.001)
    return 2 * pos


def test_prefetch_results_come_in_order_and_work_errors_reach_the_consumer():
    fetch = Prefetcher(_slow_double, 30, ahead=5)
    try:
        assert [fetch.get(p) for p in range(30)] == [2 * p for p in range(30)]
    finally:
        fetch.close()
    assert not [t for t in threading.enumerate() if t.name == "sims-ahead"]

    def fails_at_3(pos: int) -> int:
        if pos == 3:
            raise ValueError("no buffers for camera 3")
        return pos

    fetch = Prefetcher(fails_at_3, 10, ahead=4)
    try:
        assert [fetch.get(p) for p in range(3)] == [0, 1, 2]
        with pytest.raises(ValueError, match="camera 3"):
            fetch.get(3)
    finally:
        fetch.close()
    fetch.close()  # idempotent
    with pytest.raises(RuntimeError, match="after close"):  # not a wait on the stopped worker
        fetch.get(4)


@pytest.fixture
def sigint_raises():
    """SIGINT's handler the default one (KeyboardInterrupt) for the test; main thread only."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers can be set on the main thread only")
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, old)


def test_an_interrupt_anywhere_in_get_leaves_close_finishing(sigint_raises):
    """SIGINT at every point of three gets in turn where a signal's handler runs (the first
    starts the thread): get raises KeyboardInterrupt, close() returns and no worker thread stays
    behind. A pool whose submit and result enter Python-level Condition/Semaphore blocks fails
    this: an interrupt right after one takes its lock leaves the lock held, the worker waits on it
    and close() waits forever; so does a thread started with the signals not held back."""
    # what the process already holds (torch's and diffusers' modules where other tests loaded
    # them) kept out of the collections below: each would otherwise walk all of it, 242 times
    gc.collect()
    gc.freeze()
    try:
        k = _interrupt_every_point_of_three_gets()
    finally:
        gc.unfreeze()
    assert k > 10, k
    print("interrupt points tried:", k)
    time.sleep(0.05)
    assert not [t for t in threading.enumerate() if t.name == "sims-ahead"]


def _interrupt_every_point_of_three_gets() -> int:
    """SIGINT at the k-th point of three gets, k = 1, 2, ... until the gets run past the last
    point; each time close() must return. Returns the number of points tried."""
    k = 0
    while True:
        k += 1
        # the last round's objects freed first: their finalizers (threading's WeakSet callbacks)
        # must not run inside the gets, where a KeyboardInterrupt in them would be swallowed
        fetch = closer = None
        gc.collect()
        fetch = Prefetcher(_slow_double, 40, ahead=3)
        at = _SignalAtEvent(k)
        sys.setprofile(at)
        try:
            got = [fetch.get(p) for p in range(3)]
        except KeyboardInterrupt:
            got = None
        finally:
            sys.setprofile(None)
        closer = threading.Thread(target=fetch.close, daemon=True)
        closer.start()
        closer.join(10)
        assert not closer.is_alive(), f"close() hangs after an interrupt at {at.where}"
        if got is not None:  # the three gets ran past the last event: every point was tried
            assert got == [0, 2, 4]
            return k


# ----------------------------------------------------------------------------- the command line

STOPPED_DRIVER = textwrap.dedent("""
    import os, signal, sys, threading, time
    import texfusion_rt.cli.inspect_cmd as inspect_cmd
    import texfusion_rt.cli.main as cli

    cli.CLEANUP_LIMIT_S = 2
    mode = sys.argv[1]

    def run(args):
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(60)  # the handler raises here
        finally:
            if mode == "turned":  # as threading's own code can: its lock released twice
                raise RuntimeError("release unlocked lock")
            if mode == "stuck":  # a cleanup that never ends
                threading.Event().wait()

    inspect_cmd.run = run
    status = cli.main(["inspect", "any.obj"])
    if mode == "after":  # the run is over: the watchdog must not fire
        time.sleep(cli.CLEANUP_LIMIT_S + 1)
        print("still here")
    sys.exit(status)
""")


def _stopped(mode: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", STOPPED_DRIVER, mode], capture_output=True, text=True, timeout=120)


def test_a_signal_whose_exception_turned_into_another_still_exits_143_in_one_line():
    r = _stopped("turned")
    assert r.returncode == 143, r.stderr
    assert r.stderr.strip() == "texfusion-rt: stopped by SIGTERM", r.stderr


def test_a_cleanup_that_hangs_after_a_signal_dumps_the_stacks_and_exits():
    t0 = time.monotonic()
    r = _stopped("stuck")
    assert r.returncode == 1, r.stderr
    assert "Timeout" in r.stderr and "most recent call first" in r.stderr, r.stderr
    assert time.monotonic() - t0 < 60


def test_the_cleanup_watchdog_ends_with_the_run():
    r = _stopped("after")
    assert r.returncode == 143 and r.stdout.strip() == "still here", r.stderr
