"""Opening a session on a secured router: a refused credential is named instead of waited on in
silence, and Zenoh's debug log keeps the password out (real routers and mappers on 127.0.0.1)."""

from __future__ import annotations

import logging
import shutil
import signal
import threading
import time

import pytest

from rollmap.cli import main
from rollmap.supervisor import Child, free_tcp_port, rollmap_command
from services.security import Credential, SecretsLayout, read_users, write_private
from services.zenoh_config import (CONFIG_LOG_TARGET, REFUSAL_CHECK_S, REFUSAL_FAST_S, WAIT_NOTICE_S,
                                   OpenInterrupted, client_config, open_session, zenoh_log_filter)

pytestmark = pytest.mark.timeout(120)

REFUSED = "accepts connections but refuses this session"


def waited_log(config, caplog, wait_s: float) -> tuple[list[logging.LogRecord], float]:
    """What `open_session` logs while it waits, stopped at its first WARNING or after ``wait_s`` (it
    must not open), and when it was stopped (s after the start)."""
    stop = threading.Event()
    started = time.monotonic()

    def stop_at_warning() -> None:
        while time.monotonic() - started < wait_s and not stop.is_set():
            if any(r.levelno == logging.WARNING for r in caplog.records):
                break
            time.sleep(0.02)
        stop.set()

    caplog.clear()
    watcher = threading.Thread(target=stop_at_warning)
    with caplog.at_level(logging.INFO, logger="services.zenoh_config"), pytest.raises(OpenInterrupted):
        watcher.start()
        open_session(config, stop)
    watcher.join(timeout=30)  # bounded: pytest-timeout's SIGALRM may land on a Zenoh thread
    return [r for r in caplog.records if r.name == "services.zenoh_config"], time.monotonic() - started


def test_refused_session_is_named_and_an_absent_router_is_not(secured_fleet, tmp_path, caplog):
    wait_s = WAIT_NOTICE_S + 2 * REFUSAL_CHECK_S + 0.5
    wrong = tmp_path / "wrong.cred"
    write_private(wrong, Credential("robot.r1", "not-the-password").line())
    for credentials, who in ((str(wrong), "as user 'robot.r1'"), (None, "without credentials")):
        records, stopped_s = waited_log(client_config(secured_fleet.endpoint, credentials_file=credentials),
                                        caplog, wait_s)
        warnings = [r.getMessage() for r in records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and REFUSED in warnings[0] and who in warnings[0], warnings
        assert "--zenoh-credentials" in warnings[0]
        assert stopped_s < REFUSAL_CHECK_S + 1.0  # the first check, one second after the open began
    absent = f"tcp/127.0.0.1:{free_tcp_port()}"  # nothing listens: plain waiting, no blame on credentials
    records, _ = waited_log(client_config(absent, credentials_file=str(wrong)), caplog, wait_s)
    assert [r.levelno for r in records] == [logging.INFO] and "waiting for the router" in records[0].getMessage()


def test_a_router_that_does_not_answer_is_not_taken_for_a_refusal(tmp_path, caplog):
    """A router that accepts the TCP connection but stalls (SIGSTOPped here: a loaded or swapping
    host) fails the probe only after Zenoh's 10 s handshake timeout; that says nothing about
    credentials, so there is no warning blaming them."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log").start()
    try:
        router.wait_tcp(port)
        router.proc.send_signal(signal.SIGSTOP)
        records, _ = waited_log(client_config(endpoint), caplog, REFUSAL_FAST_S + 11.0)
    finally:
        router.proc.send_signal(signal.SIGCONT)
        router.stop()
    assert not [r.getMessage() for r in records if r.levelno == logging.WARNING]


def test_refused_mapper_waits_and_joins_the_router_restarted_with_its_new_password(tmp_path):
    """The case that makes a refusal a warning, not an exit: the mapper restarted with its rotated
    password before the router. It says so, and gets in once the router is back with the new users."""
    layout = SecretsLayout(tmp_path / "s")
    assert main(["secrets", "init", "--dir", str(layout.root), "--robots", "r1"]) == 0
    old_users = tmp_path / "old-users.txt"
    shutil.copy(layout.users_file, old_users)
    assert main(["secrets", "rotate", "--dir", str(layout.root), "--users", "mapper"]) == 0
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Child("router", rollmap_command("router", "--listen", endpoint, "--zenoh-users", str(old_users)),
                   tmp_path / "router-old.log").start()
    mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp_path / "map.sqlite"),
                                             "--zenoh-credentials", str(layout.credential_file("mapper"))),
                   tmp_path / "mapper.log")
    try:
        router.wait_tcp(port)
        started = time.monotonic()
        mapper.start().wait_log(f"{REFUSED} as user 'mapper'", timeout_s=15)
        warned_s = time.monotonic() - started
        assert "mapper ready" not in mapper.log_tail(100_000) and mapper.running
        assert router.stop() == 0
        router = Child("router", rollmap_command("router", "--listen", endpoint, "--zenoh-users",
                                                 str(layout.users_file)), tmp_path / "router-new.log").start()
        restarted = time.monotonic()
        mapper.wait_log("mapper ready", timeout_s=20)
        joined_s = time.monotonic() - restarted
    finally:
        exits = [mapper.stop(), router.stop()]
    print(f"refusal warned {warned_s:.1f} s after the mapper started, joined {joined_s:.1f} s after the restart")
    assert exits == [0, 0]
    assert warned_s < 10.0  # the process start (~2 s) plus WAIT_NOTICE_S/REFUSAL_CHECK_S, not forever


def test_debug_log_of_router_and_mapper_holds_no_password(tmp_path):
    """``RUST_LOG=debug`` is what one sets to see why a session does not open; Zenoh logged the
    client's whole Config then, password included. Every password of the users file stays out."""
    layout = SecretsLayout(tmp_path / "s")
    assert main(["secrets", "init", "--dir", str(layout.root), "--robots", "r1"]) == 0
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    debug = {"RUST_LOG": "debug"}
    router = Child("router", rollmap_command("router", "--listen", endpoint, "--zenoh-users", str(layout.users_file)),
                   tmp_path / "router.log", env=debug).start()
    mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp_path / "map.sqlite"),
                                             "--zenoh-credentials", str(layout.credential_file("mapper"))),
                   tmp_path / "mapper.log", env=debug)
    try:
        router.wait_tcp(port)
        mapper.start().wait_log("mapper ready", timeout_s=30)
    finally:
        exits = [mapper.stop(), router.stop()]
    assert exits == [0, 0]
    for child in (router, mapper):
        text = child.log_path.read_text(errors="replace")
        assert text.count("DEBUG") > 20, child.name  # Zenoh's debug log is on, the transport's included
        assert not [c.user for c in read_users(layout.users_file) if c.password in text], child.name


@pytest.mark.parametrize("rust_log, capped", [
    ("debug", True), ("trace", True), ("warn,zenoh=trace", True), ("info,zenoh::api::session=debug", True),
    ("zenoh", True), ("warn", False), ("info", False), ("zenoh::net=debug", False),
    ("zenoh::api=debug,zenoh::api::session=warn", False),
])
def test_log_filter_caps_only_a_verbose_config_target(rust_log, capped):
    """Capped: the target that logs the Config would log at debug or trace, and is then at info;
    otherwise the filter is the user's, unchanged (a cap would raise a target set lower)."""
    assert zenoh_log_filter(rust_log) == (f"{rust_log},{CONFIG_LOG_TARGET}=info" if capped else rust_log)
