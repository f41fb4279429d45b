"""One place that builds the `zenoh.Config` of every rollmap process.

Defaults suit a single machine: the router listens on ``tcp/127.0.0.1:7447``, clients connect there,
multicast scouting is off (it costs ~0.5 s per session and advertises every interface), and a client
waits for its router (``connect/timeout_ms = -1``) instead of failing at once, so services can start
in any order. Shared memory is off: with it on (Zenoh 1.10's default), a payload above 3 KB between
processes of one host travels as a buffer of the sender's SHM pool, and when the pool has recycled
that buffer before a slow receiver reads it, the receiver drops the sample ("Buffer is invalidated",
logged at DEBUG only) although it was sent reliable with ``BLOCK``: the fuzz test lost 1-7 of its
100 oversized (62 KB) payloads in 2 of 4 runs with the other core busy, none with shared memory off.

``--listen`` / ``--connect`` (repeatable, comma-separated allowed) override the endpoints; a JSON5
file given by ``--zenoh-config`` or the ``ROLLMAP_ZENOH_CONFIG`` environment variable replaces the
whole config (e.g. ``tcp/0.0.0.0:7447`` in a container).

Security (see ``services.security``) is added on top of either: a router given a users file
(``--zenoh-users`` or ``ROLLMAP_ZENOH_USERS``) accepts only the listed user/password pairs and
enforces the fleet's access-control rules built from those usernames; a client given a credentials
file (``--zenoh-credentials`` or ``ROLLMAP_ZENOH_CREDENTIALS``, one ``user:password`` line)
authenticates with it.

`open_session` opens a client's session so that Ctrl-C and SIGTERM still work while it waits for its
router (`zenoh.open` itself waits in native code, where Python runs no signal handler).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
CONFIG_ENV = "ROLLMAP_ZENOH_CONFIG"
USERS_ENV = "ROLLMAP_ZENOH_USERS"
CREDENTIALS_ENV = "ROLLMAP_ZENOH_CREDENTIALS"
WAIT_NOTICE_S = 1.0
"""How long `open_session` waits before it logs that the router is not there yet (one on loopback
answers within milliseconds)."""

log = logging.getLogger(__name__)


def _endpoints(value: str | Iterable[str] | None) -> list[str]:
    if value is None:
        return [DEFAULT_ENDPOINT]
    items = [value] if isinstance(value, str) else list(value)
    out = [part.strip() for item in items for part in item.split(",") if part.strip()]
    return out or [DEFAULT_ENDPOINT]


def _base(mode: str) -> zenoh.Config:
    import zenoh  # here, so `rollmap --help` does not load Zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


def router_config(
    listen: str | Iterable[str] | None = None, *, config_file: str | None = None, users_file: str | None = None
) -> zenoh.Config:
    """A router listening on ``listen`` (default ``tcp/127.0.0.1:7447``), secured by ``users_file`` if any."""
    config = _from_file(config_file)
    if config is None:
        config = _base("router")
        config.insert_json5("listen/endpoints", json.dumps(_endpoints(listen)))
    users_path = users_file or os.environ.get(USERS_ENV) or None
    if users_path:
        secure_router(config, users_path)
    return config


def client_config(
    connect: str | Iterable[str] | None = None, *, config_file: str | None = None, wait_for_router: bool = True,
    credentials_file: str | None = None,
) -> zenoh.Config:
    """A client of the router(s) at ``connect``; with ``wait_for_router`` `zenoh.open` blocks until one is up."""
    config = _from_file(config_file)
    if config is None:
        config = _base("client")
        config.insert_json5("connect/endpoints", json.dumps(_endpoints(connect)))
        config.insert_json5("connect/timeout_ms", "-1" if wait_for_router else "0")
    credentials_path = credentials_file or os.environ.get(CREDENTIALS_ENV) or None
    if credentials_path:
        authenticate(config, credentials_path)
    return config


def secure_router(config: zenoh.Config, users_file: str) -> None:
    """Accept only the users listed in ``users_file`` and enforce the fleet's access control."""
    from services.security import acl_config, read_users

    users = read_users(users_file)  # checked here: Zenoh itself would only say "Unable to connect"
    config.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(os.path.abspath(users_file)))
    config.insert_json5("access_control", json.dumps(acl_config(u.user for u in users)))


def authenticate(config: zenoh.Config, credentials_file: str) -> None:
    """Present the ``user:password`` of ``credentials_file`` to the router."""
    from services.security import read_credential

    cred = read_credential(credentials_file)
    config.insert_json5("transport/auth/usrpwd", json.dumps({"user": cred.user, "password": cred.password}))


