"""Faults on a real stack on 127.0.0.1 (router, mapper, API, robot stand-ins with durable outboxes):
a router restart, a hung robot, and the API's own link dropping."""

from __future__ import annotations

import json
import signal
import time
import urllib.request

import zenoh

from schemas import keys
from services.mapper.client import query_json
from services.mapper.synthetic import seeded_drive
from services.zenoh_config import client_config

from mapcompare import assert_same_map, reference_cells, stored_cells, stored_progress
from stack import robot_child, robot_result, router_child, start_api, start_mapper, start_router

LEASE_S = 10.0
"""Zenoh's default link lease: a hung peer is declared gone after it."""


def _reply(api: str) -> dict:
    """``GET /v1/robots``."""
    with urllib.request.urlopen(f"{api}/v1/robots", timeout=2.0) as resp:
        return json.loads(resp.read())


def _online(api: str) -> dict[str, bool]:
    return {r["robot_id"]: r["online"] for r in _reply(api)["robots"]}


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"not within {timeout_s} s: {what}")


def test_router_restart_clients_reconnect_and_nothing_is_lost(service_children, tmp_path, free_port):
    router, endpoint = start_router(service_children, tmp_path, free_port)
    db = tmp_path / "map.sqlite"
    mapper = start_mapper(service_children, tmp_path, endpoint, db)
    count = 150
    robots = [robot_child(tmp_path, endpoint, f"rr{i}", count, 10.0, seed=i, row_y=2.0 * i).start() for i in range(2)]
    service_children.extend(robots)
    for robot in robots:
        robot.wait_log("sent 50")
    router.proc.send_signal(signal.SIGKILL)  # every client loses its link at once
    router.proc.wait(10)
    time.sleep(1.0)
    router2 = router_child(tmp_path, free_port).start()
    service_children.append(router2)
    router2.wait_tcp(free_port)
    for robot in robots:
        summary = robot_result(robot, 90)
        assert summary["pending"] == 0, summary  # the mapper acknowledged every observation
    with zenoh.open(client_config(endpoint)) as session:
        ok, stats = query_json(session, keys.Q_STATS)  # the mapper reconnected by itself and answers
    assert ok and stats["observations_applied"] == 2 * count
    assert {r["robot_id"]: r["last_seq"] for r in stats["robots"]} == {
        "rr0": {"rr0-run": count - 1}, "rr1": {"rr1-run": count - 1}}
    assert mapper.running
    mapper.stop()
    assert {k: v[:2] for k, v in stored_progress(db).items()} == {
        ("rr0", "rr0-run"): (count - 1, count), ("rr1", "rr1-run"): (count - 1, count)}
    reference = reference_cells([o for i in range(2) for o in seeded_drive(f"rr{i}", f"rr{i}-run", count, i,
                                                                           row_y_m=2.0 * i)])
    assert_same_map(stored_cells(db), reference)


def test_hung_robot_goes_offline_within_its_lease(service_children, tmp_path, free_port):
    router, endpoint = start_router(service_children, tmp_path, free_port)
    api, url = start_api(service_children, tmp_path, endpoint)
    robot = robot_child(tmp_path, endpoint, "hung", 5, 10.0, seed=1, stay=True).start()
    service_children.append(robot)
    _wait(lambda: _online(url).get("hung"), 20, "robot online")
    robot.proc.send_signal(signal.SIGSTOP)  # hung: its TCP link stays open, its keep-alives stop
    t0 = time.monotonic()
    try:
        _wait(lambda: _online(url).get("hung") is False, LEASE_S + 5.0, "hung robot offline")
        took_s = time.monotonic() - t0
        assert took_s > 1.0, "a hung robot is not a closed link: it takes the lease to notice"
    finally:
        robot.proc.send_signal(signal.SIGCONT)
    _wait(lambda: _online(url).get("hung"), 30, "robot back online after it resumed")


ROUTER_AWAY_S = 3.0
"""A router restart longer than the API's 1.5 s offline debounce, between Zenoh's default retries."""


def test_api_link_drop_does_not_flap_robots_offline(service_children, tmp_path, free_port):
    """A router away for 3 s: Zenoh deletes every liveliness token at the API and re-adds them once
    the API and the robots are back on the new router. Robots that never left must not be reported
    offline: the API holds them while it has no router (``router_connected`` false) and counts from
    the link's return. The robots are back within 2.5 s of the router's port opening (the clients retry
    every 0.5 s: 0.03 s measured; Zenoh's default, 1, 3 and 7 s after the drop, brought them back
    only at 7 s, about 3.6 s after the port opened)."""
    router, endpoint = start_router(service_children, tmp_path, free_port)
    api, url = start_api(service_children, tmp_path, endpoint)
    robots = [robot_child(tmp_path, endpoint, f"fl{i}", 3, 10.0, seed=i, stay=True).start() for i in range(3)]
    service_children.extend(robots)
    _wait(lambda: all(_online(url).get(f"fl{i}") for i in range(3)), 20, "robots online")
    tokens_back_s: dict[str, float] = {}
    with zenoh.open(client_config(endpoint)) as session:
        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT and killed_s is not None:
                tokens_back_s.setdefault(keys.parse_robot_key(str(sample.key_expr))[0], time.monotonic())

        killed_s = None
        watcher = session.liveliness().declare_subscriber(keys.ALIVE_WILDCARD, on_token, history=True)
        router.proc.send_signal(signal.SIGKILL)
        router.proc.wait(10)
        killed_s = time.monotonic()
        seen_offline, connected_seen = set(), set()

        def look() -> None:
            reply = _reply(url)
            seen_offline.update(r["robot_id"] for r in reply["robots"] if not r["online"])
            connected_seen.add(reply["router_connected"])

        while time.monotonic() < killed_s + ROUTER_AWAY_S:
            look()
            time.sleep(0.1)
        router2 = router_child(tmp_path, free_port).start()
        service_children.append(router2)
        router2.wait_tcp(free_port)
        port_open_s = time.monotonic()
        deadline = port_open_s + 10.0
        while time.monotonic() < deadline:
            look()
            time.sleep(0.1)
        watcher.undeclare()
    assert all(_online(url).values()) and _reply(url)["router_connected"]
    assert not seen_offline, f"robots flapped offline while only the API's link was down: {sorted(seen_offline)}"
    assert connected_seen == {False, True}
    assert sorted(tokens_back_s) == ["fl0", "fl1", "fl2"]
    logs = "\n".join(f"--- {c.name}\n{c.log_tail(1500)}" for c in (router2, api, *robots))
    assert max(tokens_back_s.values()) - port_open_s < 2.5, f"{tokens_back_s} (port open {port_open_s})\n{logs}"
