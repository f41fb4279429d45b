"""Starting a fleet's processes again when they exit on their own, as Compose's restart policies do.

``docker compose up`` restarts the router, the mapper and the API whatever their exit
(``unless-stopped``) and a robot only on failure (``on-failure``). ``rollmap up`` follows the same
policies with `Restarter` (and keeps down a robot that exited on its configuration, which another
start would repeat), so a part that crashes (or that the OOM killer or an operator's ``kill -9``
ends) comes back by itself and its peers reconnect to it, rather than the whole local fleet
stopping. Unlike Compose, `Backoff` gives up on a part that keeps exiting soon after it starts (a
map turned unreadable, a port taken meanwhile), so that its supervisor can end the run with that
part's log instead of starting it for ever.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from rollmap.supervisor import Child


@dataclass
class Backoff:
    """The wait before a process that exited starts again, from how long it had run.

    The k-th exit in a row that came less than ``stable_s`` after its start waits
    ``first_delay_s * 2**k`` (at most ``max_delay_s``); the ``max_quick_exits``-th gives up (None).
    A process that ran ``stable_s`` or longer starts the count over and waits ``first_delay_s``.
    With the defaults: 0.5 s after a run of 10 s or more; 1, 2, 4 and 8 s after the first to fourth
    exit in a row within 10 s of a start; none after the fifth. Compose waits 100 ms doubling to
    1 min and resets after 10 s of running, but never gives up.
    """

    first_delay_s: float = 0.5
    max_delay_s: float = 8.0
    stable_s: float = 10.0
    max_quick_exits: int = 5
    quick_exits: int = field(default=0, init=False)
    """Exits in a row, so far, that came less than ``stable_s`` after their start."""

    @property
    def gave_up(self) -> bool:
        return self.quick_exits >= self.max_quick_exits

    def after_exit(self, uptime_s: float) -> float | None:
        """Seconds to wait before starting the process again, or None to give up on it."""
        self.quick_exits = self.quick_exits + 1 if uptime_s < self.stable_s else 0
        if self.gave_up:
            return None
        return min(self.first_delay_s * 2.0**self.quick_exits, self.max_delay_s)


@dataclass(frozen=True)
class Exit:
    """One child seen exited by `Restarter.check`."""

    name: str
    code: int
    uptime_s: float
    restart_in_s: float | None
    """Seconds until it starts again; None when it will not (its policy keeps it down for this exit
    code, or `gave_up`)."""
    gave_up: bool = False
    """Whether this was its `Backoff.max_quick_exits`-th exit in a row soon after a start."""
    quick_exits: int = 0
    """Its exits in a row that came less than ``stable_s`` after a start, this one included when
    its policy would start it again (an exit the policy keeps down is not counted)."""
    stable_s: float = 0.0
    """Its `Backoff.stable_s`: how long a run must last for its exit not to count as quick."""


@dataclass
class Restarter:
    """Watches children, schedules those that exited to start again, and starts them when due.

    ``wants_restart(name, exit_code)`` is the policy: whether that child is to run again after that
    exit. A child whose policy keeps it down, or that it gave up on, is reported once and left alone.
    Its caller checks only once every child has started and been seen ready: an exit during the
    start-up is the caller's to handle (``rollmap up`` stops with exit 1).
    """

    wants_restart: Callable[[str, int], bool]
    make_backoff: Callable[[], Backoff] = Backoff
    restarts: dict[str, int] = field(default_factory=dict, init=False)
    """Starts again so far, by child name."""
    _backoff: dict[str, Backoff] = field(default_factory=dict, init=False, repr=False)
    _due_s: dict[str, float] = field(default_factory=dict, init=False, repr=False)
    """``time.monotonic()`` at which each child waiting to start again is due."""
    _done: set[str] = field(default_factory=set, init=False, repr=False)
    """Children reported exited for good."""

    @property
    def waiting(self) -> list[str]:
        """The children that exited and wait to start again."""
        return sorted(self._due_s)

    def check(self, children: dict[str, Child], now_s: float, stop: threading.Event | None = None) -> list[Exit]:
        """Start the children whose wait ended by ``now_s`` (``time.monotonic()``) unless ``stop`` is
        set (a child started as the fleet stops would get its SIGINT while it still imports), then
        return every child newly seen exited, each with what happens to it."""
        for name in [n for n, due_s in self._due_s.items() if due_s <= now_s]:
            if stop is not None and stop.is_set():
                break
            del self._due_s[name]
            children[name].restart()
            self.restarts[name] = self.restarts.get(name, 0) + 1
        exits = []
        for name, child in children.items():
            if child.running or name in self._due_s or name in self._done:
                continue
            code, uptime_s = child.proc.returncode, now_s - child.started_at_s
            backoff = self._backoff.setdefault(name, self.make_backoff())
            delay_s = backoff.after_exit(uptime_s) if self.wants_restart(name, code) else None
            if delay_s is None:
                self._done.add(name)
            else:
                self._due_s[name] = now_s + delay_s
            exits.append(Exit(name, code, uptime_s, delay_s, delay_s is None and backoff.gave_up,
                              backoff.quick_exits, backoff.stable_s))
        return exits
