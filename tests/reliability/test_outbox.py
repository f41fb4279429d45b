"""The robot's durable outbox: stored before publishing, pruned only by acknowledgement, kept across
a restart of the robot process; and its publisher, which re-sends only what is stale."""

from __future__ import annotations

import sqlite3
import time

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
        t0 = time.monotonic()
        sender = OutboxPublisher(session, "r1", box, resend_after_s=resend_after_s, tick_s=0.02)
        box.add("run", 1, b"stored, not yet handed over")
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
    """1200 entries wait, 2.4 times RESEND_BATCH, and no acknowledgement comes: re-sends go least
    recently sent first, so each of them goes out within the first ticks and again after
    ``resend_after_s``. Before, every tick took the 500 lowest ids, and the 700 others (newer runs'
    lost observations) were never re-sent."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    count = 1200
    assert count > 2 * RESEND_BATCH
    box = Outbox(tmp_path / "r1.outbox")
    for seq in range(count):
        box.add("run-a" if seq < 600 else "run-b", seq, b"%d" % seq)
    received: list[tuple[float, int]] = []
    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(keys.robot_key("r1", "observation"),
                                         lambda s: received.append((time.monotonic(), int(s.payload.to_bytes()))))
        time.sleep(0.5)
        t0 = time.monotonic()
        sender = OutboxPublisher(session, "r1", box, resend_after_s=1.0, tick_s=0.05)
        time.sleep(1.6)
        sender.close()
        sub.undeclare()
    box.close()
    first = {seq for t, seq in received if t - t0 < 0.8}  # what a previous process left: all due at once
    assert first == set(range(count))
    again = [seq for t, seq in received if t - t0 >= 0.8]
    assert sorted(again) == list(range(count))  # once more each, 1 s after its first re-send


def test_an_outbox_written_before_last_sent_opens_and_its_entries_are_due(tmp_path):
    """An outbox file of the layout before ``last_sent`` (its own application id, the old table) gets
    the column, 0 for every entry, and keeps its entries and acknowledgements."""
    path = tmp_path / "old.outbox"
    with sqlite3.connect(path) as db:
        db.execute(f"PRAGMA application_id = {OUTBOX_APPLICATION_ID}")
        db.executescript("""
            CREATE TABLE outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id TEXT NOT NULL, seq INTEGER NOT NULL,
                                 payload BLOB NOT NULL, UNIQUE (run_id, seq));
            CREATE TABLE acked (run_id TEXT PRIMARY KEY, seq INTEGER NOT NULL);
            INSERT INTO outbox (run_id, seq, payload) VALUES ('run-a', 3, x'01'), ('run-a', 4, x'02');
            INSERT INTO acked VALUES ('run-a', 2);""")
    db.close()
    box = Outbox(path)
    assert [(e.seq, e.payload) for e in box.due(0.0, 10)] == [(3, b"\x01"), (4, b"\x02")]
    assert box.acked_seq("run-a") == 2
    assert box.add("run-a", 5, b"\x03") and not box.add("run-a", 2, b"acked")
    assert [e.seq for e in box.due(0.0, 10)] == [3, 4]  # seq 5 was just stored: sent now, not due
    assert box.ack("run-a", -1, [(4, 5)]) == 2 and [e.seq for e in box.pending()] == [3]
    box.close()
    box = Outbox(path)
    assert [e.seq for e in box.pending()] == [3]
    box.close()
