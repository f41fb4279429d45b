"""Starting and stopping the fleet's processes under real signals, with real processes only.

- A service stopped while it still imports exits 0, as one stopped later does.
- A robot, mapper or API that waits for a router that is not there stops at once on SIGINT or
  SIGTERM (``zenoh.open`` waits in native code, where Python ran no signal handler), and says once
  what it waits for; one whose router comes later starts normally.
- ``stop_together`` gives all children one shared deadline per step (SIGINT, SIGTERM, SIGKILL),
  so robots stuck waiting for a frozen mapper's acknowledgements stop together in about 10 s, and a
  child that needed SIGKILL makes ``rollmap up`` exit non-zero, naming it.
- ``rollmap up`` stops its fleet on SIGHUP (a closed terminal), and a SIGKILLed ``rollmap up``
  leaves no child behind.
- A stop that comes while ``rollmap up`` still waits for a part to be ready ends it at once.
- A signal that one of a process's other threads takes still stops it, and so does one that arrives
  while the main thread is inside a wait on its stop event (`services.signals`).

Every test checks in /proc that no process of its fleet is left.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

import httpx
import pytest

from processes import pids_with, processes_with
from rollmap.supervisor import Child, free_tcp_port, rollmap_command, stop_together, tcp_port_in_use, wait_until


def _wait_gone(text: str, timeout_s: float) -> dict[int, str]:
    """Wait until no process with ``text`` in its command line is left; the command lines by pid of
    those still left after ``timeout_s``, so a failure names which child stayed."""
    wait_until(lambda: not pids_with(text), timeout_s=timeout_s)
    return processes_with(text)


def _kill_left(text: str) -> None:
    """SIGKILL whatever a failed test left (stopped processes included)."""
    for pid in pids_with(text):
        os.kill(pid, signal.SIGKILL)


SERVICES_WAITING = {
    "robot": lambda tmp: ["robot", "--id", "r9", "--outbox", str(tmp / "r9.sqlite")],
    "mapper": lambda tmp: ["mapper", "--db", str(tmp / "map.sqlite")],
    "api": lambda tmp: ["api", "--host", "127.0.0.1", "--port", str(free_tcp_port())],
}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("service", SERVICES_WAITING)
def test_a_service_waiting_for_its_router_stops_at_once_on_a_signal(tmp_path, service, sig):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"  # no router there
    child = Child(service, rollmap_command(*SERVICES_WAITING[service](tmp_path), "--connect", endpoint),
                  tmp_path / f"{service}.log").start()
    try:
        child.wait_log(f"waiting for the router at {endpoint}", timeout_s=30)
        time.sleep(1.0)  # well inside zenoh.open's wait
        sent = time.monotonic()
        child.proc.send_signal(sig)
        code = child.proc.wait(timeout=10)
        took = time.monotonic() - sent
    finally:
        child.stop(timeout_s=5)
    log = child.log_tail(100_000)
    assert code == 0, log
    assert took < 3.0, f"{service} took {took:.1f} s to stop:\n{log}"
    assert log.count(": waiting for the router at") == 1, log  # one notice, however long it waits
    assert f"stopped while waiting for the router at {endpoint}" in log, log
    assert "Traceback" not in log, log
    assert not pids_with(endpoint)


def _has_mapped(pid: int, library: str) -> bool:
    """Whether process ``pid`` has a file whose name contains ``library`` mapped (an extension module
    it imported); False once it is gone."""
    try:
        with open(f"/proc/{pid}/maps") as maps:
            return library in maps.read()
    except OSError:
        return False


SERVICES = {**SERVICES_WAITING, "router": lambda tmp: ["router"]}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("service", SERVICES)
def test_a_service_stopped_while_it_still_imports_exits_0(tmp_path, service, sig):
    """A stop that comes before the service has installed its own handlers (``rollmap up`` stopping
    as a part it started again still imports its modules) is its normal stop too: exit 0, no
    traceback, not the 130 of an interrupted tool nor the -15 of SIGTERM's default action.

    The signal goes as soon as zenoh's extension is mapped; the router has little left to import
    then, so a start whose stop came after its imports (its log says it got ready or waits for its
    router) is tried again, up to 5 starts, each of which must exit 0."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    option = "--listen" if service == "router" else "--connect"
    for attempt in range(5):
        child = Child(service, rollmap_command(*SERVICES[service](tmp_path), option, endpoint),
                      tmp_path / f"{service}-{attempt}.log").start()
        try:
            assert wait_until(lambda: _has_mapped(child.proc.pid, "zenoh.abi3.so"), timeout_s=30, every_s=0.002)
            child.proc.send_signal(sig)
            code = child.proc.wait(timeout=10)
        finally:
            child.stop(timeout_s=5)
        log = child.log_tail(100_000)
        assert code == 0, log
        assert "Traceback" not in log, log
        if "ready" not in log and "waiting for the router" not in log:
            return
    pytest.fail(f"every stop of 5 came after {service}'s imports")


