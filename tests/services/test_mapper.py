"""The mapper as a real process behind a real router on 127.0.0.1, fed by real Zenoh sessions."""

from __future__ import annotations

import json
import signal
import sqlite3
import threading
import time
from pathlib import Path

import pytest
import zenoh

from rollmap.supervisor import Child, rollmap_command
from schemas import keys
from services.api.mapper_client import MapperClient
from services.estimator.outbox import Outbox, OutboxPublisher
from services.mapper.client import observation_publisher, query_json
from services.mapper.grid import rasterise_polyline
from services.mapper.synthetic import synthetic_observation
from services.metrics import parse_text
from services.zenoh_config import client_config


def _wait_applied(session, n: int, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    body: dict = {}
    while time.monotonic() < deadline:
        try:
            ok, body = query_json(session, keys.Q_STATS, timeout_s=2.0)
            if ok and body["observations_applied"] >= n:
                return body
        except TimeoutError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"mapper applied {body.get('observations_applied')} of {n} in {timeout_s} s: {body}")


def test_mapper_fuses_answers_queries_and_counts_rejects(zenoh_router, mapper_service):
    with zenoh.open(client_config(zenoh_router)) as session:
        _wait_applied(session, 0)
        updates: list[dict] = []
        sub = session.declare_subscriber(keys.MAP_UPDATES, lambda s: updates.append(json.loads(s.payload.to_bytes())))
        pubs = {r: observation_publisher(session, r) for r in ("r1", "r2")}
        time.sleep(1.0)
        # r1 drives y=0.1 from x=0 to 1 on tar road (odom = map); r2's odom sits at (0, 0.1) in map,
        # rotated by 0, and it drives the same cells on gravel with half weight (d = d0 = 200 m).
        for seq in range(4):
            pubs["r1"].put(synthetic_observation("r1", "run-a", seq, [(0.0, 0.1), (1.0, 0.1)], label="tar_road",
                                                 cr=0.020, speed_mps=0.2).to_json_bytes())
        pubs["r2"].put(synthetic_observation("r2", "run-b", 0, [(0.0, 0.0), (1.0, 0.0)], label="gravel", cr=0.045,
                                             map_to_odom=(0.0, 0.1, 0.0), distance_since_fix_m=200.0).to_json_bytes())
        # garbage: not JSON, NaN, body robot != key robot, beyond the drift limit, a duplicate seq
        session.put(keys.robot_key("r1", "observation"), b"\x00garbage")
        bad = json.loads(synthetic_observation("r1", "run-a", 9, [(0, 0)], label="sand", cr=0.1).to_json_bytes())
        bad["cr"] = float("nan")
        session.put(keys.robot_key("r1", "observation"), json.dumps(bad))
        session.put(keys.robot_key("r3", "observation"),
                    synthetic_observation("r1", "run-a", 10, [(0, 0)], label="sand", cr=0.1).to_json_bytes())
        pubs["r2"].put(synthetic_observation("r2", "run-b", 1, [(5.0, 5.0)], label="sand", cr=0.1,
                                             distance_since_fix_m=5000.0).to_json_bytes())
        pubs["r1"].put(synthetic_observation("r1", "run-a", 2, [(0.0, 0.1), (1.0, 0.1)], label="tar_road",
                                             cr=0.5).to_json_bytes())
        stats = _wait_applied(session, 6)
        deadline = time.monotonic() + 10
        while sum(stats["rejected"].values()) < 4 and time.monotonic() < deadline:
            stats = query_json(session, keys.Q_STATS)[1]
            time.sleep(0.1)
        assert stats["observations_applied"] == 6
        # the window beyond the drift limit is applied (run statistics) but placed in no cell: not a reject
        assert stats["rejected"] == {"bad_json": 1, "schema": 1, "robot_mismatch": 1, "duplicate": 1}
        assert stats["not_mapped"] == 1
        assert {r["robot_id"]: r["last_seq"] for r in stats["robots"]} == {"r1": {"run-a": 3}, "r2": {"run-b": 1}}
        metrics = parse_text(MapperClient(session, timeout_s=5.0).query_raw(keys.Q_METRICS).decode())
        # every sample taken in went through a batch: the 6 applied (the drift-discarded one among
        # them) and the 4 refused
        assert metrics["rollmap_mapper_batch_observations_sum"] == 10
        assert metrics["rollmap_mapper_batch_observations_count"] == metrics["rollmap_mapper_batch_seconds_count"] >= 1

        # the path ends at x = 1.0, in the cell [1.0, 1.25): a box up to x1 = 1.0 would stop at its edge
        ok, cells = query_json(session, f"{keys.Q_CELLS}?bbox=0,0,1.1,0.2")
        assert ok and cells["total"] == len(rasterise_polyline([(0.0, 0.1), (1.0, 0.1)], 0.25)) == 5
        cell = cells["cells"][0]
        # 4 tar-road windows at weight 1 and one gravel window at weight 1/(1+1) = 0.5
        assert cell["count"] == 5 and cell["weight"] == pytest.approx(4.5)
        assert cell["cr_mean"] == pytest.approx((4 * 0.020 + 0.5 * 0.045) / 4.5)
        assert cell["evidence"] == pytest.approx({"tar_road": 4.0, "gravel": 0.5})
        assert cell["label"] == "tar_road" and cell["robots"] == ["r1", "r2"]

        ok, grid = query_json(session, f"{keys.Q_GRID}?bbox=0,0,1.2,0.2;layer=count")
        assert ok and (grid["width"], grid["height"]) == (5, 1) and grid["values"] == [5, 5, 5, 5, 5]
        ok, err = query_json(session, f"{keys.Q_GRID}?bbox=1,2,3;layer=count")
        assert not ok and err["field"] == "bbox"
        ok, err = query_json(session, f"{keys.Q_GRID}?layer=elevation")
        assert not ok and err["field"] == "layer"

        ok, runs = query_json(session, keys.Q_RUNS)
        assert ok and [r["run_id"] for r in runs["runs"]] == ["run-a", "run-b"]
        ok, run = query_json(session, keys.run_query_key("run-a"))
        assert ok and run["run"]["observations"] == 4
        (group,) = run["groups"]
        assert group["label"] == "tar_road" and group["speed_low_mps"] == pytest.approx(0.2)
        assert group["left"]["mean_torque_nm"] == pytest.approx(0.020 * 0.075 * 52.97)
        ok, err = query_json(session, keys.run_query_key("nope"))
        assert not ok and err["field"] == "run_id"
        ok, meta = query_json(session, keys.Q_META)
        assert ok and meta["resolution_m"] == 0.25 and meta["cell_count"] == 5  # the drift-discarded window made no cell
        deadline = time.monotonic() + 5  # map updates go out at most every PUBLISH_INTERVAL_S
        while sum(len(u["applied"]) for u in updates) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert sum(len(u["applied"]) for u in updates) == 6
        sub.undeclare()
        for pub in pubs.values():
            pub.undeclare()


