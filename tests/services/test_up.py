"""Acceptance: ``rollmap up --robots 5`` maps the default world, >= 95 % of mapped cells correct.

Real processes end to end: ``rollmap up`` starts the router, mapper, API and five simulated
robots; the test reads the API over HTTP, scores the map with ``rollmap evaluate`` against the
world's true terrains, and checks that the end of ``--duration`` shuts everything down cleanly
with the map kept. Robots run at 4x real time so the whole run stays near one minute.
"""

from __future__ import annotations

import ast
import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import time
from contextlib import closing
from pathlib import Path

import httpx
import pytest

from processes import pids_with
from rollmap.cli import main
from rollmap.supervisor import Child, free_tcp_port, rollmap_command, wait_until
from services.estimator.outbox import Outbox

DURATION_S = 90
TIME_SCALE = 4
EVALUATE_AT_S = 55
"""When `rollmap evaluate` starts (s after `up`): the robots have mapped more than 1000 cells by then,
and it keeps 35 s to finish before ``--duration`` stops the API (it took 19 s under 8 busy loops)."""


def test_up_five_robots_map_the_default_world(tmp_path):
    api_port, router_port = free_tcp_port(), free_tcp_port()
    data = tmp_path / "rollmap-data"
    started = time.monotonic()
    up = Child(
        "up",
        rollmap_command("up", "--robots", "5", "--duration", str(DURATION_S), "--time-scale", str(TIME_SCALE),
                        "--api-port", str(api_port), "--router-port", str(router_port), "--data-dir", str(data)),
        tmp_path / "up.log",
    ).start()
    url = f"http://127.0.0.1:{api_port}"
    try:
        up.wait_log(f"rollmap API: {url}", timeout_s=60)

        all_online = wait_until(lambda: httpx.get(f"{url}/v1/robots").json()["online"] == 5, timeout_s=30)
        assert all_online, up.log_tail()
        robots = httpx.get(f"{url}/v1/robots").json()["robots"]
        assert sorted(r["robot_id"] for r in robots) == ["r1", "r2", "r3", "r4", "r5"]

        time.sleep(max(0.0, EVALUATE_AT_S - (time.monotonic() - started)))
        out = subprocess.run(rollmap_command("evaluate", "--api", url, "--json"), capture_output=True,
                             text=True, timeout=120, check=True)
        score = json.loads(out.stdout.strip().splitlines()[-1])
        print("evaluate:", json.dumps(score))
        assert score["cells_mapped"] >= 1000, score
        assert score["cell_accuracy"] >= 0.95, score
        assert len(score["per_terrain_accuracy"]) >= 5, score  # several terrains really mapped

        assert up.proc.wait(timeout=DURATION_S + 60) == 0, up.log_tail()
    finally:
        up.stop(timeout_s=30)
    log = up.log_tail(100_000)
    assert "rollmap up: stopped; the map is kept in" in log
    assert "'router': 0" in log and "'mapper': 0" in log and "'api': 0" in log, log[-2000:]
    db = data / "map.sqlite"
    with sqlite3.connect(db) as conn:
        tables = [r[0] for r in conn.execute("select name from sqlite_master where type='table'")]
    assert tables, f"{db} has no tables"
    # Each robot stopped only after the mapper acknowledged every observation in its durable outbox.
    for k in range(1, 6):
        assert _robot_sent(data, k) >= 20, f"r{k}"


def _kill_child(router_port: int, part: str) -> None:
    """SIGKILL the one process of the fleet on ``router_port`` that runs ``rollmap PART`` (``mapper``,
    ``robot --id r1``): every part's command line holds the router's endpoint."""
    (pid,) = pids_with(f"rollmap.cli {part} ", f"tcp/127.0.0.1:{router_port}")
    os.kill(pid, signal.SIGKILL)


def _robot_sent(data: Path, k: int) -> int:
    """Observations robot ``rK`` of a stopped fleet sent, once its log says nothing was left pending
    and its outbox holds nothing unacknowledged."""
    robot_log = (data / "logs" / f"r{k}.log").read_text()
    done = re.search(r"observations sent (\d+), re-sent \d+, 0 pending", robot_log)
    assert done, robot_log[-2000:]
    box = Outbox(data / "outbox" / f"r{k}.sqlite")
    assert box.pending_runs() == {}, f"r{k}"
    box.close()
    return int(done.group(1))


