"""Stopping a service on SIGINT or SIGTERM so that no signal is lost.

CPython runs a Python signal handler in the main thread only. The C handler that notes the signal
wakes a main thread blocked in ``threading.Event.wait()`` only when the kernel delivered the signal
to that thread, and the kernel may give a process-directed signal to any thread that does not block
it. Every Zenoh process has many native threads, and one of them sometimes takes the signal; the
SIGTERM of ``PR_SET_PDEATHSIG``, sent when ``rollmap up`` dies, is one such signal. A main thread in
a wait without a timeout then sleeps forever, and the handler that would set its event never runs.
This happened to a mapper after ``rollmap up`` was SIGKILLed. Waiting in short slices lets the main
thread run the handler within one slice.
"""

from __future__ import annotations

import signal
import threading

SIGNAL_POLL_S = 0.2
"""Longest a service's main thread sleeps before it runs a signal handler that another thread's signal left pending."""


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set; call from the main thread, which installs the handlers."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def wait_for_stop(stop: threading.Event) -> None:
    """Block the main thread until ``stop`` is set, waking every `SIGNAL_POLL_S` to run pending signal handlers."""
    while not stop.wait(SIGNAL_POLL_S):
        pass
