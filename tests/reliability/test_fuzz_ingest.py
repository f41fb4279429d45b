"""Hostile input: 100,000 malformed payloads on the keys the mapper and API subscribe to, mixed with
a valid run sent out of order and replayed. Every service stays up, every reject is counted by
reason in the mapper's stats queryable (the API's ``/v1/stats`` shows it), and the stored map is
exactly the map of the valid observations."""

from __future__ import annotations

import json
import random
import time
import urllib.request

import zenoh

from schemas import keys
from services.mapper.client import observation_publisher, query_json
from services.mapper.synthetic import seeded_drive
from services.zenoh_config import client_config

from stack import start_api, start_mapper, start_router
from mapcompare import assert_same_map, reference_cells, stored_cells

N_MALFORMED = 100_000


def _malformed(base: dict, rng: random.Random, n: int):
    """``(robot key, payload, expected reasons)`` for ``n`` broken observations of robot ``fz``."""
    text = json.dumps(base)

    def variant(**changes) -> bytes:
        return json.dumps({**base, **changes}).encode()

    makers = [
        (lambda: bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 64))), {"bad_json"}),
        (lambda: text[: rng.randrange(1, len(text) - 1)].encode(), {"bad_json"}),
        (lambda: rng.choice([b"[1, 2]", b"null", b"3", b'"obs"', b"true"]), {"bad_json", "schema"}),
        (lambda: variant(seq=str(rng.randrange(100))), {"schema"}),
        (lambda: variant(path_odom_m={"x": 1}), {"schema"}),
        (lambda: text.replace('"cr": ', '"cr": NaN, "x": ', 1).encode(), {"bad_json", "schema"}),
        (lambda: variant(speed_mps=float("inf")).replace(b"Infinity", b"1e999"), {"schema", "bad_json"}),
        (lambda: variant(cr=50.0), {"schema"}),
        # a run of its own: a well-formed implausible observation consumes its seq (acknowledged, since a
        # re-send would be refused again), so one with the valid drive's run and seq would take its place
        (lambda: variant(run_id="fz-jumps", path_odom_m=[[0.0, 0.0], [1000.0, 0.0]], t_end_s=base["t_start_s"] + 0.05),
         {"implausible"}),
        (lambda: variant(surprise=1), {"schema"}),
        (lambda: variant(schema_version=2), {"schema"}),
        (lambda: variant(seq=-1), {"schema"}),
        (lambda: variant(probabilities={"grass": 0.9}), {"schema"}),
    ]
    for i in range(n):
        if i % 5000 == 0:
            yield "fz", b"{" + b" " * (1_048_576 + 10) + b"}", {"too_large"}
        elif i % 1000 == 1:  # oversized array (each ~50 KB: kept rare so the test stays fast)
            yield "fz", variant(path_odom_m=[[0.0, 0.0]] * 5000), {"schema"}
        elif i % 97 == 0:
            yield "fy", text.encode(), {"robot_mismatch"}  # body names fz, key names fy
        else:
            make, reasons = makers[i % len(makers)]
            yield "fz", make(), reasons


def test_fuzz_100k_malformed_rejected_counted_map_unchanged(service_children, tmp_path, free_port):
    router, endpoint = start_router(service_children, tmp_path, free_port)
    db = tmp_path / "map.sqlite"
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    api, url = start_api(service_children, tmp_path, endpoint)
    valid = seeded_drive("fz", "fz-run", 60, seed=3)
    rng = random.Random(42)
    base = json.loads(valid[0].to_json_bytes())
    order = list(valid) + rng.sample(valid, 30)  # 30 replays
    rng.shuffle(order)  # out-of-order seqs
    t0 = time.monotonic()
    with zenoh.open(client_config(endpoint)) as session:
        pubs = {r: observation_publisher(session, r) for r in ("fz", "fy")}
        time.sleep(1.0)
        expected_reasons: dict[str, int] = {}
        ambiguous = 0
        valid_iter = iter(order)
        for i, (robot, payload, reasons) in enumerate(_malformed(base, rng, N_MALFORMED)):
            pubs[robot].put(payload)
            if len(reasons) == 1:
                (reason,) = reasons
                expected_reasons[reason] = expected_reasons.get(reason, 0) + 1
            else:
                ambiguous += 1
            if i % 1000 == 0:
                obs = next(valid_iter, None)
                if obs is not None:
                    pubs["fz"].put(obs.to_json_bytes())
        for obs in valid_iter:
            pubs["fz"].put(obs.to_json_bytes())
        # a plain put defaults to CongestionControl.DROP, which under this flood can drop them all
        block = zenoh.CongestionControl.BLOCK
        for kind in ("pose", "status", "torque"):  # the API's subscriptions get garbage too
            for j in range(300):
                session.put(keys.robot_key("fz", kind), bytes(rng.getrandbits(8) for _ in range(j % 50)),
                            congestion_control=block)
        for j in range(50):
            session.put(f"rollmap/robots/NOT_AN_ID{j}/observation", b"{}", congestion_control=block)
        expected_reasons["duplicate"] = len(order) - len(valid)
        expected_reasons["bad_key"] = 50
        total_rejects = N_MALFORMED + len(order) - len(valid) + 50
        deadline = time.monotonic() + 120
        stats = {}
        while time.monotonic() < deadline:
            try:
                ok, stats = query_json(session, keys.Q_STATS)
            except (TimeoutError, ValueError):  # a mapper busy with the flood may miss a query's timeout
                ok = False
            if ok and sum(stats["rejected"].values()) >= total_rejects and stats["observations_applied"] >= len(valid):
                break
            time.sleep(0.5)
        elapsed_s = time.monotonic() - t0
        print(json.dumps({"fuzz_payloads": N_MALFORMED, "seconds": round(elapsed_s, 1), "rejected": stats["rejected"]}))
        for pub in pubs.values():
            pub.undeclare()
    assert mapper.running and router.running and api.running
    assert stats["observations_applied"] == len(valid)
    assert sum(stats["rejected"].values()) == total_rejects, stats["rejected"]
    for reason, n in expected_reasons.items():
        assert stats["rejected"].get(reason, 0) >= n, (reason, n, stats["rejected"])
    assert set(stats["rejected"]) <= {"bad_json", "schema", "too_large", "robot_mismatch", "bad_key", "duplicate",
                                      "implausible"}
    with urllib.request.urlopen(f"{url}/healthz", timeout=5) as resp:
        assert resp.status == 200
    mapper.stop()
    assert_same_map(stored_cells(db), reference_cells(valid))
