"""Open a SQLite file as one kind of rollmap database, and refuse any other file before changing it.

The mapper's map and a robot's outbox are SQLite files named on the command line, so a wrong path
can name another program's database, or the other kind of rollmap file. Opening such a file as
ours used to add our tables to it (and switch it to WAL), and a later query then failed on a
table of the same name with other columns. SQLite's header field ``application_id`` now marks a
file as one kind of rollmap database. A file without the mark is adopted only if it is empty, or
holds nothing but this kind's own tables with their own columns (a file written before the mark
existed); anything else raises `ForeignDatabaseError`, naming the file and what it holds, and the
file is left exactly as it was.

A map or an outbox has one writer: two mappers on one map each write their own in-memory state over
the other's (the stored count of applied observations stopped matching the stored progress, and a
second fleet's observations were marked applied while their cells were overwritten), and two robots
on one outbox acknowledge each other's entries. `lock_exclusive` makes the second opener fail at
once with `DatabaseInUseError` instead: an ``flock`` on the database file, which SQLite's own
(``fcntl``) locks do not see, held until the owner closes it or its process ends, even by SIGKILL.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
from collections.abc import Mapping
from pathlib import Path

MAP_APPLICATION_ID = 0x524D4150
"""``application_id`` of a mapper's map database ("RMAP")."""
OUTBOX_APPLICATION_ID = 0x524D4F42
"""``application_id`` of a robot's outbox database ("RMOB")."""
KNOWN_KINDS = {MAP_APPLICATION_ID: "rollmap map", OUTBOX_APPLICATION_ID: "rollmap robot outbox"}


class ForeignDatabaseError(sqlite3.DatabaseError):
    """The file is a SQLite database of something else; the message names the file and its contents."""


class DatabaseInUseError(sqlite3.OperationalError):
    """Another process (or another owner in this one) holds the file; the message names it."""


def lock_exclusive(path: str | Path) -> int:
    """An open descriptor of ``path`` (created empty if missing: an empty file is a new SQLite
    database) holding an exclusive ``flock`` on it; the caller closes it to release the file.
    Raises `DatabaseInUseError` when another owner holds it, and ``sqlite3.OperationalError``
    naming the file when it cannot be opened at all (a directory, no permission)."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise sqlite3.OperationalError(f"{path}: cannot open: {exc.strerror}") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise DatabaseInUseError(f"{path}: in use by another rollmap process (one file, one mapper or robot); "
                                 "refusing to open it") from None
    return fd


def _layout(db: sqlite3.Connection) -> dict[str, frozenset[str]]:
    """Columns of every table of ``db`` except SQLite's own."""
    names = [row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table' "
                                          "AND name NOT LIKE 'sqlite_%' ORDER BY name")]
    return {name: frozenset(row[1] for row in db.execute(f'PRAGMA table_info("{name}")')) for name in names}


def schema_layout(schema_sql: str) -> dict[str, frozenset[str]]:
    """The tables and columns that ``schema_sql`` creates (built in memory, so no column list is
    written twice)."""
    with sqlite3.connect(":memory:") as db:
        db.executescript(schema_sql)
        return _layout(db)


def open_owned(path: str | Path, application_id: int, layout: Mapping[str, frozenset[str]],
               *, added_columns: Mapping[str, frozenset[str]] | None = None) -> sqlite3.Connection:
    """A connection (autocommit, usable from any thread) to ``path`` as the database kind
    ``application_id`` whose tables are ``layout``; ``added_columns`` are columns that files of
    this kind written by an older rollmap may lack (their owner adds them). Creates the file if it
    does not exist. Raises `ForeignDatabaseError` for a file of another kind, and
    ``sqlite3.DatabaseError`` for one that is not SQLite at all, without changing it."""
    kind = KNOWN_KINDS[application_id]
    db = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    try:
        (found_id,) = db.execute("PRAGMA application_id").fetchone()
        if found_id == application_id:
            return db
        present = _layout(db)
        if found_id != 0:
            what = KNOWN_KINDS.get(found_id, f"application id {found_id:#x}")
            raise ForeignDatabaseError(f"{path}: a {what} database, not a {kind} one; refusing to change it")
        added = added_columns or {}
        strange = sorted(name for name, columns in present.items()
                         if name not in layout or not layout[name] - added.get(name, frozenset()) <= columns <= layout[name])
        if strange:
            raise ForeignDatabaseError(f"{path}: not a {kind} database (its tables {', '.join(strange)} are not a "
                                       f"{kind}'s); refusing to change it")
        db.execute(f"PRAGMA application_id = {application_id}")
        return db
    except BaseException:
        db.close()
        raise
