"""The child side of `rollmap.supervisor`: a ``rollmap`` process that a supervisor started ends with it.

Its own module because every ``rollmap`` command calls `die_with_supervisor` first: importing the
supervisor itself (subprocess, sockets, urllib) took every command 50-100 ms longer to start
(`python -c "import rollmap.cli"` 0.03-0.04 s, with the supervisor 0.08-0.13 s).
"""

from __future__ import annotations

import os
import signal
import sys

PR_SET_PDEATHSIG = 1
"""``prctl`` option (linux/prctl.h): the signal a process gets when the thread that started it exits."""
SUPERVISOR_PID_ENV = "ROLLMAP_SUPERVISOR_PID"
"""Set by `rollmap.supervisor.Child.start` to the supervisor's pid, read by `die_with_supervisor`."""


def die_with_supervisor() -> None:
    """Called first by every ``rollmap`` process: one a supervisor started (`SUPERVISOR_PID_ENV` set
    by `Child.start`) asks the kernel for SIGTERM when the supervisor dies, and ends at once when it
    is already gone. Done in the child itself rather than in a ``preexec_fn``, which may deadlock a
    fork from a process with threads (every Zenoh process has some). The variable is removed, so the
    child's own children (``rollmap paper``'s workers) are not tied to the supervisor. The kernel
    sends the signal when the *thread* that started the child ends, so children are to be started
    from a thread that lives as long as they should (``rollmap up`` and the tests: the main one)."""
    supervisor = os.environ.pop(SUPERVISOR_PID_ENV, None)
    if supervisor is None or not sys.platform.startswith("linux"):
        return
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(supervisor):
        os.kill(os.getpid(), signal.SIGTERM)
