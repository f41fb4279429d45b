"""SQLite persistence of the map: one WAL database, one transaction per applied batch.

A batch's changed cells, the robots' last applied seq, the run statistics it touched and the map's
update counter are written in the same transaction, so after a crash (even SIGKILL) the database
holds either all of a batch or none of it: on restart the mapper reloads it, treats every seq at or
below the stored one as a duplicate, and so loses nothing it stored and counts nothing twice.

``synchronous=FULL``: each commit is fsynced (its WAL frames) before `MapStore.commit` returns, and
only then does the mapper acknowledge the batch, on which the robots delete it from their outboxes.
With ``NORMAL`` a WAL commit reaches the disk only at the next checkpoint: a power cut (not a
process crash) lost batches already acknowledged, which no robot held any more, and a run whose
stored seqs went back left a gap below everything acknowledged after it. It costs one fsync per
batch: on an ext4 virtual disk, successive commits of 1000 seeded observations (~800 cells) took a
median 7.1 ms against 5.0 ms with ``NORMAL`` (~2 us per observation), and of 70 (the paced ingest
benchmark's batches) 0.6 against 0.3 ms, with a p99 of 2.9 against 10 ms (the commits that ran a
checkpoint; why FULL's are shorter was not analysed). A disk whose fsyncs stall adds its stalls to
every batch, not only to the checkpoints.

Tables: ``meta(key, value)`` (resolution, tile size, prior, update_seq, applied count), ``cells``
(one row per cell; evidence and robots as JSON), ``progress(robot_id, run_id, last_seq, ..., above)``
(``above``: JSON intervals of seqs applied beyond the contiguous ``last_seq``),
``run_groups(run_id, label, speed_bin, state JSON)``, ``runs(run_id, state JSON)``. The map's label
list (the order its ``label`` layer indexes) is ``meta`` row ``labels``, JSON.
"""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path

import pydantic_core

