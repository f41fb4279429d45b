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
whole config (e.g. ``tcp/0.0.0.0:7447`` in a container). A file Zenoh cannot read or parse is a
`ZenohConfigError` (a ValueError) naming the option, the file and Zenoh's reason on one line, which
every command reports as its exit 2, instead of a traceback ending in Zenoh's multi-line parser text.

Security (see ``services.security``) is added on top of either: a router given a users file
(``--zenoh-users`` or ``ROLLMAP_ZENOH_USERS``) accepts only the listed user/password pairs and
enforces the fleet's access-control rules built from those usernames; a client given a credentials
file (``--zenoh-credentials`` or ``ROLLMAP_ZENOH_CREDENTIALS``, one ``user:password`` line)
authenticates with it.

`open_session` opens a client's session so that Ctrl-C and SIGTERM still work while it waits for its
router (`zenoh.open` itself waits in native code, where Python runs no signal handler), and says so
with a WARNING when the router is there but refuses the session (its credentials).

`init_zenoh_log` starts Zenoh's own log for every process that shows it, without the password that
`zenoh.open` would log at DEBUG.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import socket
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
REFUSAL_CHECK_S = 1.0
"""How often `open_session`, while it waits, checks whether the router is up but refuses the session."""
RECONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 500, "period_increase_factor": 1.5}
"""A client's (re)connection attempts: every 0.25 s, then every 0.5 s. Zenoh's default (1 s, doubling
up to 4 s) tried again 1, 3 and 7 s after a router went: a router restarted in 1.2 s (0.4 s of it its
own start) had every liveliness token away for 3.0 s, past the API's 1.5 s offline debounce; with
these, 1.64 s, the clients back 0.03 s after its port opened. Against a router that is away, an
attempt is one refused TCP connect."""
TCP_CHECK_TIMEOUT_S = 0.5
"""Connect timeout of that check's TCP probe of each router endpoint."""
REFUSAL_FAST_S = 2.0
"""A probe open refused sooner than this was refused by the router (0.00-0.01 s on loopback); one
that fails only later timed out in the handshake (10 s): the router stalled, not refused."""
CONFIG_LOG_TARGET = "zenoh::api::session"
"""The Zenoh log target under which `zenoh.open` logs its whole Config at DEBUG, a client's
password included (``usrpwd: UsrPwdConf { user: Some("mapper"), password: Some("...") }``)."""
_LEVEL_RANKS = {"off": 0, "error": 1, "warn": 2, "info": 3, "debug": 4, "trace": 5} | {
    str(rank): rank for rank in range(6)}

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


def _insert_endpoints(config: zenoh.Config, kind: str, endpoints: list[str]) -> None:
    """``kind`` (listen or connect) ``endpoints`` into ``config``; one Zenoh cannot parse (``tcp:host``
    for ``tcp/host:port``) is a `ZenohConfigError` naming ``--listen`` or ``--connect``, not a traceback."""
    import zenoh

    try:
        config.insert_json5(f"{kind}/endpoints", json.dumps(endpoints))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"--{kind} {','.join(endpoints)}: {zenoh_error_text(exc, in_file=False)}") from exc


def router_config(
    listen: str | Iterable[str] | None = None, *, config_file: str | None = None, users_file: str | None = None
) -> zenoh.Config:
    """A router listening on ``listen`` (default ``tcp/127.0.0.1:7447``), secured by ``users_file`` if any."""
    config = _from_file(config_file)
    if config is None:
        config = _base("router")
        _insert_endpoints(config, "listen", _endpoints(listen))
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
        _insert_endpoints(config, "connect", _endpoints(connect))
        config.insert_json5("connect/timeout_ms", "-1" if wait_for_router else "0")
        config.insert_json5("connect/retry", json.dumps(RECONNECT_RETRY))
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


class ZenohConfigError(ValueError):
    """A Zenoh config file that cannot be used; the one-line message names the option, the file and why."""