def test_sigkill_mid_run_loses_nothing_and_counts_nothing_twice(zenoh_router, service_children, tmp_path: Path):
    db = tmp_path / "map.sqlite"
    argv = rollmap_command("mapper", "--connect", zenoh_router, "--db", str(db), "--max-batch", "20")
    robots, per_robot = ("k1", "k2", "k3"), 150
    path = [(0.1, 0.1), (2.0, 0.1)]
    cells_per_obs = len(rasterise_polyline(path, 0.25))
    with zenoh.open(client_config(zenoh_router)) as session:
        first = Child("mapper-1", argv, tmp_path / "mapper1.log")
        service_children.append(first.start())
        first.wait_log("mapper ready")
        # Robots publish as `rollmap robot` does: through their durable outbox, re-sending until acked.
        outboxes = {r: Outbox(tmp_path / f"{r}.outbox") for r in robots}
        pubs = {r: OutboxPublisher(session, r, outboxes[r]) for r in robots}
        time.sleep(1.0)
        half = threading.Event()

        def drive() -> None:
            for seq in range(per_robot):
                for r in robots:
                    payload = synthetic_observation(r, "kill-run", seq, path, label="grass", cr=0.07).to_json_bytes()
                    pubs[r].send("kill-run", seq, payload)
                if seq == per_robot // 3:
                    half.set()
                time.sleep(0.01)

        driver = threading.Thread(target=drive)
        driver.start()
        half.wait(30)
        time.sleep(0.3)
        first.proc.send_signal(signal.SIGKILL)
        first.proc.wait(10)
        stored = sqlite3.connect(db).execute("SELECT SUM(last_seq + 1) FROM progress").fetchone()[0] or 0
        assert 0 < stored < len(robots) * per_robot
        second = Child("mapper-2", argv, tmp_path / "mapper2.log")
        service_children.append(second.start())
        second.wait_log("mapper ready")
        driver.join(60)
        total = len(robots) * per_robot
        stats = _wait_applied(session, total, timeout_s=60)
        time.sleep(0.5)
        stats = query_json(session, keys.Q_STATS)[1]
        assert stats["observations_applied"] == total
        ok, cells = query_json(session, f"{keys.Q_CELLS}?bbox=0,0,2.1,0.2")
        assert ok and cells["total"] == cells_per_obs
        assert all(c["count"] == total for c in cells["cells"])
        assert all(c["weight"] == pytest.approx(total) for c in cells["cells"])
        ok, run = query_json(session, keys.run_query_key("kill-run"))
        assert run["run"]["observations"] == total
        for r in robots:
            assert pubs[r].drain(10.0) == 0  # every observation acknowledged
            pubs[r].close()
            outboxes[r].close()
    con = sqlite3.connect(db)
    assert con.execute("SELECT SUM(count) FROM cells").fetchone()[0] == total * cells_per_obs
    assert sorted(con.execute("SELECT robot_id, last_seq, observations FROM progress")) == [
        (r, per_robot - 1, per_robot) for r in robots]