from schemas.map import DriftSettings
from services.mapper.grid import CellState, TerrainGrid
from services.mapper.mapstate import BatchResult, MapState, Progress
from services.mapper.runstats import GroupAccumulator, RunAccumulator
from services.sqlite_file import MAP_APPLICATION_ID, lock_exclusive, open_owned, schema_layout

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cells (
    ix INTEGER NOT NULL, iy INTEGER NOT NULL,
    evidence TEXT NOT NULL, weight REAL NOT NULL, cr_mean REAL NOT NULL, cr_m2 REAL NOT NULL,
    count INTEGER NOT NULL, last_update_unix_s REAL NOT NULL, robots TEXT NOT NULL,
    PRIMARY KEY (ix, iy)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS progress (
    robot_id TEXT NOT NULL, run_id TEXT NOT NULL, last_seq INTEGER NOT NULL, observations INTEGER NOT NULL,
    last_applied_unix_s REAL, above TEXT NOT NULL DEFAULT '[]', PRIMARY KEY (robot_id, run_id)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS run_groups (
    run_id TEXT NOT NULL, label TEXT NOT NULL, speed_bin INTEGER NOT NULL, state TEXT NOT NULL,
    PRIMARY KEY (run_id, label, speed_bin)) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS runs (run_id TEXT PRIMARY KEY, state TEXT NOT NULL) WITHOUT ROWID;
"""


def _json(value) -> str:
    """Compact JSON text of a stored value (pydantic-core's serialiser: several times faster than
    `json.dumps` for the many small dicts of a batch; floats round-trip exactly)."""
    return pydantic_core.to_json(value, inf_nan_mode="constants").decode()


class StoreError(RuntimeError):
    """The database cannot be used with these settings (e.g. another resolution); names the file."""


class MapStore:
    """The database of one map. Not thread-safe: the mapper's single worker owns it. Opening a file
    that is not a map (another program's, a robot's outbox) raises ``ForeignDatabaseError`` and
    leaves it unchanged, and opening one another mapper holds raises ``DatabaseInUseError``
    (`services.sqlite_file`)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._owner = lock_exclusive(self.path)  # one mapper per map file
        try:
            self.db = open_owned(self.path, MAP_APPLICATION_ID, schema_layout(SCHEMA),
                                 added_columns={"progress": frozenset({"above"})})
        except BaseException:
            os.close(self._owner)
            raise
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        self.db.executescript(SCHEMA)
        columns = {row[1] for row in self.db.execute("PRAGMA table_info(progress)")}
        if "above" not in columns:  # a map written before out-of-order seqs were kept
            self.db.execute("ALTER TABLE progress ADD COLUMN above TEXT NOT NULL DEFAULT '[]'")

    def close(self) -> None:
        self.db.close()
        os.close(self._owner)

    def _meta(self) -> dict[str, str]:
        return dict(self.db.execute("SELECT key, value FROM meta"))

    def load(self, resolution_m: float, drift: DriftSettings, *, tile_size_cells: int = 64,
             prior_count: float = 1.0) -> MapState:
        """The stored map, or a new empty one with these settings. A stored map keeps its resolution."""
        meta = self._meta()
        if "resolution_m" in meta and float(meta["resolution_m"]) != resolution_m:
            raise StoreError(f"{self.path}: the map has resolution {meta['resolution_m']} m, not {resolution_m} m")
        if not meta:
            TerrainGrid(resolution_m, tile_size_cells=tile_size_cells, prior_count=prior_count)  # refuses bad settings
            with self.db:
                self.db.execute("BEGIN")
                self.db.executemany("INSERT INTO meta VALUES (?, ?)", [
                    ("resolution_m", repr(resolution_m)), ("tile_size_cells", str(tile_size_cells)),
                    ("prior_count", repr(prior_count)), ("update_seq", "0"), ("observations_applied", "0")])
            meta = self._meta()
        grid = TerrainGrid(float(meta["resolution_m"]), tile_size_cells=int(meta["tile_size_cells"]),
                           prior_count=float(meta["prior_count"]))
        state = MapState(grid, drift)
        state.update_seq = int(meta["update_seq"])
        state.observations_applied = int(meta["observations_applied"])
        # the label list in its own order first: cell layers index into it, so a restart keeps them
        # (a map stored before the list was kept gets its labels from the cells' evidence below)
        grid.note_labels(json.loads(meta.get("labels", "[]")))
        for ix, iy, evidence, weight, cr_mean, cr_m2, count, last, robots in self.db.execute("SELECT * FROM cells"):
            cell = grid.cell(ix, iy)
            cell.evidence = json.loads(evidence)
            cell.weight, cell.cr_mean, cell.cr_m2, cell.count = weight, cr_mean, cr_m2, count
            cell.last_update_unix_s = last
            cell.robots = set(json.loads(robots))
            grid.note_labels(sorted(cell.evidence))
        for robot_id, run_id, last_seq, n, last_applied, above in self.db.execute(
                "SELECT robot_id, run_id, last_seq, observations, last_applied_unix_s, above FROM progress"):
            state.progress[(robot_id, run_id)] = Progress(last_seq, n, last_applied, json.loads(above))
        for run_id, label, sbin, blob in self.db.execute("SELECT * FROM run_groups"):
            state.groups[(run_id, label, sbin)] = GroupAccumulator.from_dict(json.loads(blob))
        for run_id, blob in self.db.execute("SELECT * FROM runs"):
            state.runs[run_id] = RunAccumulator(**json.loads(blob))
        return state

    def commit(self, state: MapState, batch: BatchResult) -> None:
        """Write everything ``batch`` changed in ``state``, in one transaction."""
        if not batch.progress:
            return
        get = state.grid.get
        cells = []
        for ix, iy in batch.cells:
            c: CellState = get(ix, iy)
            cells.append((ix, iy, _json(c.evidence), c.weight, c.cr_mean, c.cr_m2, c.count,
                          c.last_update_unix_s, _json(sorted(c.robots))))
        progress = [(r, run, p.last_seq, p.observations, p.last_applied_unix_s, _json(p.above))
                    for (r, run), p in ((k, state.progress[k]) for k in batch.progress)]
        groups = [(k[0], k[1], k[2], _json(state.groups[k].to_dict())) for k in batch.groups]
        runs = [(run, _json(state.runs[run].to_dict())) for run in batch.runs]
        labels = _json(list(state.grid.labels)) if batch.labels_grew else None
        try:
            self._write(cells, progress, groups, runs, labels, state)
        except sqlite3.Error:
            if self.db.in_transaction:  # a failed COMMIT leaves the transaction open
                self.db.rollback()
            raise

    def reclaim(self) -> None:
        """After a failed commit: fold the WAL into the database and truncate it, if there is room."""
        try:
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.Error:
            pass  # still no room: the next commit fails again and says so

    def _write(self, cells, progress, groups, runs, labels: str | None, state: MapState) -> None:
        with self.db:
            self.db.execute("BEGIN IMMEDIATE")
            self.db.executemany("INSERT OR REPLACE INTO cells VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)", cells)
            self.db.executemany("INSERT OR REPLACE INTO progress (robot_id, run_id, last_seq, observations, "
                                "last_applied_unix_s, above) VALUES (?, ?, ?, ?, ?, ?)", progress)
            self.db.executemany("INSERT OR REPLACE INTO run_groups VALUES (?, ?, ?, ?)", groups)
            self.db.executemany("INSERT OR REPLACE INTO runs VALUES (?, ?)", runs)
            self.db.executemany("UPDATE meta SET value = ? WHERE key = ?", [
                (str(state.update_seq), "update_seq"), (str(state.observations_applied), "observations_applied")])
            if labels is not None:
                self.db.execute("INSERT OR REPLACE INTO meta VALUES ('labels', ?)", (labels,))
