"""The stack pieces of the fault tests, each a real process as in production: router, mapper, the real
simulated robot (``rollmap robot --source sim``) and the robot stand-in (`replay_robot.py`, which
publishes a synthetic seeded drive at a chosen rate), optionally inside a network namespace (an argv
``prefix``)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from rollmap.supervisor import Child, free_tcp_port, rollmap_command

REPLAY_ROBOT = Path(__file__).with_name("replay_robot.py")


def router_child(tmp: Path, port: int, *extra_listen: str, prefix: list[str] | None = None) -> Child:
    listen = [a for ep in (f"tcp/127.0.0.1:{port}", *extra_listen) for a in ("--listen", ep)]
    return Child("router", [*(prefix or []), *rollmap_command("router", *listen)], tmp / "router.log")


def mapper_child(tmp: Path, endpoint: str, db: Path, *, prefix: list[str] | None = None, name: str = "mapper") -> Child:
    return Child(name, [*(prefix or []), *rollmap_command("mapper", "--connect", endpoint, "--db", str(db))],
                 tmp / f"{name}.log")


def start_router(children: list[Child], tmp: Path, port: int) -> tuple[Child, str]:
    """A router on 127.0.0.1:``port``, started and listening, and its endpoint."""
    router = router_child(tmp, port).start()
    children.append(router)
    router.wait_tcp(port)
    return router, f"tcp/127.0.0.1:{port}"


def start_mapper(children: list[Child], tmp: Path, endpoint: str, db: Path) -> Child:
    """A mapper on ``endpoint`` storing into ``db``, started and serving."""
    mapper = mapper_child(tmp, endpoint, db).start()
    children.append(mapper)
    mapper.wait_log("mapper ready")
    return mapper


def start_api(children: list[Child], tmp: Path, endpoint: str) -> tuple[Child, str]:
    """An API on ``endpoint``, started and answering, and its base URL."""
    port = free_tcp_port()
    api = Child("api", rollmap_command("api", "--connect", endpoint, "--host", "127.0.0.1", "--port", str(port)),
                tmp / "api.log")
    url = f"http://127.0.0.1:{port}"
    children.append(api.start())
    api.wait_http_ok(f"{url}/healthz")
    return api, url


def robot_child(tmp: Path, endpoint: str, robot: str, count: int, rate: float, seed: int, *,
                prefix: list[str] | None = None, stay: bool = False, row_y: float = 0.0) -> Child:
    argv = [sys.executable, str(REPLAY_ROBOT), "--connect", endpoint, "--robot", robot, "--run", f"{robot}-run",
            "--outbox", str(tmp / f"{robot}.outbox"), "--count", str(count), "--rate", str(rate),
            "--seed", str(seed), "--row-y", str(row_y)]
    return Child(robot, [*(prefix or []), *argv, *(["--stay"] if stay else [])], tmp / f"{robot}.log")


def sim_robot_child(tmp: Path, endpoint: str, robot: str, run_id: str, *, seed: int, area: str, duration_s: float,
                    time_scale: float, outbox: Path, prefix: list[str] | None = None, name: str | None = None) -> Child:
    """``rollmap robot --source sim``: the twin drives a seeded lawnmower mission over ``area``."""
    argv = rollmap_command("robot", "--id", robot, "--run-id", run_id, "--connect", endpoint, "--source", "sim",
                           "--seed", str(seed), f"--area={area}", "--duration", str(duration_s),
                           "--time-scale", str(time_scale), "--outbox", str(outbox), "--drain-timeout", "90")
    name = name or robot
    return Child(name, [*(prefix or []), *argv], tmp / f"{name}.log")


def robot_result(child: Child, timeout_s: float) -> dict:
    """The JSON summary line the robot stand-in prints once its outbox drained (or gave up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in child.log_tail(100_000).splitlines():
            if line.startswith("{"):
                return json.loads(line)
        time.sleep(0.2)
    raise AssertionError(f"{child.name} printed no summary in {timeout_s} s:\n{child.log_tail()}")