def _from_file(config_file: str | None) -> zenoh.Config | None:
    import zenoh

    path = config_file or os.environ.get(CONFIG_ENV) or None
    return zenoh.Config.from_file(path) if path else None


def add_zenoh_args(parser: argparse.ArgumentParser, role: str) -> None:
    """``--listen`` (router) or ``--connect`` (client) and ``--zenoh-config`` for a command."""
    flag, meta = ("--listen", "listen") if role == "router" else ("--connect", "connect")
    parser.add_argument(
        flag, dest=meta, action="append", default=None, metavar="ENDPOINT",
        help=f"Zenoh endpoint to {meta} on/to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--zenoh-config", default=None, metavar="FILE",
        help=f"JSON5 Zenoh config used instead of the endpoints (or ${CONFIG_ENV})",
    )
    if role == "router":
        parser.add_argument(
            "--zenoh-users", default=None, metavar="FILE",
            help=f"user:password dictionary (from `rollmap secrets init`): require authentication and "
            f"enforce the fleet's access control (or ${USERS_ENV})",
        )
    else:
        parser.add_argument(
            "--zenoh-credentials", default=None, metavar="FILE",
            help=f"file with this service's user:password line, for a secured router (or ${CREDENTIALS_ENV})",
        )


def config_from_args(args: argparse.Namespace, role: str) -> zenoh.Config:
    """The config that `add_zenoh_args` flags describe."""
    if role == "router":
        return router_config(getattr(args, "listen", None), config_file=args.zenoh_config,
                             users_file=getattr(args, "zenoh_users", None))
    return client_config(getattr(args, "connect", None), config_file=args.zenoh_config,
                         credentials_file=getattr(args, "zenoh_credentials", None))


class OpenInterrupted(Exception):
    """The stop event was set while `open_session` still waited for the router; the message says where."""


class _Opening:
    """`zenoh.open` in a daemon thread: the caller's thread stays free to run signal handlers, and the
    process can exit while the open still waits (a daemon thread does not hold it up)."""

    def __init__(self, config: zenoh.Config):
        self.done = threading.Event()
        self.session: zenoh.Session | None = None
        self.error: Exception | None = None
        self._lock = threading.Lock()
        self._abandoned = False
        threading.Thread(target=self._open, args=(config,), name="zenoh-open", daemon=True).start()

    def _open(self, config: zenoh.Config) -> None:
        import zenoh

        try:
            session = zenoh.open(config)
        except Exception as exc:  # re-raised in the caller's thread
            self.error = exc
            self.done.set()
            return
        with self._lock:
            if not self._abandoned:
                self.session = session
                self.done.set()
                return
        session.close()  # the caller gave up meanwhile: an unclosed session would hang the exit

    def abandon(self) -> bool:
        """Give up on the open; False when it finished first (its result is then the caller's)."""
        with self._lock:
            self._abandoned = not self.done.is_set()
            return self._abandoned


def _router_endpoints(config: zenoh.Config) -> str:
    """The ``connect`` endpoints of ``config``, for a log line."""
    endpoints = json.loads(config.get_json("connect/endpoints"))
    return ", ".join(endpoints) if isinstance(endpoints, list) and endpoints else json.dumps(endpoints)


def open_session(config: zenoh.Config, stop: threading.Event) -> zenoh.Session:
    """``zenoh.open(config)``, interrupted by ``stop``: raises `OpenInterrupted` when ``stop`` is set
    before the session is open, and the open's own error (``zenoh.ZError``) when it fails.

    A client waits for its router inside `zenoh.open` (``connect/timeout_ms = -1``, see `client_config`)
    in native code, where Python runs no signal handler: SIGINT and SIGTERM went unnoticed, silently,
    until a router appeared, and only SIGKILL ended the process. Here the open runs in a daemon
    thread and the calling (main) thread waits for it in short slices, so its signal handlers run and
    can set ``stop``; after `WAIT_NOTICE_S` one line says which router it waits for.
    """
    opening = _Opening(config)
    notice_at, noticed = time.monotonic() + WAIT_NOTICE_S, False
    while not opening.done.wait(0.1):
        if stop.is_set() and opening.abandon():
            raise OpenInterrupted(f"stopped while waiting for the router at {_router_endpoints(config)}")
        if not noticed and time.monotonic() >= notice_at:
            noticed = True
            log.info("waiting for the router at %s", _router_endpoints(config))
    if opening.error is not None:
        raise opening.error
    return opening.session
