"""The robot's durable outbox: every observation is on disk before it is published, and stays there
until the mapper acknowledges it as committed to the map's database.

Why: Zenoh delivers reliably only while a link exists. A ``put`` during a partition or a router
restart does not raise, the data is just gone, and an in-memory cache (Zenoh's advanced publisher)
is lost with the robot process and bounded. With the outbox, what the mapper has not acknowledged is
re-sent, after a partition of any length, a router or mapper restart, a disk-full mapper or a robot
restart; the mapper applies each ``(robot, run, seq)`` once, so re-sending is always safe.

- `Outbox`: the SQLite store (one file per robot): ``add``, ``ack``, ``pending``, ``ids_after`` and
  ``payloads`` (the re-sends' cursor, and what they send), ``acknowledged``. Thread-safe.
  A write it cannot make (disk full, file unwritable) raises `OutboxError`, naming the file.
- `OutboxPublisher`: the Zenoh shell. ``send(run_id, seq, payload)`` stores and hands the payload to
  its own thread, which publishes through `services.mapper.client.observation_publisher` (so the
  robot's control loop never waits on the network), listens to ``rollmap/map/ack/{robot_id}``
  (`ObservationAck`: the seq up to which everything is stored and the stored intervals above it)
  and prunes, and re-sends pending observations when the acknowledgement has not advanced for
  ``resend_after_s`` (a lost observation, a partition, a mapper that was away). Re-sends rotate
  over the whole outbox (a cursor on the row id), so every pending observation gets its turn however
  many others wait, and they are paced (at most `RESEND_BATCH` per ``resend_after_s``). When each
  entry was sent is kept in memory only: re-sending writes nothing to the outbox's disk, and a robot
  with a backlog on a nearly full disk still starts. ``drain(timeout_s)`` waits (bounded) until
  everything is acknowledged, at the end of a mission.

A full outbox drops its oldest entries. The robot gives those up: the mapper acknowledges the
intervals stored above the gap they leave, so the observations after it are still forgotten once
stored, and the drops are counted (``rollmap_robot_observations_dropped_total``).

Its figures (``rollmap_robot_observations_{published,resent,acked,dropped}_total``, ``..._pending``,
per ``robot_id``) are in `services.metrics.REGISTRY`, served by ``rollmap robot --metrics-port``.
"""

from __future__ import annotations

import logging
import os
import queue
import sqlite3
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import zenoh

from schemas import keys
from schemas.base import WireError, decode_json
from schemas.map import ObservationAck
from services.mapper.client import observation_publisher
from services.metrics import REGISTRY
from services.sqlite_file import OUTBOX_APPLICATION_ID, lock_exclusive, open_owned, schema_layout

log = logging.getLogger("rollmap.outbox")

RESEND_AFTER_S = 2.0
"""Pending observations are re-sent when no acknowledgement advanced for this long."""
RESEND_BATCH = 500
"""Re-sends walk at most this many row ids per tick, and send at most this many per ``resend_after_s``."""
MAX_ENTRIES = 500_000
"""Outbox bound (about 1 KB each); beyond it the oldest are dropped, loudly and counted."""

PUBLISHED = REGISTRY.counter("rollmap_robot_observations_published_total",
                             "Observations stored in the outbox and published for the first time")
RESENT = REGISTRY.counter("rollmap_robot_observations_resent_total",
                          "Observations published again because no acknowledgement covered them")
ACKED = REGISTRY.counter("rollmap_robot_observations_acked_total",
                         "Observations the mapper acknowledged as stored (removed from the outbox)")
PENDING = REGISTRY.gauge("rollmap_robot_observations_pending", "Observations in the outbox, not yet acknowledged")
DROPPED = REGISTRY.counter("rollmap_robot_observations_dropped_total",
                           "Observations given up unacknowledged because the outbox was full (oldest first)")
ACKS_REJECTED = REGISTRY.counter("rollmap_robot_acks_rejected_total", "Acknowledgements that could not be decoded")


@dataclass(frozen=True)
class OutboxEntry:
    run_id: str
    seq: int
    payload: bytes
    row_id: int = 0
    """Its place in the outbox (increasing as entries are stored): what the re-sends' cursor follows."""


SCHEMA = """
CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, run_id TEXT NOT NULL, seq INTEGER NOT NULL,
                                   payload BLOB NOT NULL, UNIQUE (run_id, seq));
CREATE TABLE IF NOT EXISTS acked (run_id TEXT PRIMARY KEY, seq INTEGER NOT NULL);
"""


class OutboxError(OSError):
    """The outbox file could not be written (disk full, file unwritable); the message names it."""


