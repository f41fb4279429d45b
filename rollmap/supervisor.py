"""Starting, watching and stopping the fleet's processes (router, mapper, API, robots).

Used by ``rollmap up`` and by the tests' fixtures, so both run the parts exactly as a user
would: each as its own ``python -m rollmap.cli ...`` process (never a fork of a process that
has a Zenoh session open, which hangs), readiness checked from outside (a TCP port accepting,
an HTTP endpoint answering 200), and stopped with SIGINT first, so each part closes its Zenoh
session and its database cleanly, escalating to SIGTERM and SIGKILL only after a timeout.

Each child runs in its own session (a terminal's Ctrl-C or hang-up reaches only the supervisor,
which then stops the parts in order), so the kernel would not end them with the supervisor: on
Linux each ``rollmap`` child asks for SIGTERM when the supervisor dies (``PR_SET_PDEATHSIG``,
`rollmap.supervised`), so a SIGKILLed ``rollmap up`` does not leave an orphaned fleet holding its
ports and files.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from rollmap.supervised import SUPERVISOR_PID_ENV

log = logging.getLogger(__name__)


_handed_out_ports: set[int] = set()
"""Every port `free_tcp_port` returned in this process."""


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now, and that this process was not given
    before: two calls in a row can get the same ephemeral port (6 in 200,000 pairs here), and a test
    or a fleet that takes two ports before its children bind them would start two on one."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        if port not in _handed_out_ports:
            _handed_out_ports.add(port)
            return port


def tcp_port_in_use(port: int) -> bool:
    """Whether something already listens on 127.0.0.1:port: a child started on it would fail, while
    waiting for the port to open would find the other listener and take it for the child."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
        return False


def rollmap_command(*args: str) -> list[str]:
    """The argv that runs one ``rollmap`` subcommand with this interpreter."""
    return [sys.executable, "-m", "rollmap.cli", *args]


