"""The robot's durable outbox: stored before publishing, pruned only by acknowledgement, kept across
a restart of the robot process; and its publisher, which re-sends only what is stale."""

from __future__ import annotations

import sqlite3
import time

import pytest
import zenoh

from schemas import keys
from services.estimator.outbox import RESEND_BATCH, Outbox, OutboxPublisher
from services.sqlite_file import OUTBOX_APPLICATION_ID
from services.zenoh_config import client_config

from stack import start_router


def test_outbox_keeps_until_acked_and_survives_reopen(tmp_path):
    path = tmp_path / "r1.outbox"
    box = Outbox(path)
    for seq in range(10):
        assert box.add("run-a", seq, b"obs-%d" % seq)
    assert not box.add("run-a", 3, b"again")  # stored once
    box.add("run-b", 0, b"other-run")
    assert box.ack("run-a", 4) == 5
    assert box.ack("run-a", 2) == 0  # an older ack never un-acks
    assert box.acked_seq("run-a") == 4
    assert not box.add("run-a", 4, b"late")  # already acknowledged: not stored again
    box.close()
    box = Outbox(path)  # a robot restart keeps what is unacknowledged, oldest first
    assert [(e.run_id, e.seq) for e in box.pending()] == [("run-a", s) for s in range(5, 10)] + [("run-b", 0)]
    assert box.pending(2)[1].payload == b"obs-6"
    assert len(box) == 6
    box.close()


def test_outbox_bound_drops_oldest_and_counts(tmp_path):
    box = Outbox(tmp_path / "b.outbox", max_entries=5)
    for seq in range(8):
        box.add("run", seq, b"x")
    assert [e.seq for e in box.pending()] == [3, 4, 5, 6, 7]
    assert box.dropped == 3
    box.close()


def test_resends_read_ids_and_only_the_payloads_they_send(tmp_path):
    """What a re-send tick reads: the ids after its cursor, then the payloads of the few it sends,
    of which one acknowledged in between is gone rather than sent again."""
    box = Outbox(tmp_path / "c.outbox")
    for seq in range(6):
        box.add("run", seq, b"obs-%d" % seq)
    ids = box.ids_after(0, 4)
    assert ids == [e.row_id for e in box.pending(4)]
    assert box.ids_after(ids[-1], 100) == [e.row_id for e in box.pending()[4:]]
    box.ack("run", 1)
    assert box.payloads([ids[3], ids[0], ids[2]]) == [b"obs-2", b"obs-3"]  # oldest first, seqs 0-1 acknowledged
    box.close()