class Outbox:
    """Observations not yet acknowledged, in one SQLite file (synchronous=FULL: a power cut keeps them).
    A file that is not an outbox (another program's database, a map) raises ``ForeignDatabaseError``
    and is left unchanged, and one another robot process holds raises ``DatabaseInUseError``
    (`services.sqlite_file`). Opening one writes nothing to it (but the mark on a file written before
    the mark existed). An outbox written by a rollmap that stored each entry's send time has a
    ``last_sent`` column and its index: they stay there unused (its default fills the column)."""

    def __init__(self, path: str | Path, max_entries: int = MAX_ENTRIES) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.max_entries = max_entries
        self.dropped = 0
        self._lock = threading.Lock()
        self._owner = lock_exclusive(self.path)  # one robot process per outbox
        try:
            self._db = open_owned(self.path, OUTBOX_APPLICATION_ID, schema_layout(SCHEMA))
        except BaseException:
            os.close(self._owner)
            raise
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()
            os.close(self._owner)

    def __len__(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0]

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """Hold the lock for a write; a failed one (disk full) rolls back and is an `OutboxError`."""
        with self._lock:
            try:
                yield
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    self._db.rollback()
                raise OutboxError(f"outbox {self.path}: {exc}") from exc

    def add(self, run_id: str, seq: int, payload: bytes) -> int | None:
        """Store one observation (durably, before it is published); its row id, None if already
        acknowledged or stored."""
        with self._writing():
            row = self._db.execute("SELECT seq FROM acked WHERE run_id = ?", (run_id,)).fetchone()
            if row is not None and seq <= row[0]:
                return None
            cursor = self._db.execute("INSERT OR IGNORE INTO outbox (run_id, seq, payload) VALUES (?, ?, ?)",
                                      (run_id, seq, bytes(payload)))
            added = cursor.lastrowid if cursor.rowcount == 1 else None
            excess = self._db.execute("SELECT COUNT(*) FROM outbox").fetchone()[0] - self.max_entries
            if excess > 0:
                self._db.execute("DELETE FROM outbox WHERE id IN (SELECT id FROM outbox ORDER BY id LIMIT ?)",
                                 (excess,))
                self.dropped += excess
                log.error("outbox %s full (%d entries): dropped the %d oldest unacknowledged observations "
                          "(given up: the mapper never gets them)", self.path, self.max_entries, excess)
            return added

    def ack(self, run_id: str, acked_seq: int, above: Sequence[tuple[int, int]] = ()) -> int:
        """The mapper stored every seq <= ``acked_seq`` of ``run_id`` (-1: none) and every one in the
        ``above`` intervals ``[lo, hi]``: forget them; returns how many. Only ``acked_seq`` is kept
        (`add` refuses what it covers): a seq in an interval that is stored again is acknowledged
        again as a duplicate. The run is recorded even when ``acked_seq`` is -1 (its seq 0 given up
        by a full outbox): the mapper knows it, so a new run must not take its id (`acknowledged`)."""
        with self._writing(), self._db:
            self._db.execute("BEGIN IMMEDIATE")
            self._db.execute("INSERT INTO acked VALUES (?, ?) ON CONFLICT (run_id) DO UPDATE SET seq = "
                             "MAX(seq, excluded.seq)", (run_id, acked_seq))
            removed = self._db.execute("DELETE FROM outbox WHERE run_id = ? AND seq <= ?", (run_id, acked_seq)).rowcount
            for lo, hi in above:
                removed += self._db.execute("DELETE FROM outbox WHERE run_id = ? AND seq BETWEEN ? AND ?",
                                            (run_id, lo, hi)).rowcount
            return removed

    def acked_seq(self, run_id: str) -> int:
        """The highest acknowledged seq of ``run_id`` (-1: none)."""
        with self._lock:
            row = self._db.execute("SELECT seq FROM acked WHERE run_id = ?", (run_id,)).fetchone()
            return -1 if row is None else row[0]

    def acknowledged(self, run_id: str) -> bool:
        """Whether any acknowledgement of ``run_id`` arrived (perhaps only of intervals above a gap)."""
        with self._lock:
            return self._db.execute("SELECT 1 FROM acked WHERE run_id = ?", (run_id,)).fetchone() is not None

    def last_row_id(self) -> int:
        """The row id of the newest pending entry (0: none)."""
        with self._lock:
            return self._db.execute("SELECT COALESCE(MAX(id), 0) FROM outbox").fetchone()[0]

    def pending_runs(self) -> dict[str, tuple[int, int, int]]:
        """Per run with unacknowledged observations: (how many, first seq, last seq)."""
        with self._lock:
            rows = self._db.execute("SELECT run_id, COUNT(*), MIN(seq), MAX(seq) FROM outbox GROUP BY run_id "
                                    "ORDER BY MIN(id)").fetchall()
        return {run: (n, first, last) for run, n, first, last in rows}

    def pending(self, limit: int | None = None) -> list[OutboxEntry]:
        """Unacknowledged observations, oldest first."""
        return self.after(0, -1 if limit is None else limit)

    def after(self, row_id: int, limit: int) -> list[OutboxEntry]:
        """At most ``limit`` (-1: all) unacknowledged observations stored after row ``row_id``, oldest
        first: one read of the primary key's order, however large the outbox."""
        with self._lock:
            rows = self._db.execute("SELECT id, run_id, seq, payload FROM outbox WHERE id > ? ORDER BY id LIMIT ?",
                                    (row_id, limit)).fetchall()
        return [OutboxEntry(run, seq, payload, row) for row, run, seq, payload in rows]

    def ids_after(self, row_id: int, limit: int) -> list[int]:
        """The row ids of `after`, without their payloads: what the re-sends walk, reading the payloads
        only of the few entries they send (`payloads`)."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM outbox WHERE id > ? ORDER BY id LIMIT ?", (row_id, limit))
            return [row for (row,) in rows]

    def payloads(self, row_ids: Sequence[int]) -> list[bytes]:
        """The payloads of those of ``row_ids`` still pending (one acknowledged meanwhile is gone), in
        row id order."""
        with self._lock:
            marks = ",".join("?" * len(row_ids))  # at most RESEND_BATCH: far below SQLite's 32,766 variables
            rows = self._db.execute(f"SELECT payload FROM outbox WHERE id IN ({marks}) ORDER BY id", tuple(row_ids))
            return [payload for (payload,) in rows]


class OutboxPublisher:
    """Publishes a robot's observations from its `Outbox` until the mapper acknowledges them.

    Re-sends (only while no acknowledgement advanced for ``resend_after_s``) walk the outbox in row
    id order from a cursor, up to `RESEND_BATCH` row ids a tick, wrapping to the start at its end,
    and send again those this process sent ``resend_after_s`` ago or longer. They are paced by a
    budget that starts at `RESEND_BATCH` and refills at `RESEND_BATCH` per ``resend_after_s``: in
    any t seconds at most RESEND_BATCH * (1 + t / resend_after_s) re-sends (250/s with the
    defaults, as when every tick took the oldest 500), and with P entries pending each is re-sent
    within about (1 + P / RESEND_BATCH) * resend_after_s of its last send (the rotation's length).
    Before, each tick took the 500 oldest, and newer lost ones behind 500 stuck entries never went
    out again; then the send times were stored, and a partition rewrote 500 rows a tick (88 MB in
    12 s with 20,000 pending) and the start an UPDATE of every row (a robot with a backlog on a
    nearly full disk could not start); then each tick read 500 payloads to send the budget's 62
    (about 2 MB/s of reads through a partition). Now it reads the row ids, and the payloads only of
    those it sends: with 20,000 pending of 1 KB, 1.0-1.3 ms a tick against 3.6-4.0 ms."""

    def __init__(self, session: zenoh.Session, robot_id: str, outbox: Outbox, *,
                 resend_after_s: float = RESEND_AFTER_S, tick_s: float = 0.25) -> None:
        self.robot_id = keys.check_robot_id(robot_id)
        self.outbox = outbox
        self.resend_after_s = resend_after_s
        self.tick_s = tick_s
        self.sent = 0
        self.resent = 0
        self.acks = 0
        self.rejected_acks = 0
        self._fresh: queue.SimpleQueue[OutboxEntry | None] = queue.SimpleQueue()
        self._sent_at: OrderedDict[int, float] = OrderedDict()
        """Row id -> when this process last published it (monotonic s), oldest first. Only the last
        ``resend_after_s`` of sends: an older one is stale anyway, so it is forgotten."""
        self._seen_id = outbox.last_row_id()
        """Every entry up to this row id was left by a previous process (due at once: its clock is
        not ours), sent by this one or seen pending by the re-sends, so one of them missing from
        ``_sent_at`` is stale. An entry above it is stored by `send` but not yet handed to the sender
        thread: it counts from when the re-sends first see it (counted as stale, it went out twice)."""
        self._cursor = 0  # the row id the next re-sends continue after
        self._budget = float(RESEND_BATCH)
        self._budget_at_s = time.monotonic()
        self._ack_advanced_s = float("-inf")  # what a previous process left pending goes out at the first tick
        self._publisher = observation_publisher(session, robot_id)
        self._ack_sub = session.declare_subscriber(keys.ack_key(robot_id), self._on_ack)
        self._thread = threading.Thread(target=self._run, name=f"outbox-{robot_id}", daemon=True)
        self._thread.start()

    def send(self, run_id: str, seq: int, payload: bytes) -> None:
        """Store ``payload`` (a `TerrainObservation` JSON) durably, then publish it from the sender thread.
        Raises `OutboxError` when it cannot be stored."""
        dropped = self.outbox.dropped
        row_id = self.outbox.add(run_id, seq, payload)
        if self.outbox.dropped > dropped:
            DROPPED.inc(self.outbox.dropped - dropped, robot_id=self.robot_id)
        if row_id is not None:
            self._fresh.put(OutboxEntry(run_id, seq, bytes(payload), row_id))

    def drain(self, timeout_s: float, abort: threading.Event | None = None) -> int:
        """Wait until the outbox is empty (everything acknowledged), ``timeout_s`` passes or ``abort``
        is set; returns how many observations are still pending (they stay for the next start)."""
        abort = abort or threading.Event()
        deadline = time.monotonic() + timeout_s
        pending = len(self.outbox)
        while pending and time.monotonic() < deadline and not abort.wait(0.1):
            pending = len(self.outbox)
        return pending

    def close(self) -> None:
        """Stop publishing; what is unacknowledged stays in the outbox for the next start."""
        self._fresh.put(None)
        self._thread.join(timeout=30)
        self._ack_sub.undeclare()
        self._publisher.undeclare()

    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            ack = decode_json(ObservationAck, sample.payload.to_bytes())
            if ack.robot_id != self.robot_id:
                raise WireError("robot_mismatch", f"ack for {ack.robot_id!r} on {sample.key_expr}", "robot_id")
        except WireError as exc:
            self.rejected_acks += 1
            ACKS_REJECTED.inc(robot_id=self.robot_id)
            log.warning("ignored acknowledgement: %s", exc)
            return
        self.acks += 1
        try:
            removed = self.outbox.ack(ack.run_id, ack.acked_seq, ack.above)
        except OutboxError as exc:  # the mapper acknowledges again; a full disk must not kill Zenoh's thread
            log.error("acknowledgement of run %s not recorded: %s", ack.run_id, exc)
            return
        if removed:
            self._ack_advanced_s = time.monotonic()
            ACKED.inc(removed, robot_id=self.robot_id)
            PENDING.set(len(self.outbox), robot_id=self.robot_id)

    def _mark_sent(self, row_id: int, at_s: float) -> None:
        self._sent_at[row_id] = at_s
        self._sent_at.move_to_end(row_id)
        self._seen_id = max(self._seen_id, row_id)

    def _run(self) -> None:
        stopping = False
        while not stopping:
            try:
                entry = self._fresh.get(timeout=self.tick_s)
                while entry is not None:
                    self._publisher.put(entry.payload)
                    self._mark_sent(entry.row_id, time.monotonic())
                    self.sent += 1
                    PUBLISHED.inc(robot_id=self.robot_id)
                    entry = self._fresh.get_nowait()
                stopping = True
            except queue.Empty:
                pass
            self._resend_stale()
            PENDING.set(len(self.outbox), robot_id=self.robot_id)

    def _resend_stale(self) -> None:
        """Re-send, within the budget, the stale entries of the next `RESEND_BATCH` after the cursor."""
        now = time.monotonic()
        self._budget = min(float(RESEND_BATCH),
                           self._budget + (now - self._budget_at_s) * RESEND_BATCH / self.resend_after_s)
        self._budget_at_s = now
        while self._sent_at and next(iter(self._sent_at.values())) <= now - self.resend_after_s:
            self._sent_at.popitem(last=False)
        if now - self._ack_advanced_s < self.resend_after_s or self._budget < 1:
            return
        row_ids = self.outbox.ids_after(self._cursor, RESEND_BATCH)
        due: list[int] = []
        for row_id in row_ids:
            if len(due) >= int(self._budget):
                break
            self._cursor = row_id
            if row_id in self._sent_at:
                continue  # sent within resend_after_s
            if row_id <= self._seen_id:  # above it: not handed to the sender thread yet, fresh
                due.append(row_id)
            self._mark_sent(row_id, now)
        else:
            if len(row_ids) < RESEND_BATCH:
                self._cursor = 0  # the end of the outbox: the next ones start again at its oldest
        payloads = self.outbox.payloads(due) if due else []
        for payload in payloads:
            self._publisher.put(payload)
        resent = len(payloads)
        self._budget -= resent
        if resent:
            self.resent += resent
            RESENT.inc(resent, robot_id=self.robot_id)
