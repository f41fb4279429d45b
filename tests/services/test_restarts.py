"""The restart policy of ``rollmap up`` (`rollmap.restarts`): the backoff's numbers with an explicit
clock, and `Restarter` over real child processes that exit on their own."""

from __future__ import annotations

import logging
import sys
import threading
import time

import pytest

from rollmap.commands.up import _given_up, _report_exit, wants_restart
from rollmap.restarts import Backoff, Exit, Restarter
from rollmap.supervisor import Child, wait_until


def test_backoff_doubles_for_quick_exits_gives_up_at_the_fifth_and_starts_over_after_a_stable_run():
    backoff = Backoff(first_delay_s=0.5, max_delay_s=8.0, stable_s=10.0, max_quick_exits=5)
    assert [backoff.after_exit(1.0) for _ in range(4)] == [1.0, 2.0, 4.0, 8.0]
    assert backoff.after_exit(9.9) is None  # the fifth exit in a row within 10 s of its start
    again = Backoff(first_delay_s=0.5, max_delay_s=3.0, stable_s=10.0, max_quick_exits=5)
    assert [again.after_exit(0.2) for _ in range(3)] == [1.0, 2.0, 3.0]  # capped at max_delay_s
    assert again.after_exit(10.0) == 0.5 and again.quick_exits == 0  # it had run long enough
    assert again.after_exit(0.2) == 1.0


def _exiting(tmp_path, name: str, code: int) -> Child:
    """A real child process that exits with ``code`` at once."""
    return Child(name, [sys.executable, "-c", f"print('{name} up'); raise SystemExit({code})"],
                 tmp_path / f"{name}.log").start()


def _check_until(restarter: Restarter, children: dict, n_exits: int, timeout_s: float = 20.0) -> list[Exit]:
    """Every `Exit` that ``restarter`` reports until it has reported ``n_exits``."""
    seen: list[Exit] = []
    wait_until(lambda: seen.extend(restarter.check(children, time.monotonic())) or len(seen) >= n_exits,
               timeout_s=timeout_s, every_s=0.02)
    assert len(seen) >= n_exits, seen
    return seen


def test_restarter_starts_crashing_children_again_until_it_gives_up_and_leaves_finished_ones_down(tmp_path):
    children = {"mapper": _exiting(tmp_path, "mapper", 3), "r1": _exiting(tmp_path, "r1", 0),
                "r2": _exiting(tmp_path, "r2", 2), "r3": _exiting(tmp_path, "r3", 1)}
    restarter = Restarter(wants_restart, lambda: Backoff(first_delay_s=0.01, max_delay_s=0.04, max_quick_exits=4))
    exits = _check_until(restarter, children, n_exits=10)
    for name in ("mapper", "r3"):  # a service whatever its exit, a robot that failed
        crashes = [e for e in exits if e.name == name]
        assert [e.restart_in_s for e in crashes] == [0.02, 0.04, 0.04, None], name
        assert crashes[-1].gave_up and crashes[-1].quick_exits == 4 and not any(e.gave_up for e in crashes[:-1])
        assert {e.code for e in crashes} == {children[name].proc.returncode}
        # Its log holds every start: the same file, appended to.
        assert children[name].log_path.read_text().count(f"{name} up") == 4
    assert restarter.restarts == {"mapper": 3, "r3": 3} and restarter.waiting == []
    # A robot that finished its mission (0) or exited on its configuration (2) is reported once, not restarted.
    for name in ("r1", "r2"):
        (ended,) = [e for e in exits if e.name == name]
        assert ended.restart_in_s is None and not ended.gave_up and ended.quick_exits == 0
    assert restarter.check(children, float("inf")) == []


def test_a_due_child_is_not_started_once_the_stop_is_set(tmp_path):
    children = {"api": _exiting(tmp_path, "api", 1)}
    children["api"].proc.wait()
    restarter = Restarter(wants_restart)
    (ended,) = restarter.check(children, time.monotonic())
    assert ended.restart_in_s == 1.0 and restarter.waiting == ["api"]
    stop = threading.Event()
    stop.set()
    assert restarter.check(children, float("inf"), stop) == [] and restarter.waiting == ["api"]
    assert restarter.restarts == {} and not children["api"].running


def test_the_policy_and_restarting_a_running_child_is_refused(tmp_path):
    assert wants_restart("r1", 1) and wants_restart("r1", -9)
    assert not wants_restart("r1", 0) and not wants_restart("r1", 2)
    assert all(wants_restart(name, code) for name in ("router", "mapper", "api") for code in (0, 1, 2, -9))
    sleeper = Child("r1", [sys.executable, "-c", "import time; time.sleep(30)"], tmp_path / "r1.log").start()
    try:
        with pytest.raises(RuntimeError, match="r1 still runs"):
            sleeper.restart()
    finally:
        sleeper.stop(timeout_s=5)


def test_a_service_given_up_on_is_to_stop_the_fleet_and_a_robot_given_up_on_is_logged(tmp_path, caplog):
    child = _exiting(tmp_path, "mapper", 2)
    child.proc.wait()
    log = logging.getLogger("test.up")
    mapper = Exit("mapper", 2, 0.3, None, gave_up=True, quick_exits=5, stable_s=10.0)
    assert not _report_exit(log, mapper, child)
    assert _given_up(mapper) == ("mapper exited 5 times in a row, each within 10 s of its start (last exit code 2); "
                                 "not starting it again")
    with caplog.at_level(logging.INFO, logger="test.up"):
        assert _report_exit(log, Exit("r1", -9, 42.0, 0.5, stable_s=10.0), child)
        assert _report_exit(log, Exit("r1", 1, 0.3, None, gave_up=True, quick_exits=5, stable_s=10.0), child)
        assert _report_exit(log, Exit("r2", 0, 60.0, None, stable_s=10.0), child)
    assert "r1 exited with code -9 after 42.0 s; starting it again in 0.5 s. Its log ends:\nmapper up" in caplog.text
    assert "r1 exited 5 times in a row, each within 10 s of its start (last exit code 1)" in caplog.text
    assert "robot r2 finished its mission" in caplog.text
