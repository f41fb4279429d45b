"""Starting a fleet's processes again when they exit on their own, as Compose's restart policies do.

``docker compose up`` restarts the router, the mapper and the API whatever their exit
(``unless-stopped``) and a robot only on failure (``on-failure``); ``rollmap up`` keeps the same
policies with `Restarter`, so a part that crashes (or that the OOM killer or an operator's
``kill -9`` ends) comes back by itself and its peers reconnect to it, rather than the whole local
fleet stopping. Unlike Compose it gives up on a part that keeps failing as soon as it starts (a
map turned unreadable, a port taken meanwhile): `Backoff` ends the run with that part's log
instead of looping for ever.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from rollmap.supervisor import Child


@dataclass
class Backoff:
    """The wait before a process that exited starts again, from how long it had run.

    The k-th exit in a row that came less than ``stable_s`` after its start waits
    ``first_delay_s * 2**k`` (at most ``max_delay_s``); the ``max_quick_exits``-th gives up (None).
    A process that ran ``stable_s`` or longer starts the count over and waits ``first_delay_s``.
    Compose waits 100 ms doubling to 1 min and resets after 10 s of running, but never gives up.
    """

    first_delay_s: float = 0.5
    max_delay_s: float = 8.0
    stable_s: float = 10.0
    max_quick_exits: int = 5
    quick_exits: int = 0
    """Exits in a row, so far, that came less than ``stable_s`` after their start."""

    def after_exit(self, uptime_s: float) -> float | None:
        """Seconds to wait before starting the process again, or None to give up on it."""
        self.quick_exits = self.quick_exits + 1 if uptime_s < self.stable_s else 0
        if self.quick_exits >= self.max_quick_exits:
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
    """Whether it exited `Backoff.max_quick_exits` times in a row, each soon after its start."""
    quick_exits: int = 0
    """Its exits in a row, this one included, that came less than `Backoff.stable_s` after a start."""


@dataclass
class Restarter:
    """Watches children, schedules those that exited to start again, and starts them when due.

    ``wants_restart(name, exit_code)`` is the policy: whether that child is to run again after that
    exit. A child whose policy keeps it down, or that it gave up on, is reported once and left alone.
    Only children seen running first count: the supervisor checks its own start-up itself.
    """

    wants_restart: Callable[[str, int], bool]
    make_backoff: Callable[[], Backoff] = Backoff
    restarts: dict[str, int] = field(default_factory=dict)
    """Starts again so far, by child name."""
    _backoff: dict[str, Backoff] = field(default_factory=dict, init=False, repr=False)
    _due: dict[str, float] = field(default_factory=dict, init=False, repr=False)
    """``time.monotonic()`` at which each child waiting to start again is due."""
    _done: set[str] = field(default_factory=set, init=False, repr=False)
    """Children reported exited for good."""

    def check(self, children: dict[str, Child], now: float) -> list[Exit]:
        """Start the children whose wait ended by ``now`` (``time.monotonic()``), then return every
        child newly seen exited, each with what happens to it."""
        for name in [n for n, due in self._due.items() if due <= now]:
            del self._due[name]
            children[name].restart()
            self.restarts[name] = self.restarts.get(name, 0) + 1
        exits = []
        for name, child in children.items():
            if child.running or name in self._due or name in self._done:
                continue
            code, uptime_s = child.proc.returncode, now - child.started_at
            backoff = self._backoff.setdefault(name, self.make_backoff())
            delay = backoff.after_exit(uptime_s) if self.wants_restart(name, code) else None
            if delay is None:
                self._done.add(name)
                gave_up = backoff.quick_exits >= backoff.max_quick_exits
                exits.append(Exit(name, code, uptime_s, None, gave_up, backoff.quick_exits))
            else:
                self._due[name] = now + delay
                exits.append(Exit(name, code, uptime_s, delay, False, backoff.quick_exits))
        return exits