def test_a_mapper_waiting_for_its_router_starts_when_the_router_comes(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp_path / "map.sqlite")),
                   tmp_path / "mapper.log").start()
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log")
    try:
        mapper.wait_log(f"waiting for the router at {endpoint}", timeout_s=30)
        router.start()
        mapper.wait_log("mapper ready", timeout_s=30)
        assert mapper.stop(timeout_s=10) == 0, mapper.log_tail()
    finally:
        stop_together([mapper, router], timeout_s=10)
    assert not mapper.killed and not router.killed
    assert not pids_with(endpoint)


STUBBORN = ("import signal, sys, time\n"
            "for name in sys.argv[1:]: signal.signal(getattr(signal, name), signal.SIG_IGN)\n"
            "print('ready', flush=True)\n"
            "time.sleep(120)\n")


def _script_child(tmp_path, name: str, script: str, *argv: str) -> Child:
    """A real Python process running ``script``, started and ready when it has logged 'ready'."""
    child = Child(name, [sys.executable, "-c", script, *argv], tmp_path / f"{name}.log").start()
    try:
        child.wait_log("ready", timeout_s=20)
    except BaseException:  # not left behind, a busy loop included
        child.stop(timeout_s=2)
        raise
    return child


def _stubborn(tmp_path, name: str, *ignored: str) -> Child:
    """A real process that ignores the ``ignored`` signals."""
    return _script_child(tmp_path, name, STUBBORN, *ignored)


def test_stop_together_shares_one_deadline_per_step_and_marks_the_killed(tmp_path):
    polite = [_stubborn(tmp_path, f"int-deaf-{k}", "SIGINT") for k in range(3)]
    started = time.monotonic()
    exits = stop_together(polite, timeout_s=1.5)
    took = time.monotonic() - started
    assert exits == {c.name: -signal.SIGTERM for c in polite}
    assert 1.4 < took < 3.0, took  # one 1.5 s wait for all three, then SIGTERM ended them (not 3 x 1.5 s)
    assert not any(c.killed for c in polite)

    deaf = [_stubborn(tmp_path, f"deaf-{k}", "SIGINT", "SIGTERM") for k in range(3)]
    started = time.monotonic()
    exits = stop_together(deaf, timeout_s=1.5)
    took = time.monotonic() - started
    assert exits == {c.name: -signal.SIGKILL for c in deaf}
    assert 2.9 < took < 5.0, took  # 1.5 s after SIGINT, 1.5 s after SIGTERM, for all together
    assert all(c.killed for c in deaf)


def _signal_another_thread(pid: int, sig: int) -> None:
    """Send ``sig`` to one thread of ``pid`` other than its main one (``tgkill``), as the kernel may
    deliver any process-directed signal, the SIGTERM of ``PR_SET_PDEATHSIG`` included, to any
    thread that does not block it: a Zenoh process has many native ones."""
    import ctypes

    others = sorted(int(tid) for tid in os.listdir(f"/proc/{pid}/task") if int(tid) != pid)
    assert others, f"process {pid} has no thread but its main one"
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.syscall(SYS_TGKILL, pid, others[-1], sig) == 0, os.strerror(ctypes.get_errno())


SYS_TGKILL = 234
"""``tgkill``'s syscall number on x86-64 (asm/unistd_64.h), which ``os`` does not wrap."""

ON_X86_64 = pytest.mark.skipif(os.uname().machine != "x86_64", reason="SYS_TGKILL is x86-64's syscall number")

HOT_WAIT = ("import sys, threading, time\n"
            "from services.signals import stop_on_signals\n"
            "stop = stop_on_signals()\n"
            "threading.Thread(target=time.sleep, args=(60,), daemon=True).start()\n"
            "print('ready', flush=True)\n"
            "while not stop.wait(0):\n"
            "    pass\n"
            "print('stopped', flush=True)\n")
"""A main thread that waits on its stop event all the time, as a robot does between chunks."""


@ON_X86_64
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_a_main_thread_that_waits_on_its_stop_event_all_the_time(tmp_path, sig):
    """A handler that set the event itself ran inside ``Event.wait()`` of that event, where the main
    thread holds the event's lock, and waited for the lock forever: 5 of 8 such children hung (a
    robot of ``rollmap up`` ignored SIGINT and SIGTERM until SIGKILL). `services.signals` sets it from
    its watcher thread."""
    for k in range(8):
        child = _script_child(tmp_path, f"hot-{k}", HOT_WAIT)
        try:
            time.sleep(0.2)
            _signal_another_thread(child.proc.pid, sig)
            assert wait_until(lambda: child.proc.poll() is not None, timeout_s=5), f"child {k} ignored {sig!r}"
        finally:
            child.stop(timeout_s=2)
        assert child.proc.returncode == 0 and "stopped" in child.log_tail(), child.log_tail()