def _progress(db: Path) -> dict[tuple[str, str], tuple[int, int]]:
    """(observations applied, last seq) per (robot, run) in the map ``db``."""
    with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True)) as conn:
        rows = conn.execute("SELECT robot_id, run_id, observations, last_seq FROM progress").fetchall()
    return {(robot, run): (applied, last) for robot, run, applied, last in rows}


def _applied_observations(db: Path) -> int:
    """Observations the mapper applied to the map in ``db``, over every robot and run."""
    return sum(applied for applied, _ in _progress(db).values())


def test_up_starts_killed_parts_again_and_loses_no_observation(tmp_path):
    """SIGKILL the router, the mapper, the API and a robot of a running `up`, one after the other:
    each starts again by itself (Compose's restart policies), the API shows both robots online on
    its router again and observations reach the map after each. After a Ctrl-C the robots finish
    with empty outboxes, every run in the map holds each of its seqs once, the robot never killed
    has exactly the observations it sent, and every part exits 0."""
    api_port, router_port = free_tcp_port(), free_tcp_port()
    data = tmp_path / "rollmap-data"
    db = data / "map.sqlite"
    up = Child(
        "up",
        rollmap_command("up", "--robots", "2", "--time-scale", str(TIME_SCALE), "--api-port", str(api_port),
                        "--router-port", str(router_port), "--data-dir", str(data)),
        tmp_path / "up.log",
    ).start()
    url = f"http://127.0.0.1:{api_port}"

    def fleet_connected() -> bool:
        try:
            reply = httpx.get(f"{url}/v1/robots").json()
        except httpx.HTTPError:  # the API killed and not yet back
            return False
        return reply["router_connected"] and reply["online"] == 2

    try:
        up.wait_log(f"rollmap API: {url}", timeout_s=60)
        assert wait_until(fleet_connected, timeout_s=30), up.log_tail()
        for part in ("router", "mapper", "api", "robot --id r1"):
            name, applied = part.split()[-1], _applied_observations(db)
            _kill_child(router_port, part)
            up.wait_log(f"{name} exited with code -9 after", timeout_s=10)
            assert wait_until(fleet_connected, timeout_s=20), f"{name}:\n{up.log_tail()}"
            more = wait_until(lambda: _applied_observations(db) >= applied + 3, timeout_s=30)
            assert more, f"{name}: {applied} observations applied before the kill, no 3 more after:\n{up.log_tail()}"
        # The API holds a robot online for its 1.5 s debounce: the new r1 is back once its run reaches the map.
        assert wait_until(lambda: sorted(robot for robot, _ in _progress(db)) == ["r1", "r1", "r2"], timeout_s=30)
        up.proc.send_signal(signal.SIGINT)
        assert up.proc.wait(timeout=60) == 0, up.log_tail()
    finally:
        up.stop(timeout_s=30)
    log = up.log_tail(100_000)
    assert "started again while the fleet ran: {'router': 1, 'mapper': 1, 'api': 1, 'r1': 1}" in log, log[-3000:]
    exits = ast.literal_eval(re.search(r"stopped: exit codes (\{.*\})", log).group(1))
    assert exits == {"r1": 0, "r2": 0, "api": 0, "mapper": 0, "router": 0}, log[-3000:]
    progress = _progress(db)
    assert all(applied == last + 1 for applied, last in progress.values()), progress  # no seq missing
    _robot_sent(data, 1)
    ((r2_applied, _),) = [v for (robot, _), v in progress.items() if robot == "r2"]
    assert r2_applied == _robot_sent(data, 2) > 0


