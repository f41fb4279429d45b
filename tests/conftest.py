"""Fixtures shared by every test folder.

- ``free_port``: a TCP port on 127.0.0.1 that nothing listens on.
- ``service_children``: the supervised child processes of one test, stopped in reverse order when
  it ends, with their logs printed when the test failed.
- ``parse_error``: the message with which the ``rollmap`` argument parser refuses a command line.
- Every test leaves the root logger as it found it (`_root_logger_restored`).
"""

from __future__ import annotations

import logging

import pytest

from rollmap.supervisor import Child, free_tcp_port


@pytest.fixture(autouse=True)
def _root_logger_restored():
    """Removes the rollmap log handlers a test added and restores the root level. A ``rollmap`` command
    run in-process routes the root logger to the test's ``sys.stderr``, which pytest closes when the
    test ends. Every later log line, httpx's included, then printed a ``--- Logging error ---``
    traceback into the CI log."""
    root = logging.getLogger()
    before, level = set(root.handlers), root.level
    yield
    for handler in list(root.handlers):
        if getattr(handler, "_rollmap", False) and handler not in before:
            root.removeHandler(handler)
    root.setLevel(level)


@pytest.fixture
def free_port() -> int:
    return free_tcp_port()


@pytest.fixture
def service_children(request):
    """The Child processes started in one test, stopped in reverse order when it ends."""
    children: list[Child] = []
    yield children
    failed = getattr(request.node, "rep_call", None) is not None and request.node.rep_call.failed
    for child in reversed(children):
        child.stop(timeout_s=10.0)
        if failed:
            print(f"----- log of {child.name} -----\n{child.log_tail(6000)}")


@pytest.fixture
def parse_error(capsys):
    """``parse_error(argv)``: ``rollmap argv`` is refused while parsing (exit 2); its stderr."""
    from rollmap.cli import main

    def refused(argv: list[str]) -> str:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        return capsys.readouterr().err

    return refused


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)