def _from_file(config_file: str | None) -> zenoh.Config | None:
    import zenoh

    path = config_file or os.environ.get(CONFIG_ENV) or None
    if not path:
        return None
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as exc:  # missing, unreadable, not JSON5, or keys and values Zenoh does not take
        raise ZenohConfigError(f"{config_file_source(config_file)}: {zenoh_error_text(exc)}") from exc


def config_file_source(config_file: str | None) -> str | None:
    """How the config file in use was given, for an error line: ``--zenoh-config PATH``, else
    ``$ROLLMAP_ZENOH_CONFIG PATH``; None when the config is built from the endpoints."""
    if config_file:
        return f"--zenoh-config {config_file}"
    path = os.environ.get(CONFIG_ENV)
    return f"${CONFIG_ENV} {path}" if path else None


_RUST_SOURCE = re.compile(r" at \S+\.rs:\d+\.?")
_JSON5_POSITION = re.compile(r"-->\s*(\d+):(\d+)")
_JSON5_EXPECTED = re.compile(r"^\s*= (.+)$", re.MULTILINE)
_SERDE_MESSAGE = re.compile(r'Message \{ msg: "(.*)", location: '
                            r'(?:Some\(Location \{ line: (\d+), column: (\d+) \}\)|None) \}', re.DOTALL)


def zenoh_error_text(exc: Exception, *, in_file: bool = True) -> str:
    """A `zenoh.ZError` as one line for an error message. Zenoh's text ends in the Rust source file
    and line that raised it (``at /root/.cargo/.../lib.rs:1484.``, meaningless to an operator), a
    JSON5 syntax error is a multi-line excerpt with a caret under the column, and a key or value the
    config does not take is a Rust debug dump (``JSON error: Message { msg: "...", location: ... }``):
    each is reduced to its reason and, ``in_file`` (a config file, not a value rollmap inserted),
    the line and column where Zenoh found it."""
    text = _RUST_SOURCE.sub("", str(exc))
    position, expected = _JSON5_POSITION.search(text), _JSON5_EXPECTED.findall(text)
    if position and expected:
        return f"not valid JSON5: line {position[1]}, column {position[2]}: {expected[-1].strip()}"
    if serde := _SERDE_MESSAGE.search(text):
        if not in_file:
            return serde[1]
        where = f"line {serde[2]}, column {serde[3]}: " if serde[2] else ""
        return f"not a Zenoh config: {where}{serde[1]}"
    return " ".join(text.split())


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


def init_zenoh_log(default_level: str) -> None:
    """Start Zenoh's log (on stdout, the only writer zenoh-python has) with the filter of ``RUST_LOG``
    (``default_level`` when unset), but with `CONFIG_LOG_TARGET` capped at info: with
    ``RUST_LOG=debug`` a client's `zenoh.open` logged its Config, the password of
    ``--zenoh-credentials`` in clear, into any log collector.

    Zenoh reads ``RUST_LOG`` itself before its fallback, so the variable is hidden from it for the
    call (and put back: children and later readers see it unchanged)."""
    import zenoh

    log_filter = zenoh_log_filter(os.environ.get("RUST_LOG") or default_level)
    saved = os.environ.pop("RUST_LOG", None)
    try:
        zenoh.init_log_from_env_or(log_filter)
    finally:
        if saved is not None:
            os.environ["RUST_LOG"] = saved


def zenoh_log_filter(log_filter: str) -> str:
    """``log_filter`` (``RUST_LOG`` syntax) with `CONFIG_LOG_TARGET` capped at info, and unchanged
    where that target logs at info or less already (a cap appended then would raise it)."""
    if _target_level(log_filter, CONFIG_LOG_TARGET) <= _LEVEL_RANKS["info"]:
        return log_filter
    return f"{log_filter},{CONFIG_LOG_TARGET}=info"


