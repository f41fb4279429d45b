"""Turning SIGINT and SIGTERM into a process's stop events without the two ways CPython loses them.

1. CPython runs a Python signal handler in the main thread only, when that thread next executes
   bytecode. The kernel may hand a process-directed signal to any thread that does not block it,
   and every Zenoh process has many native threads. A main thread blocked in ``Event.wait()``
   without a timeout is then never woken to run the handler: the mapper of a SIGKILLed
   ``rollmap up`` (its SIGTERM comes from ``PR_SET_PDEATHSIG``) stayed forever.
2. A handler that calls ``Event.set()`` can run inside ``Event.wait()`` on the same event, at a
   bytecode boundary where the main thread holds the event's lock, and then waits for that lock
   forever. A robot of ``rollmap up``, which waits on its stop event between chunks, ignored SIGINT
   and SIGTERM this way until it was SIGKILLed.

So the Python-level handler does nothing. The C-level handler writes each signal's number into a
wakeup pipe (``signal.set_wakeup_fd``) at once, from whichever thread took the signal, and a watcher
thread reads the pipe and calls the process's handler, which sets events as any other thread would.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def on_signals(handle: Callable[[int], None], signals: Iterable[int] = STOP_SIGNALS) -> None:
    """Call ``handle(signal number)`` from a watcher thread for each of ``signals`` that arrives.
    Called once per process, from its main thread (the only one that may install handlers)."""
    wanted = set(signals)
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)  # set_wakeup_fd needs it: a full pipe drops a byte, never blocks a handler
    for sig in wanted:
        signal.signal(sig, _taken_by_the_watcher)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)

    def watch() -> None:
        while True:
            for signum in os.read(read_fd, 64):
                if signum in wanted:
                    handle(signum)

    threading.Thread(target=watch, name="signal-watcher", daemon=True).start()


def _taken_by_the_watcher(signum: int, frame: object) -> None:
    """The Python-level handler, which has nothing to do: one must be installed for the C-level
    handler to write to the wakeup pipe (and for the signal not to end the process)."""


def stop_on_signals(signals: Iterable[int] = STOP_SIGNALS) -> threading.Event:
    """An event that ``signals`` (SIGINT and SIGTERM) set, through `on_signals`."""
    stop = threading.Event()
    on_signals(lambda _: stop.set(), signals)
    return stop
