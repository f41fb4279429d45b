"""The mapper's disk fills up mid-run (a real ENOSPC: its database lives on a 16 MiB tmpfs (room for SQLite's WAL) the test
mounts, then fills with a filler file). The mapper must say so loudly, stay up, stop acknowledging
what it could not commit, keep everything it had stored, and catch up from the robots' outboxes once
space is back. The robot's disk fills too: `rollmap robot` stops with one line naming its outbox and
an error status, and one with a backlog on a nearly full disk still starts and re-sends it."""

from __future__ import annotations

import errno
import os
import sqlite3
import subprocess
import time

import pytest
import zenoh

from rollmap.supervisor import rollmap_command
from schemas import keys
from schemas.robot import RobotStatus
from services.estimator.outbox import Outbox
from services.mapper.client import query_json
from services.mapper.synthetic import seeded_drive
from services.zenoh_config import client_config

from stack import robot_child, robot_result, start_mapper, start_router
from mapcompare import assert_same_map, reference_cells, stored_cells, stored_progress


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs: {done.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def _fill(disk) -> None:
    """Write zeros until the tmpfs says ENOSPC. Unbuffered, so a short last write leaves nothing
    behind in a buffer for close() to flush (that flush would raise ENOSPC out of the with block)."""
    with open(disk / "filler", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError as error:
            if error.errno != errno.ENOSPC:
                raise


def test_disk_full_stops_acks_keeps_stored_and_recovers(service_children, tmp_path, free_port, small_disk):
    _, endpoint = start_router(service_children, tmp_path, free_port)
    db = small_disk / "map.sqlite"
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    count = 400
    robot = robot_child(tmp_path, endpoint, "df", count, 40.0, seed=5).start()
    service_children.append(robot)
    robot.wait_log("sent 50")
    with zenoh.open(client_config(endpoint)) as session:
        _fill(small_disk)
        deadline = time.monotonic() + 30
        stats = query_json(session, keys.Q_STATS)[1]
        while stats["store_error"] is None and time.monotonic() < deadline:
            time.sleep(0.2)
            stats = query_json(session, keys.Q_STATS)[1]
        assert stats["store_error"] and "full" in stats["store_error"], stats
        assert stats["store_failures"] >= 1
        time.sleep(2.0)
        stuck = query_json(session, keys.Q_STATS)[1]
        stored = stored_progress(db)[("df", "df-run")]
        # what the mapper says it holds is exactly what is stored: nothing acknowledged beyond it
        assert stuck["robots"][0]["last_seq"]["df-run"] == stored[0] < count - 1
        assert mapper.running
        assert "MAP NOT STORED" in mapper.log_tail(200_000)
        (small_disk / "filler").unlink()
        summary = robot_result(robot, 90)
        assert summary["pending"] == 0, summary
        final = query_json(session, keys.Q_STATS)[1]
    assert final["store_error"] is None and final["observations_applied"] == count
    mapper.stop()
    assert stored_progress(db) == {("df", "df-run"): (count - 1, count, [])}
    assert_same_map(stored_cells(db), reference_cells(seeded_drive("df", "df-run", count, 5)))


def _robot_errors(done: subprocess.CompletedProcess) -> list[str]:
    """The robot's own error lines: on stderr, among its log lines."""
    return [line for line in done.stderr.splitlines() if line.startswith("rollmap robot: ")]


def _robot_until_its_disk_is_full(endpoint: str, small_disk, outbox) -> tuple[subprocess.CompletedProcess,
                                                                               list[RobotStatus], set[bytes]]:
    """Leave 200 KB free on ``small_disk`` and run `rollmap robot` r1 (a 600 s sim, unpaced) on
    ``outbox`` there: its result, the statuses it published and the distinct observations it
    published that end in 900 zero bytes (an earlier run's, see the backlog test)."""
    _fill(small_disk)
    filler = small_disk / "filler"
    os.truncate(filler, filler.stat().st_size - 200 * 1024)
    statuses: list[RobotStatus] = []
    backlog: set[bytes] = set()

    def observed(sample: zenoh.Sample) -> None:
        body = sample.payload.to_bytes()
        if body.endswith(bytes(900)):
            backlog.add(body)

    with zenoh.open(client_config(endpoint)) as session:
        status_sub = session.declare_subscriber(keys.robot_key("r1", "status"), lambda s: statuses.append(
            RobotStatus.model_validate_json(s.payload.to_bytes())))
        observation_sub = session.declare_subscriber(keys.robot_key("r1", "observation"), observed)
        time.sleep(0.5)
        done = subprocess.run(rollmap_command("robot", "--id", "r1", "--source", "sim", "--seed", "3", "--duration",
                                              "600", "--time-scale", "0", "--outbox", str(outbox), "--connect",
                                              endpoint, "--drain-timeout", "1"),
                              capture_output=True, text=True, timeout=120)
        time.sleep(0.5)
        status_sub.undeclare()
        observation_sub.undeclare()
    return done, statuses, backlog


def test_a_full_disk_under_the_robots_outbox_is_one_line_naming_it_and_an_error_status(
        service_children, tmp_path, free_port, small_disk):
    """`rollmap robot` whose outbox's disk fills mid-run (200 KB left after the filler) stops with
    exit 2 and one line naming the outbox and SQLite's reason, and says so on its status key, instead
    of a traceback that named no file."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    outbox = small_disk / "r1.sqlite"
    done, statuses, _ = _robot_until_its_disk_is_full(endpoint, small_disk, outbox)
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stdout + done.stderr
    assert _robot_errors(done) == [f"rollmap robot: outbox {outbox}: database or disk is full"]
    assert statuses[-1].state == "error" and statuses[-1].detail == f"outbox {outbox}: database or disk is full"
    assert statuses[-1].observations_published >= 1  # it filled mid-run, not at the start


def test_a_robot_with_a_backlog_on_a_nearly_full_disk_starts_resends_it_and_reports_the_full_disk(
        service_children, tmp_path, free_port, small_disk):
    """6,000 unacknowledged observations (6 MB) of an earlier run in the outbox, 200 KB free. The robot
    starts (its status says so), re-sends the backlog, and when its new observations fill the disk it
    stops with exit 2, one line naming the outbox and an error status. Before, the start rewrote every
    row (6 MB into the WAL) and failed before its run, with exit 2 and no status at all."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    outbox = small_disk / "r1.sqlite"
    Outbox(outbox).close()
    with sqlite3.connect(outbox) as db:
        db.executemany("INSERT INTO outbox (run_id, seq, payload) VALUES ('old-run', ?, ?)",
                       ((seq, b'{"seq": %d}' % seq + bytes(900)) for seq in range(6000)))
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    done, statuses, backlog = _robot_until_its_disk_is_full(endpoint, small_disk, outbox)
    assert done.returncode == 2, done.stderr[-3000:]
    assert _robot_errors(done) == [f"rollmap robot: outbox {outbox}: database or disk is full"]
    assert statuses[0].state == "starting"
    assert statuses[-1].state == "error" and statuses[-1].detail == f"outbox {outbox}: database or disk is full"
    assert len(backlog) >= 500  # at least the first tick's RESEND_BATCH of the backlog went out again