@ON_X86_64
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_taken_by_a_native_thread_stops_the_router_the_mapper_and_a_robot(tmp_path, sig):
    """CPython runs signal handlers in the main thread only, and a main thread blocked in an
    ``Event.wait()`` without a timeout is not woken by a signal another thread took: the mapper of a
    SIGKILLed ``rollmap up`` once stayed forever. Each must log its stop and exit 0 at once."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log").start()
    mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp_path / "map.sqlite")),
                   tmp_path / "mapper.log")
    robot = Child("robot", rollmap_command("robot", "--id", "r1", "--connect", endpoint, "--drain-timeout", "1",
                                           "--outbox", str(tmp_path / "r1.sqlite")), tmp_path / "robot.log")
    try:
        router.wait_log("router ready", timeout_s=30)
        mapper.start().wait_log("mapper ready", timeout_s=30)
        robot.start().wait_log("starting at map pose", timeout_s=30)
        took = {}
        for child, stopping in ((robot, "finished (stopped)"), (mapper, "mapper stopping"),
                                (router, "router stopping")):
            sent = time.monotonic()
            _signal_another_thread(child.proc.pid, sig)
            wait_until(lambda: child.proc.poll() is not None, timeout_s=15)
            took[child.name] = time.monotonic() - sent
            assert child.proc.poll() == 0, (child.name, took, child.log_tail())
            assert stopping in child.log_tail(), child.log_tail()
    finally:
        stop_together([robot, mapper, router], timeout_s=5)
    assert max(took.values()) < 10.0, took
    assert not any(c.killed for c in (robot, mapper, router))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_running_api_stops_with_exit_0_on_a_signal(tmp_path, sig):
    """uvicorn raises the SIGTERM it stopped on again once it has shut down: under the default handler
    the API ended with -15, which Docker and systemd record as a failure."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_tcp_port()
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log").start()
    api = Child("api", rollmap_command("api", "--connect", endpoint, "--host", "127.0.0.1", "--port", str(port)),
                tmp_path / "api.log")
    try:
        router.wait_log("router ready", timeout_s=30)
        api.start().wait_http_ok(f"http://127.0.0.1:{port}/healthz", timeout_s=30)
        api.proc.send_signal(sig)
        code = api.proc.wait(timeout=20)
    finally:
        stop_together([api, router], timeout_s=5)
    assert code == 0, api.log_tail()
    assert "Traceback" not in api.log_tail(100_000), api.log_tail()


def _start_up(tmp_path, robots: int) -> tuple[Child, int, str]:
    """``rollmap up --robots N`` at 4x real time until the API sees every robot online; (child, router
    port, API URL)."""
    router_port, api_port = free_tcp_port(), free_tcp_port()
    up = Child("up", rollmap_command("up", "--robots", str(robots), "--time-scale", "4", "--data-dir",
                                     str(tmp_path / "data"), "--router-port", str(router_port),
                                     "--api-port", str(api_port)), tmp_path / "up.log").start()
    url = f"http://127.0.0.1:{api_port}"
    up.wait_log(f"rollmap API: {url}", timeout_s=90)
    assert wait_until(lambda: httpx.get(f"{url}/v1/robots").json()["online"] == robots, timeout_s=30), up.log_tail()
    return up, router_port, url