def test_queries_during_ingest_see_whole_batches(zenoh_router, mapper_service):
    """The worker answers queries between batches: while 12,000 observations stream in, replies keep
    coming (some mid-ingest), and each one is a committed state. Every observation is one point in
    a cell of its own, so in every map reply the cell count equals the observations applied; in
    every stats reply the robots' counts sum to the total; the total never goes back."""
    robots, per_robot = 20, 600
    total = robots * per_robot
    with zenoh.open(client_config(zenoh_router)) as session:
        _wait_applied(session, 0)
        pubs = {f"q{i}": observation_publisher(session, f"q{i}") for i in range(robots)}
        # cell (seq, 2 i) of 0.25 m for observation seq of robot i
        bodies = {r: [synthetic_observation(r, "load", seq, [(seq * 0.25 + 0.1, i * 0.5 + 0.1)], label="tar_road",
                                            cr=0.02).to_json_bytes() for seq in range(per_robot)]
                  for i, r in enumerate(pubs)}
        time.sleep(1.0)

        def publish() -> None:
            for seq in range(per_robot):
                for r, pub in pubs.items():
                    pub.put(bodies[r][seq])

        publisher = threading.Thread(target=publish)
        publisher.start()
        stats_replies, meta_replies = [], []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            ok_stats, stats = query_json(session, keys.Q_STATS)
            ok_meta, meta = query_json(session, keys.Q_META)
            assert ok_stats and ok_meta, (stats, meta)
            stats_replies.append(stats)
            meta_replies.append(meta)
            if meta["observations_applied"] >= total:
                break
        publisher.join(timeout=60)  # bounded: pytest-timeout's SIGALRM may land on a Zenoh thread
    applied = [m["observations_applied"] for m in meta_replies]
    assert applied[-1] == total
    assert applied == sorted(applied)
    assert sum(0 < a < total for a in applied) >= 2, applied
    assert [m["cell_count"] for m in meta_replies] == applied
    for stats in stats_replies:
        assert sum(r["observations"] for r in stats["robots"]) == stats["observations_applied"]