def _target_level(log_filter: str, target: str) -> int:
    """The level rank a tracing ``EnvFilter`` string (``RUST_LOG`` syntax) gives ``target``: its longest
    matching ``prefix=level`` directive, a bare level for any target, a bare target meaning trace;
    none matching: error (a rank at or below info needs no cap either way)."""
    rank, matched = _LEVEL_RANKS["error"], -1
    for directive in filter(None, (part.strip() for part in log_filter.split(","))):
        name, sep, level = directive.rpartition("=")
        if not sep:
            name, level = ("", directive) if directive.lower() in _LEVEL_RANKS else (directive, "trace")
        name = name.split("[", 1)[0]
        if target.startswith(name) and len(name) > matched and level.lower() in _LEVEL_RANKS:
            rank, matched = _LEVEL_RANKS[level.lower()], len(name)
    return rank


def config_from_args(args: argparse.Namespace, role: str) -> zenoh.Config:
    """The config that `add_zenoh_args` flags describe."""
    if role == "router":
        return router_config(getattr(args, "listen", None), config_file=args.zenoh_config,
                             users_file=getattr(args, "zenoh_users", None))
    return client_config(getattr(args, "connect", None), config_file=args.zenoh_config,
                         credentials_file=getattr(args, "zenoh_credentials", None))


class OpenInterrupted(Exception):
    """The stop event was set while `open_session` still waited for the router; the message says where."""


class SessionOpenError(ZenohConfigError):
    """`zenoh.open` refused a config it had parsed (in a ``--zenoh-config`` file, say, a peer's listen
    endpoint another process holds, or a TLS file that is not there): one line with Zenoh's reason, so
    that a command exits 2 on it, not with a traceback."""


class _Opening:
    """`zenoh.open` in a daemon thread: the caller's thread stays free to run signal handlers, and the
    process can exit while the open still waits (a daemon thread does not hold it up)."""

    def __init__(self, config: zenoh.Config):
        self.done = threading.Event()
        self.session: zenoh.Session | None = None
        self.error: BaseException | None = None
        self._lock = threading.Lock()
        self._abandoned = False
        threading.Thread(target=self._open, args=(config,), name="zenoh-open", daemon=True).start()

    def _open(self, config: zenoh.Config) -> None:
        import zenoh

        try:
            session = zenoh.open(config)
        except BaseException as exc:  # re-raised in the caller's thread (a Rust panic too: not an Exception)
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


def _tcp_addresses(config: zenoh.Config) -> list[tuple[str, int]]:
    """(host, port) of the ``tcp/`` and ``tls/`` connect endpoints of ``config`` (others: none)."""
    endpoints = json.loads(config.get_json("connect/endpoints"))
    out = []
    for endpoint in endpoints if isinstance(endpoints, list) else []:
        match = re.fullmatch(r"(?:tcp|tls)/\[?([^\]?#]+?)\]?:(\d+)(?:[?#].*)?", str(endpoint))
        if match:
            out.append((match[1], int(match[2])))
    return out


def _accepts_tcp(address: tuple[str, int]) -> bool:
    try:
        with socket.create_connection(address, timeout=TCP_CHECK_TIMEOUT_S):
            return True
    except OSError:
        return False


def _refusal_warning(config: zenoh.Config) -> str:
    user = json.loads(config.get_json("transport/auth/usrpwd/user"))
    if user is None:
        why = f"without credentials: a secured router needs --zenoh-credentials FILE (or ${CREDENTIALS_ENV})"
    else:
        why = (f"as user {user!r}: check its credentials file (--zenoh-credentials or ${CREDENTIALS_ENV}) "
               f"against the router's --zenoh-users file; a router without --zenoh-users refuses every "
               f"session with credentials")
    return (f"the router at {_router_endpoints(config)} accepts connections but refuses this session {why} "
            f"(or that endpoint is no Zenoh router); still waiting, in case the router restarts with new users")


