"""The mapper acknowledges only what is on the disk: every committed batch's WAL frames are fsynced
before its acknowledgement goes out (``synchronous=FULL``), so a power cut cannot take back what a
robot already deleted from its outbox. Counted on a real mapper process with strace."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from rollmap.supervisor import Child, rollmap_command
from schemas import keys
from services.api.mapper_client import MapperClient
from services.estimator.outbox import Outbox, OutboxPublisher
from services.mapper.store import MapStore
from services.mapper.synthetic import synthetic_observation
from services.metrics import parse_text
from services.zenoh_config import client_config


def test_the_map_connection_syncs_every_commit(tmp_path: Path):
    store = MapStore(tmp_path / "map.sqlite")
    try:
        assert store.db.execute("PRAGMA synchronous").fetchone() == (2,)  # FULL
        assert store.db.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    finally:
        store.close()


def test_every_acknowledged_batch_was_fsynced_first(zenoh_router, service_children, tmp_path: Path):
    """20 observations 0.1 s apart, each its own batch: at least one fsync of the map's WAL per
    committed batch (with synchronous=NORMAL there were none, checkpoints aside)."""
    if shutil.which("strace") is None:
        pytest.skip("needs strace")
    db = tmp_path / "map.sqlite"
    mapper = Child("mapper", rollmap_command("mapper", "--connect", zenoh_router, "--db", str(db)),
                   tmp_path / "mapper.log")
    service_children.append(mapper.start())
    mapper.wait_log("mapper ready")
    trace = tmp_path / "strace.txt"
    tracer = subprocess.Popen(["strace", "-f", "-qq", "-y", "-e", "trace=fsync,fdatasync", "-o", str(trace),
                               "-p", str(mapper.proc.pid)], stderr=subprocess.PIPE)
    time.sleep(1.0)
    if tracer.poll() is not None:
        pytest.skip(f"strace cannot attach here: {tracer.stderr.read().decode().strip()}")
    box = Outbox(tmp_path / "r1.outbox")
    try:
        with zenoh.open(client_config(zenoh_router)) as session:
            token = session.liveliness().declare_token(keys.alive_key("r1"))
            sender = OutboxPublisher(session, "r1", box)
            for seq in range(20):
                sender.send("run-a", seq, synthetic_observation("r1", "run-a", seq, [(seq * 0.3, 0.0)], label="grass",
                                                                cr=0.05).to_json_bytes())
                time.sleep(0.1)
            assert sender.drain(10.0) == 0
            metrics = parse_text(MapperClient(session, timeout_s=5.0).query_raw(keys.Q_METRICS).decode())
            sender.close()
            token.undeclare()
    finally:
        box.close()
        tracer.terminate()
        tracer.wait(10)
    batches = metrics["rollmap_mapper_batch_seconds_count"]
    wal_syncs = sum(f"{db}-wal>" in line for line in trace.read_text().splitlines())
    assert batches >= 10, metrics
    assert wal_syncs >= batches, trace.read_text()[:2000]
