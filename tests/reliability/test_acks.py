"""The mapper's acknowledgements on a real stack (router and mapper processes, the robot's durable
outbox and publisher in the test): whatever the mapper will never apply (a refused observation, seqs
a full outbox gave up) blocks no acknowledgement after it, and a robot that comes back long after
with observations the mapper already holds is acknowledged at once."""

from __future__ import annotations

import sqlite3
import time

import zenoh

from rollmap.supervisor import wait_until
from schemas import keys
from services.estimator.outbox import DROPPED, Outbox, OutboxPublisher
from services.mapper.client import query_json
from services.mapper.plausibility import MIN_CR
from services.mapper.synthetic import synthetic_observation
from services.zenoh_config import client_config

from mapcompare import stored_progress
from stack import start_mapper, start_router


def _observation(run: str, seq: int, cr: float = 0.05) -> bytes:
    """Seq ``seq`` of robot r1: 0.2 m of grass at x = 0.2 seq (a cell of its own every 0.25 m)."""
    return synthetic_observation("r1", run, seq, [(seq * 0.2, 0.0), (seq * 0.2 + 0.2, 0.0)], label="grass",
                                 cr=cr).to_json_bytes()


def _stats(session) -> dict:
    return query_json(session, keys.Q_STATS)[1]


def _robot(endpoint: str, box: Outbox, bodies: dict[int, bytes], drain_s: float, then=lambda: None
           ) -> tuple[int, dict]:
    """Robot r1 alive with its outbox publisher: sends ``bodies`` (seq -> payload) of run-a, calls
    ``then``, waits up to ``drain_s`` for the outbox to empty; (entries left, the mapper's stats)."""
    with zenoh.open(client_config(endpoint)) as session:
        token = session.liveliness().declare_token(keys.alive_key("r1"))
        sender = OutboxPublisher(session, "r1", box)
        for seq, body in bodies.items():
            sender.send("run-a", seq, body)
        then()
        left = sender.drain(drain_s)
        stats = _stats(session)
        sender.close()
        token.undeclare()
    return left, stats


def test_a_refused_observation_is_acknowledged_and_blocks_nothing(service_children, tmp_path, free_port):
    """Seq 5's C_r is inside the schema's [-1, 2] but below the plausible MIN_CR: the mapper refuses it
    and marks seq 5 consumed, so the run is acknowledged to seq 19 and the outbox empties. Before, the
    acknowledgement stopped at seq 4 and seqs 5-19 were re-sent every 2 s forever."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    db = tmp_path / "map.sqlite"
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    box = Outbox(tmp_path / "r1.outbox")
    bodies = {seq: _observation("run-a", seq, cr=MIN_CR - 0.1 if seq == 5 else 0.05) for seq in range(20)}
    left, stats = _robot(endpoint, box, bodies, 10.0)
    assert left == 0 and box.acked_seq("run-a") == 19
    box.close()
    assert stats["observations_applied"] == 19 and stats["rejected"] == {"implausible": 1}
    assert stats["robots"][0]["last_seq"] == {"run-a": 19} and stats["robots"][0]["missing"] == {}
    mapper.stop()
    assert stored_progress(db) == {("r1", "run-a"): (19, 19, [])}  # 20 seqs consumed, 19 observations


def test_a_full_outbox_gives_up_its_oldest_and_the_rest_is_acknowledged(service_children, tmp_path, free_port):
    """The mapper is away while the robot stores 15 observations in an outbox of 10: seqs 0-4 are
    dropped (given up, counted). The mapper then stores seqs 5-14 and acknowledges them as the
    interval [5, 14] above acked_seq -1, so the outbox empties. Before, no acknowledgement was ever
    sent (seq 0 never came) and the 10 were re-sent forever."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    db = tmp_path / "map.sqlite"
    box = Outbox(tmp_path / "r1.outbox", max_entries=10)
    dropped_before = DROPPED.values().get((("robot_id", "r1"),), 0.0)
    mappers = []

    def mapper_back() -> None:
        assert box.dropped == 5 and len(box) == 10
        mappers.append(start_mapper(service_children, tmp_path, endpoint, db))

    left, stats = _robot(endpoint, box, {seq: _observation("run-a", seq) for seq in range(15)}, 10.0, mapper_back)
    assert left == 0 and DROPPED.values()[(("robot_id", "r1"),)] - dropped_before == 5
    box.close()
    assert stats["observations_applied"] == 10
    # the 5 given-up seqs stay missing below what is stored; nothing is contiguous from seq 0
    assert stats["robots"][0]["last_seq"] == {} and stats["robots"][0]["missing"] == {"run-a": 5}
    mappers[0].stop()
    assert stored_progress(db) == {("r1", "run-a"): (-1, 10, [[5, 14]])}


