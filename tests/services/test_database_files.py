"""The map and the outbox open only their own SQLite files: another program's database, the other
kind of rollmap file, a file that is not SQLite and impossible settings are refused with the file
named, and the file is left byte for byte as it was. Real SQLite files; the mapper's CLI runs
against a real router on 127.0.0.1."""

from __future__ import annotations

import hashlib
import sqlite3
import subprocess
from pathlib import Path

import pytest

from rollmap.supervisor import rollmap_command
from schemas.map import DriftSettings
from services.estimator.outbox import Outbox
from services.mapper.store import MapStore
from services.mapper.synthetic import synthetic_observation
from services.sqlite_file import DatabaseInUseError, ForeignDatabaseError

DRIFT = DriftSettings(reference_distance_m=200.0, max_distance_m=1000.0)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _foreign(path: Path) -> Path:
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE users (name TEXT)")
        db.execute("INSERT INTO users VALUES ('ada')")
    return path


def _map_with_one_observation(path: Path) -> Path:
    store = MapStore(path)
    state = store.load(0.25, DRIFT)
    store.commit(state, state.apply_batch([synthetic_observation("r1", "run-a", 0, [(0.1, 0.1)], label="sand", cr=0.1)], 1.0))
    store.close()
    return path


def _outbox_with_one_entry(path: Path) -> Path:
    outbox = Outbox(path)
    outbox.add("run-a", 0, b"{}")
    outbox.close()
    return path


@pytest.mark.parametrize("opener", [MapStore, Outbox], ids=["map", "outbox"])
def test_another_programs_database_is_refused_and_left_unchanged(tmp_path: Path, opener):
    path = _foreign(tmp_path / "users.sqlite")
    before = _digest(path)
    with pytest.raises(ForeignDatabaseError) as exc:
        opener(path)
    assert str(path) in str(exc.value) and "users" in str(exc.value)
    assert _digest(path) == before and not Path(f"{path}-wal").exists()


def test_a_map_is_no_outbox_and_an_outbox_no_map(tmp_path: Path):
    map_path = _map_with_one_observation(tmp_path / "map.sqlite")
    outbox_path = _outbox_with_one_entry(tmp_path / "outbox.sqlite")
    digests = {p: _digest(p) for p in (map_path, outbox_path)}
    with pytest.raises(ForeignDatabaseError, match="a rollmap map database, not a rollmap robot outbox one"):
        Outbox(map_path)
    with pytest.raises(ForeignDatabaseError, match="a rollmap robot outbox database, not a rollmap map one"):
        MapStore(outbox_path)
    assert {p: _digest(p) for p in digests} == digests
    reopened = Outbox(outbox_path)
    assert [e.seq for e in reopened.pending()] == [0]
    reopened.close()


def test_an_outbox_table_with_other_columns_is_refused(tmp_path: Path):
    path = tmp_path / "odd.sqlite"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE outbox (id INTEGER PRIMARY KEY, body BLOB)")
    with pytest.raises(ForeignDatabaseError, match="its tables outbox are not"):
        Outbox(path)


def test_a_map_written_before_the_mark_is_adopted(tmp_path: Path):
    """A map of an older rollmap has no application_id, and its progress table may lack ``above``
    (added by `MapStore` itself): it is still the map, and opens with its cells."""
    path = _map_with_one_observation(tmp_path / "old.sqlite")
    with sqlite3.connect(path) as db:
        db.execute("PRAGMA application_id = 0")
        db.execute("ALTER TABLE progress DROP COLUMN above")
    store = MapStore(path)
    state = store.load(0.25, DRIFT)
    store.close()
    assert state.grid.cell_count == 1 and state.progress[("r1", "run-a")].last_seq == 0


def test_a_file_that_is_not_sqlite_is_refused_and_left_unchanged(tmp_path: Path):
    path = tmp_path / "notes.sqlite"
    path.write_text("not a database, just notes\n" * 100)
    before = _digest(path)
    for opener in (MapStore, Outbox):
        with pytest.raises(sqlite3.DatabaseError, match="file is not a database"):
            opener(path)
    assert _digest(path) == before


@pytest.mark.parametrize("resolution_m", [0.0, -1.0, float("nan")])
def test_an_impossible_resolution_writes_nothing(tmp_path: Path, resolution_m: float):
    """Refused before the map's settings are stored: the same file then opens at 0.25 m."""
    path = tmp_path / "map.sqlite"
    store = MapStore(path)
    with pytest.raises(ValueError, match="resolution"):
        store.load(resolution_m, DRIFT)
    assert store.load(0.25, DRIFT).grid.resolution_m == 0.25
    store.close()


def _mapper(router: str, db: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run(rollmap_command("mapper", "--connect", router, "--db", str(db), *extra),
                          capture_output=True, text=True, timeout=60)


def test_the_mapper_refuses_a_foreign_file_or_impossible_settings_in_one_line(zenoh_router, tmp_path: Path):
    foreign = _foreign(tmp_path / "users.sqlite")
    before = _digest(foreign)
    done = _mapper(zenoh_router, foreign)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert f"cannot open the map {foreign}" in done.stderr and "users" in done.stderr
    assert _digest(foreign) == before
    done = _mapper(zenoh_router, tmp_path / "new.sqlite", "--max-batch", "0")
    assert done.returncode == 2 and "Traceback" not in done.stderr and "--max-batch" in done.stderr
    existing = _map_with_one_observation(tmp_path / "map.sqlite")
    done = _mapper(zenoh_router, existing, "--resolution", "0.5")
    assert done.returncode == 2 and "Traceback" not in done.stderr and "resolution 0.25 m, not 0.5 m" in done.stderr


@pytest.mark.parametrize("make, opener", [(_map_with_one_observation, MapStore), (_outbox_with_one_entry, Outbox)],
                         ids=["map", "outbox"])
def test_a_file_has_one_owner_at_a_time(tmp_path: Path, make, opener):
    """A second opener of a held map or outbox is refused, naming the file, and changes nothing; the
    file opens again once its owner has closed it."""
    path = make(tmp_path / "held.sqlite")
    owner = opener(path)
    before = _digest(path)
    with pytest.raises(DatabaseInUseError, match=f"{path}: in use by another rollmap process"):
        opener(path)
    assert _digest(path) == before
    owner.close()
    opener(path).close()


def test_a_second_mapper_on_a_held_map_exits_in_one_line_and_the_first_keeps_it(zenoh_router, tmp_path: Path):
    """Two mappers on one file would each write their own state over the other's."""
    held = MapStore(_map_with_one_observation(tmp_path / "map.sqlite"))
    try:
        done = _mapper(zenoh_router, tmp_path / "map.sqlite")
        assert done.returncode == 2 and "Traceback" not in done.stderr
        assert "in use by another rollmap process" in done.stderr
        assert held.load(0.25, DRIFT).observations_applied == 1
    finally:
        held.close()


def test_a_new_sim_run_refuses_a_run_id_its_outbox_holds(tmp_path: Path, capsys):
    """Its seqs would start at 0 again, below what the mapper acknowledged: every observation would
    be dropped as a duplicate, with exit status 0."""
    from rollmap.cli import main

    outbox = Outbox(tmp_path / "r1.sqlite")
    outbox.ack("field-day", 22)
    outbox.close()
    argv = ["robot", "--id", "r1", "--run-id", "field-day", "--source", "sim", "--duration", "5",
            "--outbox", str(tmp_path / "r1.sqlite"), "--connect", "tcp/127.0.0.1:9"]
    assert main(argv) == 2
    out = capsys.readouterr().err
    assert "run id 'field-day' already has observations" in out and "acknowledged up to seq 22" in out