def test_up_gives_up_on_a_mapper_that_keeps_failing_and_stops_the_fleet_with_exit_1(tmp_path):
    """The map is overwritten with bytes that are no SQLite database and the mapper SIGKILLed: each
    start of it fails at once, so `up` starts it again 1, 2, 4 and 8 s after four quick exits in a
    row (0.5 s first, if the killed one had run 10 s or more), gives up at the fifth, names it with
    its log, and stops the fleet with exit 1."""
    data = tmp_path / "rollmap-data"
    api_port, router_port = free_tcp_port(), free_tcp_port()
    up = Child("up", rollmap_command("up", "--robots", "1", "--time-scale", str(TIME_SCALE), "--api-port",
                                     str(api_port), "--router-port", str(router_port), "--data-dir", str(data)),
               tmp_path / "up.log").start()
    try:
        up.wait_log(f"rollmap API: http://127.0.0.1:{api_port}", timeout_s=60)
        for wal in ("map.sqlite-wal", "map.sqlite-shm"):
            (data / wal).unlink(missing_ok=True)
        (data / "map.sqlite").write_bytes(b"no map here\n" * 100)
        _kill_child(router_port, "mapper")
        assert up.proc.wait(timeout=90) == 1, up.log_tail()
    finally:
        up.stop(timeout_s=30)
    log = up.log_tail(100_000)
    restart = r"mapper exited with code -?\d+ after [\d.]+ s; starting it again in ([\d.]+) s"
    waits = [float(w) for w in re.findall(restart, log)]
    assert waits[-4:] == [1.0, 2.0, 4.0, 8.0] and waits[:-4] in ([], [0.5]), log[-3000:]
    given_up = re.search(r"mapper exited 5 times in a row, each within 10 s of its start \(last exit code (\d+)\); "
                         r"not starting it again", log)
    assert given_up and given_up.group(1) != "0", log[-3000:]
    assert f"started again while the fleet ran: {{'mapper': {len(waits)}}}" in log
    assert (data / "logs" / "mapper.log").read_text().count("mapper ready") == 1  # no restart got that far


def _up(tmp_path, *argv, env=None, timeout_s=60):
    """``rollmap up`` on free ports with its data in tmp_path; the finished process."""
    ports = ["--api-port", str(free_tcp_port()), "--router-port", str(free_tcp_port())]
    return subprocess.run(rollmap_command("up", "--data-dir", str(tmp_path / "data"), *ports, *argv),
                          capture_output=True, text=True, timeout=timeout_s, env=env)


BAD_WORLDS = {
    "unknown terrain": ('default_terrain = "gravel"\n[[region]]\nterrain = "lava"\n'
                        "polygon = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]\n",
                        "field 'region.0.terrain': unknown terrain 'lava'"),
    "no regions": ('default_terrain = "gravel"\n', "field 'region': the world has no regions"),
    "missing": (None, "no such file"),
}


@pytest.mark.parametrize("case", BAD_WORLDS)
def test_up_refuses_a_bad_world_before_starting_anything(tmp_path, case):
    text, message = BAD_WORLDS[case]
    world = tmp_path / "world.toml"
    if text is not None:
        world.write_text(text)
    done = _up(tmp_path, "--robots", "2", "--world", str(world))
    assert done.returncode == 2, done.stderr
    assert f"rollmap up: {world}: {message}" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "data").exists()  # no router, mapper, API or robot was started


@pytest.mark.parametrize(("argv", "message"), [
    (["--speed", "-0.5"], "argument --speed: must be a finite number > 0, got '-0.5'"),
    (["--router-port", "99999"], "argument --router-port: must be a TCP port, 1 to 65535, got '99999'"),
    (["--api-port", "0"], "argument --api-port: must be a TCP port, 1 to 65535, got '0'"),
    (["--duration", "-5"], "argument --duration: must be a finite number > 0, got '-5'"),
    (["--time-scale", "-1"], "argument --time-scale: must be a finite number >= 0, got '-1'"),
    (["--window-s", "0"], "argument --window-s: must be a finite number > 0, got '0'"),
    (["--robots", "-1"], "argument --robots: must be a whole number >= 0, got '-1'"),
])
def test_up_refuses_out_of_range_numbers_naming_the_argument(parse_error, argv, message):
    assert message in parse_error(["up", *argv])