@pytest.mark.parametrize("wait", ["wait_tcp", "wait_log", "wait_http_ok"])
def test_a_wait_for_a_part_that_never_gets_ready_ends_when_its_abort_is_set(tmp_path, wait):
    port = free_tcp_port()  # nothing listens there
    argument = {"wait_tcp": port, "wait_log": "ready", "wait_http_ok": f"http://127.0.0.1:{port}/readyz"}[wait]
    child = Child("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "sleeper.log").start()
    abort = threading.Event()
    threading.Timer(0.5, abort.set).start()
    try:
        started = time.monotonic()
        assert getattr(child, wait)(argument, timeout_s=60, abort=abort) is False
        assert time.monotonic() - started < 5
    finally:
        child.stop(timeout_s=5)


def test_up_stopped_while_it_waits_for_its_router_stops_at_once(tmp_path):
    """A ``--zenoh-config`` file in the environment (which every part reads) has the router listen on
    another port than ``--router-port``, so ``up`` would wait its 20 s for the router and fail; a
    SIGINT meanwhile ends it at once, exit 0, and the router with it."""
    router_port, other_port = free_tcp_port(), free_tcp_port()
    config = tmp_path / "zenoh.json5"
    config.write_text('{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:%d"]}, '
                      'scouting: {multicast: {enabled: false}}}' % other_port)
    up = Child("up", rollmap_command("up", "--robots", "1", "--data-dir", str(tmp_path / "data"),
                                     "--router-port", str(router_port), "--api-port", str(free_tcp_port())),
               tmp_path / "up.log", env={"ROLLMAP_ZENOH_CONFIG": str(config)}).start()
    fleet = f"127.0.0.1:{router_port}"
    try:
        assert wait_until(lambda: tcp_port_in_use(other_port), timeout_s=30), up.log_tail()
        up.proc.send_signal(signal.SIGINT)
        started = time.monotonic()
        assert up.proc.wait(timeout=20) == 0, up.log_tail()
        assert time.monotonic() - started < 10, up.log_tail()
        left = _wait_gone(fleet, timeout_s=10)
    finally:
        up.stop(timeout_s=5)
        _kill_left(fleet)
    assert not left, left
    log = up.log_tail(100_000)
    assert "exit codes {'router': 0}" in log, log  # no other part was started


def test_up_stops_its_fleet_on_sighup(tmp_path):
    up, router_port, _ = _start_up(tmp_path, robots=1)
    fleet = f"127.0.0.1:{router_port}"  # in every child's command line
    try:
        assert len(pids_with(fleet)) == 4  # router, mapper, API, r1
        up.proc.send_signal(signal.SIGHUP)
        assert up.proc.wait(timeout=60) == 0, up.log_tail()
    finally:
        up.stop(timeout_s=30)
        left = _wait_gone(fleet, timeout_s=5)
        _kill_left(fleet)
    assert not left, left
    log = up.log_tail(100_000)
    assert "'router': 0" in log and "'mapper': 0" in log and "'api': 0" in log and "'r1': 0" in log, log[-3000:]


def test_a_sigkilled_up_leaves_no_child_behind(tmp_path):
    up, router_port, _ = _start_up(tmp_path, robots=1)
    fleet = f"127.0.0.1:{router_port}"
    try:
        assert len(pids_with(fleet)) == 4
        up.proc.kill()
        assert up.proc.wait(timeout=10) == -signal.SIGKILL
        left = _wait_gone(fleet, timeout_s=60)  # each child got SIGTERM from the kernel when up died
    finally:
        up.stop(timeout_s=5)
        _kill_left(fleet)
    assert not left, left
    assert not tcp_port_in_use(router_port)


def test_robots_waiting_for_a_frozen_mapper_stop_together_and_up_names_the_killed_mapper(tmp_path):
    up, router_port, url = _start_up(tmp_path, robots=3)
    fleet = f"127.0.0.1:{router_port}"
    try:
        robots = {r: pids_with(f"--id {r} ", fleet) for r in ("r1", "r2", "r3")}
        assert all(len(p) == 1 for p in robots.values()), robots
        [mapper] = pids_with("--db", fleet)
        os.kill(mapper, signal.SIGSTOP)  # frozen: no acknowledgements, SIGINT and SIGTERM stay pending
        time.sleep(4.0)  # every robot publishes a few observations that stay unacknowledged
        sent = time.monotonic()
        up.proc.send_signal(signal.SIGINT)
        assert wait_until(lambda: not any(pids_with(f"--id {r} ", fleet) for r in robots), timeout_s=40)
        robots_took = time.monotonic() - sent
        code = up.proc.wait(timeout=60)
        up_took = time.monotonic() - sent
    finally:
        up.stop(timeout_s=30)
        left = _wait_gone(fleet, timeout_s=5)
        _kill_left(fleet)
    log = up.log_tail(100_000)
    # All three waited for acknowledgements until one shared 10 s deadline, then SIGTERM ended the
    # wait (one after the other they took 10, 20 and 30 s).
    assert 8.0 < robots_took < 20.0, f"robots took {robots_took:.1f} s:\n{log[-3000:]}"
    assert "'r1': 0, 'r2': 0, 'r3': 0" in log, log[-3000:]
    # The frozen mapper: 10 s after SIGINT, 10 s after SIGTERM, then SIGKILL.
    assert code == 1, log[-3000:]
    assert up_took < 50.0, up_took
    assert "mapper did not stop within 10 s of SIGINT and 10 s of SIGTERM: killed (SIGKILL)" in log, log[-3000:]
    assert "stopping took SIGKILL for mapper" in log, log[-3000:]
    assert not left, left