def test_publisher_resends_only_stale_observations(service_children, tmp_path, free_port):
    """No acknowledgement ever comes here, so everything pending is re-sent after ``resend_after_s``.
    What a previous process left goes out at the first tick. An observation stored but not yet
    handed to the sender thread (the moment inside `send`, frozen by storing it directly) is fresh:
    counted as stale at once, it went out twice in about 1 of 30 sends of a 5-robot fleet."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    resend_after_s = 1.0
    box = Outbox(tmp_path / "r1.outbox")
    box.add("run", 0, b"left by the previous process")
    received: list[tuple[float, bytes]] = []
    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(keys.robot_key("r1", "observation"),
                                         lambda s: received.append((time.monotonic(), s.payload.to_bytes())))
        time.sleep(0.5)
        sender = OutboxPublisher(session, "r1", box, resend_after_s=resend_after_s, tick_s=0.02)
        box.add("run", 1, b"stored, not yet handed over")
        t0 = time.monotonic()  # after the add's synced commit, which the sender's first tick may wait for
        time.sleep(0.5)
        early = list(received)
        time.sleep(1.2)  # past the one re-send due at ~1.0 s, before the next ones at ~2.0 s
        sender.close()
        sub.undeclare()
    box.close()
    assert [body for _, body in early] == [b"left by the previous process"]
    assert early[0][0] - t0 < 0.3
    late = [(t - t0, body) for t, body in received if body == b"stored, not yet handed over"]
    assert len(late) == 1 and resend_after_s <= late[0][0] < 1.6, late
    assert sender.resent == 3  # the first one went out again with it, 1 s after its first re-send


def test_resends_reach_every_pending_entry_however_many_wait(service_children, tmp_path, free_port):
    """1200 entries wait, 2.4 times RESEND_BATCH, and no acknowledgement comes. Re-sends rotate over
    the whole outbox, paced by a budget of RESEND_BATCH per ``resend_after_s``: each entry goes out
    within (1 + 1200 / RESEND_BATCH) * resend_after_s = 1.7 s, and again within as long after, never
    sooner than ``resend_after_s`` after its last send, and in t seconds at most RESEND_BATCH *
    (1 + t / resend_after_s) re-sends. Before, every tick took the 500 lowest ids, and the 700 others
    (newer runs' lost observations) were never re-sent."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    count, resend_after_s = 1200, 0.5
    assert count > 2 * RESEND_BATCH
    box = Outbox(tmp_path / "r1.outbox")
    for seq in range(count):
        box.add("run-a" if seq < 600 else "run-b", seq, b"%d" % seq)
    received: dict[int, list[float]] = {}
    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(keys.robot_key("r1", "observation"), lambda s: received.setdefault(
            int(s.payload.to_bytes()), []).append(time.monotonic()))
        time.sleep(0.5)
        t0 = time.monotonic()
        sender = OutboxPublisher(session, "r1", box, resend_after_s=resend_after_s, tick_s=0.02)
        time.sleep(3.6)
        sender.close()
        elapsed_s = time.monotonic() - t0
        sub.undeclare()
    box.close()
    rotation_s = (1 + count / RESEND_BATCH) * resend_after_s
    assert sorted(received) == list(range(count))
    assert max(times[0] - t0 for times in received.values()) < rotation_s  # what a previous process left
    assert all(len(times) >= 2 and times[1] - times[0] < rotation_s for times in received.values())
    assert min(b - a for times in received.values() for a, b in zip(times, times[1:])) > resend_after_s - 0.05
    assert sender.resent == sum(map(len, received.values())) <= RESEND_BATCH * (1 + elapsed_s / resend_after_s)


def _outbox_file(path, *, with_last_sent: bool, entries: int = 2) -> None:
    """An outbox file as an older rollmap wrote it: before ``last_sent`` (no such column), or with it
    and its index (commit aec18cf, which stored each entry's send time), holding ``entries`` entries
    of run-a from seq 3 (1 KB each) and run-a acknowledged up to seq 2."""
    column = ", last_sent REAL NOT NULL DEFAULT 0" if with_last_sent else ""
    with sqlite3.connect(path) as db:
        db.execute(f"PRAGMA application_id = {OUTBOX_APPLICATION_ID}")
        db.executescript(f"""
            PRAGMA journal_mode=WAL;
            CREATE TABLE outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id TEXT NOT NULL, seq INTEGER NOT NULL,
                                 payload BLOB NOT NULL{column}, UNIQUE (run_id, seq));
            CREATE TABLE acked (run_id TEXT PRIMARY KEY, seq INTEGER NOT NULL);
            INSERT INTO acked VALUES ('run-a', 2);""")
        if with_last_sent:
            db.execute("CREATE INDEX outbox_last_sent ON outbox (last_sent, id)")
        db.executemany("INSERT INTO outbox (run_id, seq, payload) VALUES ('run-a', ?, ?)",
                       ((seq, b"%04d" % seq + bytes(1020)) for seq in range(3, 3 + entries)))
    db.close()


def _written(path) -> tuple[int, int, int]:
    """What writing to an outbox changes: its file's size and mtime, and its WAL's size."""
    wal = path.with_name(path.name + "-wal")
    return path.stat().st_size, path.stat().st_mtime_ns, wal.stat().st_size if wal.exists() else 0


@pytest.mark.parametrize("with_last_sent", [False, True], ids=["before-last_sent", "with-last_sent"])
def test_outbox_files_of_both_older_layouts_open_and_their_entries_are_resent(
        service_children, tmp_path, free_port, with_last_sent):
    """A file from before ``last_sent`` and one from aec18cf (the column and its index, now unused)
    open unchanged: their entries and acknowledgements are kept, new entries are stored, and what
    they hold goes out at the publisher's first tick (left by a previous process: due at once)."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    path = tmp_path / "old.outbox"
    _outbox_file(path, with_last_sent=with_last_sent)
    box = Outbox(path)
    assert [(e.seq, e.payload[:4]) for e in box.pending()] == [(3, b"0003"), (4, b"0004")]
    assert box.acked_seq("run-a") == 2
    assert box.add("run-a", 5, b"0005") and not box.add("run-a", 2, b"acked")
    received: list[tuple[float, bytes]] = []
    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(keys.robot_key("r1", "observation"),
                                         lambda s: received.append((time.monotonic(), s.payload.to_bytes()[:4])))
        time.sleep(0.5)
        t0 = time.monotonic()
        sender = OutboxPublisher(session, "r1", box, resend_after_s=5.0, tick_s=0.02)
        time.sleep(0.5)
        sender.close()
        sub.undeclare()
    assert sorted(body for _, body in received) == [b"0003", b"0004", b"0005"]
    assert max(t for t, _ in received) - t0 < 0.3
    assert box.ack("run-a", -1, [(4, 5)]) == 2 and [e.seq for e in box.pending()] == [3]
    box.close()
    box = Outbox(path)
    assert [e.seq for e in box.pending()] == [3]
    box.close()


def test_a_backlog_outbox_opens_without_rewriting_its_rows(service_children, tmp_path, free_port):
    """20,000 entries (20 MB) left by aec18cf: the outbox and its publisher start without writing to
    the file (its WAL stays empty). Before, the start made every entry due with an UPDATE of every row,
    which copied the whole outbox into the WAL (52.6 MB at 50,000), so a robot with a backlog on a
    nearly full disk could not start."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    path = tmp_path / "backlog.outbox"
    _outbox_file(path, with_last_sent=True, entries=20_000)
    before = _written(path)
    with zenoh.open(client_config(endpoint)) as session:
        t0 = time.monotonic()
        box = Outbox(path)
        sender = OutboxPublisher(session, "r1", box)
        started_s = time.monotonic() - t0
        assert _written(path) == before and len(box) == 20_000
        sender.close()
    box.close()
    assert started_s < 0.5


def test_resending_writes_nothing_to_the_outbox_while_the_mapper_is_away(service_children, tmp_path, free_port):
    """No acknowledgement comes for 2,000 entries: 1.5 s of re-sends (resend_after_s 0.3 s) leave the
    outbox's file and WAL exactly as they were, since send times live in memory. Before, each tick
    rewrote the 500 rows it re-sent in an fsync'd transaction (88 MB in 12 s with 20,000 pending)."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    path = tmp_path / "r1.outbox"
    box = Outbox(path)
    for seq in range(2000):
        box.add("run", seq, b"%04d" % seq + bytes(1020))
    with zenoh.open(client_config(endpoint)) as session:
        before = _written(path)
        assert before[2] > 2000 * 1024  # the entries are in the WAL: a write would grow it
        sender = OutboxPublisher(session, "r1", box, resend_after_s=0.3, tick_s=0.02)
        time.sleep(1.5)
        sender.close()
        after = _written(path)
    box.close()
    assert after == before
    assert sender.resent >= RESEND_BATCH * (1 + 1.0 / 0.3)  # the budget's rate, 500 + 1667 / s, went out
