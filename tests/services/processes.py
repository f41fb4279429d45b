"""The processes of this machine found by their command line in /proc: the fleet tests find the
children a ``rollmap up`` started (to signal one) and check that none is left behind."""

from __future__ import annotations

import os


def processes_with(text: str, *more: str) -> dict[int, str]:
    """Command lines by pid of the processes (other than this one) whose command line contains ``text``
    and every one of ``more`` (the fleet's router port keeps another fleet's robots of the same id out)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                cmdline = f.read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline and all(m in cmdline for m in more):
            found[int(entry)] = cmdline
    return found


def pids_with(text: str, *more: str) -> list[int]:
    """Pids of `processes_with`."""
    return list(processes_with(text, *more))