def _watch_for_refusal(config: zenoh.Config, finished: threading.Event) -> None:
    """Until ``finished``: every `REFUSAL_CHECK_S`, if a router endpoint accepts TCP connections, try
    one open with the same credentials that fails at once instead of waiting; refused within
    `REFUSAL_FAST_S` means the router is up and refuses the session, logged once as a WARNING (a
    probe that fails only after Zenoh's own handshake timeout met a router that did not answer, or
    a port that is no Zenoh: that says nothing about credentials, and the watch goes on); accepted, the waiting open
    gets in at its next retry, and the watch ends. The probe is a plain client (no listener of its
    own to clash with a peer config's, no multicast). Runs in its own daemon thread: name resolution
    and the probe may block (a silent host, a port that is no Zenoh)."""
    import zenoh

    addresses = _tcp_addresses(config)
    probe = zenoh.Config.from_json5(str(config))
    for key, value in (("mode", '"client"'), ("connect/timeout_ms", "0"), ("listen/endpoints", "[]"),
                       ("scouting/multicast/enabled", "false")):
        probe.insert_json5(key, value)
    while addresses and not finished.wait(REFUSAL_CHECK_S):
        if not any(_accepts_tcp(address) for address in addresses):
            continue
        started = time.monotonic()
        try:
            zenoh.open(probe).close()
        except zenoh.ZError:
            refused_fast = time.monotonic() - started < REFUSAL_FAST_S
            if refused_fast and not finished.is_set():
                log.warning("%s", _refusal_warning(config))
            if not refused_fast:  # no answer in time (a stalled router, a port that is no Zenoh): no verdict
                continue
        return


def open_session(config: zenoh.Config, stop: threading.Event) -> zenoh.Session:
    """``zenoh.open(config)``, interrupted by ``stop``: raises `OpenInterrupted` when ``stop`` is set
    before the session is open, and `SessionOpenError` with Zenoh's reason when the open fails.

    A client waits for its router inside `zenoh.open` (``connect/timeout_ms = -1``, see `client_config`)
    in native code, where Python runs no signal handler: SIGINT and SIGTERM went unnoticed, silently,
    until a router appeared, and only SIGKILL ended the process. Here the open runs in a daemon
    thread and the calling (main) thread waits for it in short slices, so its signal handlers run and
    can set ``stop``; after `WAIT_NOTICE_S` one line says which router it waits for.

    A router that is up but refuses the session (a wrong, missing or not yet known credential) looks
    the same to `zenoh.open`: it retries forever. `_watch_for_refusal` tells the two apart and logs
    one WARNING naming ``--zenoh-credentials``; the open keeps waiting rather than failing, because
    the users file a router reads at its start can lag behind the credentials for a while:
    ``secrets rotate`` or ``secrets init --robots`` followed by a restart of the services before the
    router's (or all at once, as ``docker compose restart`` does). Then Zenoh's next retry gets in as
    soon as the router is back with the new users, with no second restart of every service, and a
    credential that is really wrong is named in the log within `REFUSAL_CHECK_S`.
    """
    import zenoh

    opening = _Opening(config)
    finished = threading.Event()
    threading.Thread(target=_watch_for_refusal, args=(config, finished), name="zenoh-refusal", daemon=True).start()
    notice_at, noticed = time.monotonic() + WAIT_NOTICE_S, False
    try:
        while not opening.done.wait(0.1):
            if stop.is_set() and opening.abandon():
                raise OpenInterrupted(f"stopped while waiting for the router at {_router_endpoints(config)}")
            if not noticed and time.monotonic() >= notice_at:
                noticed = True
                log.info("waiting for the router at %s", _router_endpoints(config))
    finally:
        finished.set()
    if isinstance(opening.error, zenoh.ZError):
        raise SessionOpenError(f"Zenoh cannot open the session: {zenoh_error_text(opening.error, in_file=False)}") \
            from opening.error
    if opening.error is not None:
        raise opening.error
    return opening.session