def test_up_refuses_a_router_port_another_process_listens_on(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(rollmap_command("up", "--data-dir", str(tmp_path / "data"), "--router-port", str(port)),
                              capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert f"rollmap up: --router-port {port}: another process already listens on 127.0.0.1:{port}" in done.stderr
    assert not (tmp_path / "data").exists()


@pytest.mark.parametrize("case", ["a file", "map is a directory"])
def test_up_refuses_an_unusable_data_dir_before_starting_anything(tmp_path, case):
    data = tmp_path / "data"
    if case == "a file":
        data.write_text("not a directory\n")
        message = f"rollmap up: --data-dir {data}: Not a directory"
    else:
        (data / "map.sqlite").mkdir(parents=True)
        message = f"rollmap up: --data-dir {data}: {data / 'map.sqlite'}: cannot open: Is a directory"
    done = _up(tmp_path, "--robots", "1")
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip() == message  # one line, no traceback
    assert "fleet up" not in done.stdout + done.stderr and not (tmp_path / "data" / "logs" / "router.log").exists()


def test_up_refuses_a_data_dir_whose_map_another_mapper_holds(tmp_path, service_children):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data = tmp_path / "data"
    router = Child("router", rollmap_command("router", "--listen", endpoint), tmp_path / "router.log")
    service_children.append(router.start())
    router.wait_tcp(port)
    mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(data / "map.sqlite")),
                   tmp_path / "mapper.log")
    service_children.append(mapper.start())
    mapper.wait_log("mapper ready", timeout_s=30)  # it holds the map now
    done = _up(tmp_path, "--robots", "1")
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip() == (f"rollmap up: --data-dir {data} is in use: another process (another fleet's "
                                   f"mapper?) holds {data / 'map.sqlite'}")
    assert not (data / "logs" / "router.log").exists()  # nothing was started
    assert mapper.running  # and the first fleet's mapper is untouched


def test_up_stops_with_an_error_when_its_router_does_not_start(tmp_path):
    bad_config = tmp_path / "zenoh.json5"
    bad_config.write_text("{ listen: ")
    done = _up(tmp_path, "--robots", "1", env={**os.environ, "ROLLMAP_ZENOH_CONFIG": str(bad_config)})
    assert done.returncode == 1, done.stdout + done.stderr
    out = done.stdout + done.stderr
    assert "router exited with code 2" in out
    assert f"rollmap router: $ROLLMAP_ZENOH_CONFIG {bad_config}: not valid JSON5: line 1, column 11: " in out
    assert "stopped: exit codes {'router': 2}" in out  # the mapper, API and robots never started
    assert "the map is kept" not in out and "stopped before the mapper wrote a map" in out
    assert not (tmp_path / "data" / "map.sqlite").exists()


def test_up_exits_2_when_every_robot_fails_on_a_configuration_it_could_not_check(tmp_path):
    """Each robot's outbox is a directory: `up` does not open the robots' outboxes, each robot refuses
    its own, and `up` stops the fleet with exit 2 instead of idling for its whole --duration."""
    data = tmp_path / "data"
    for k in (1, 2):
        (data / "outbox" / f"r{k}.sqlite").mkdir(parents=True)
    done = _up(tmp_path, "--robots", "2", "--duration", "120", timeout_s=100)
    out = done.stdout + done.stderr
    assert done.returncode == 2, out
    assert "every robot exited on its configuration (exit code 2)" in out
    assert "'r1': 2, 'r2': 2" in out and "'router': 0" in out
    assert f"rollmap robot: outbox {data / 'outbox' / 'r1.sqlite'}: " in (data / "logs" / "r1.log").read_text()


def test_evaluate_names_a_bad_world_or_a_missing_api_without_a_traceback(tmp_path, capsys):
    url = f"http://127.0.0.1:{free_tcp_port()}"
    for case, (text, message) in BAD_WORLDS.items():
        world = tmp_path / f"{case.replace(' ', '_')}.toml"
        if text is not None:
            world.write_text(text)
        assert main(["evaluate", "--api", url, "--world", str(world)]) == 2, case
        assert f"rollmap evaluate: {world}: {message}" in capsys.readouterr().err
    assert main(["evaluate", "--api", url]) == 1
    assert f"rollmap evaluate: --api {url}: " in capsys.readouterr().err