def wait_until(fn, timeout_s: float = 20.0, every_s: float = 0.2):
    """Call ``fn`` until it returns something truthy or ``timeout_s`` passes; its last result."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = fn()
        if result or time.monotonic() > deadline:
            return result
        time.sleep(every_s)


class ChildFailed(RuntimeError):
    """A child process exited or never became ready; the message carries its log tail."""


@dataclass
class Child:
    """One supervised process whose combined stdout/stderr goes to a log file."""

    name: str
    argv: list[str]
    log_path: Path
    env: dict[str, str] | None = None
    proc: subprocess.Popen | None = None
    _log: IO[bytes] | None = field(default=None, repr=False)
    _interrupted: bool = field(default=False, repr=False)
    killed: bool = False
    """Whether stopping it took SIGKILL (so it closed neither its session nor its files)."""
    started_at_s: float = 0.0
    """``time.monotonic()`` when it was last started."""

    def start(self) -> "Child":
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        env[SUPERVISOR_PID_ENV] = str(os.getpid())  # no orphans should the supervisor die
        if self.env:
            env.update(self.env)
        self.proc = subprocess.Popen(
            self.argv, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True,  # a terminal's Ctrl-C reaches only the supervisor
        )
        self.started_at_s = time.monotonic()
        return self

    def restart(self) -> "Child":
        """Start it again, with the same argv, once it has exited; its log goes on in the same file."""
        if self.running:
            raise RuntimeError(f"{self.name} still runs (pid {self.proc.pid}): stop it before starting it again")
        self._reap()
        self._interrupted = False
        return self.start()

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, n_chars: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:]
        except OSError:
            return ""

    def _check_running(self) -> None:
        if not self.running:
            code = None if self.proc is None else self.proc.returncode
            raise ChildFailed(f"{self.name} exited with code {code}:\n{self.log_tail()}")

    def wait_tcp(self, port: int, timeout_s: float = 20.0, abort: threading.Event | None = None) -> bool:
        """Until something accepts connections on 127.0.0.1:port (True) or ``abort`` is set (False)."""
        def accepting() -> bool:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return True
            except OSError:
                return False

        return self._wait(accepting, 0.1, timeout_s, abort, lambda: f"port {port} not open after {timeout_s:g} s")

    def wait_http_ok(self, url: str, timeout_s: float = 30.0, abort: threading.Event | None = None) -> bool:
        """Until GET url answers 200 (True) or ``abort`` is set (False)."""
        last = ""

        def answers_ok() -> bool:
            nonlocal last
            try:
                with urllib.request.urlopen(url, timeout=2.0) as resp:
                    return resp.status == 200
            except (urllib.error.URLError, OSError) as exc:
                last = str(exc)
                return False

        return self._wait(answers_ok, 0.2, timeout_s, abort, lambda: f"{url} not ready after {timeout_s:g} s ({last})")

    def wait_log(self, text: str, timeout_s: float = 20.0, abort: threading.Event | None = None) -> bool:
        """Until ``text`` appears in the child's log (True) or ``abort`` is set (False)."""
        return self._wait(lambda: text in self.log_tail(1_000_000), 0.1, timeout_s, abort,
                          lambda: f"'{text}' not logged after {timeout_s:g} s")

    def _wait(self, ready: Callable[[], bool], every_s: float, timeout_s: float, abort: threading.Event | None,
              failure: Callable[[], str]) -> bool:
        """Poll ``ready`` every ``every_s``: True once it holds (checked before whether the child still
        runs, so a child that logged its line and exited counts), False as soon as ``abort`` is set (a
        stop asked for while the fleet still starts need not wait for every part to be ready; checked
        before whether the child runs, as the same stop may have ended it), and `ChildFailed` with
        ``failure()`` and the log tail once the child exits or ``timeout_s`` passes."""
        abort = abort or threading.Event()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if ready():
                return True
            if abort.is_set():
                return False
            self._check_running()
            if abort.wait(every_s):
                return False
        raise ChildFailed(f"{self.name}: {failure()}:\n{self.log_tail()}")

    def interrupt(self) -> None:
        """Send SIGINT (the clean stop) without waiting; `stop` then only waits and escalates."""
        if self.running and not self._interrupted:
            self.proc.send_signal(signal.SIGINT)
            self._interrupted = True

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGINT, then SIGTERM, then SIGKILL, each given ``timeout_s``; returns the exit code."""
        return stop_together([self], timeout_s)[self.name]

    def _reap(self) -> int | None:
        """The exit code of a child that exits now (or never started); closes its log."""
        code = None if self.proc is None else self.proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None
        return code


def _wait_all(children: list[Child], timeout_s: float) -> list[Child]:
    """Wait for every child until one deadline ``timeout_s`` from now; those still running."""
    deadline = time.monotonic() + timeout_s
    for child in children:
        try:
            child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    return [child for child in children if child.running]


def stop_together(children: list[Child], timeout_s: float = 10.0) -> dict[str, int | None]:
    """Stop all of ``children`` with shared deadlines; their exit codes by name.

    SIGINT to all at once, one wait of ``timeout_s`` for all, SIGTERM to the survivors, another wait,
    SIGKILL to whoever is still left (logged, and marked `Child.killed`). Waiting child by child
    instead gave each its own timeout one after the other: robots stuck waiting for a frozen mapper's
    acknowledgements took k x 10 s for the k-th robot.
    """
    for child in children:
        child.interrupt()
    left = _wait_all([child for child in children if child.running], timeout_s)
    for child in left:
        child.proc.send_signal(signal.SIGTERM)
    for child in _wait_all(left, timeout_s):
        log.warning("%s did not stop within %g s of SIGINT and %g s of SIGTERM: killed (SIGKILL)",
                    child.name, timeout_s, timeout_s)
        child.killed = True
        child.proc.send_signal(signal.SIGKILL)
    return {child.name: child._reap() for child in children}