def test_a_robot_back_long_after_with_what_the_mapper_holds_is_acknowledged(service_children, tmp_path, free_port):
    """The mapper stored seqs 0-9 but their acknowledgement never reached the robot. Two hours later
    (the map's wall-clock times moved back by 7200 s) and after a mapper restart, the robot re-sends
    them: all duplicates, and each duplicate has its run acknowledged, so the outbox empties within
    one re-send. Before, duplicates were acknowledged by nothing, and repeats skipped runs applied
    more than ACK_REPEAT_WINDOW_S (1 h, wall clock) ago."""
    _, endpoint = start_router(service_children, tmp_path, free_port)
    db = tmp_path / "map.sqlite"
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    bodies = [_observation("run-a", seq) for seq in range(10)]
    with zenoh.open(client_config(endpoint)) as session:  # what reached the mapper, without an outbox
        publisher = session.declare_publisher(keys.robot_key("r1", "observation"),
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
        for body in bodies:
            publisher.put(body)
        wait_until(lambda: _stats(session)["observations_applied"] >= 10, timeout_s=10, every_s=0.1)
        publisher.undeclare()
    mapper.stop()
    with sqlite3.connect(db) as con:
        con.execute("UPDATE progress SET last_applied_unix_s = last_applied_unix_s - 7200")
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    box = Outbox(tmp_path / "r1.outbox")  # the robot's outbox: stored, published, never acknowledged
    for seq, body in enumerate(bodies):
        box.add("run-a", seq, body)
    left, stats = _robot(endpoint, box, {}, 5.0)
    assert left == 0 and box.acked_seq("run-a") == 9
    box.close()
    assert stats["observations_applied"] == 10 and stats["rejected"] == {"duplicate": 10}
    mapper.stop()
    assert stored_progress(db)[("r1", "run-a")][:2] == (9, 10)


def test_a_run_acknowledged_only_above_a_gap_keeps_its_run_id_taken(tmp_path):
    """A full outbox of 10 gave up seqs 0-4 of run-a and the mapper acknowledged [5, 14] above
    acked_seq -1. The outbox still records run-a (acked_seq stays -1: nothing contiguous), across a
    reopen, so a new sim or live run refuses its id. Before, nothing was recorded and a new run-a's
    seqs 5-14 were dropped by the mapper as duplicates without an error."""
    from rollmap.commands.robot import _reused_run

    path = tmp_path / "r1.outbox"
    box = Outbox(path, max_entries=10)
    for seq in range(15):
        box.add("run-a", seq, b"obs %d" % seq)
    assert box.dropped == 5 and box.ack("run-a", -1, [(5, 14)]) == 10 and len(box) == 0
    box.close()
    box = Outbox(path)
    assert box.acked_seq("run-a") == -1 and box.acknowledged("run-a") and not box.acknowledged("run-b")
    assert _reused_run(box, "run-b") is None
    reason = _reused_run(box, "run-a")
    assert reason is not None and "run id 'run-a' already has observations" in reason
    assert "acknowledged above a gap" in reason
    assert box.add("run-a", 0, b"seq 0 again")  # nothing contiguous was acknowledged: add refuses nothing
    box.close()
