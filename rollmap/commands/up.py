"""``rollmap up``: the whole fleet on one machine, no Docker.

Starts, each as its own process on loopback: the Zenoh router, the mapper (SQLite under
``--data-dir``), the HTTP API and N simulated robots, each driving lawnmower lanes over its own
strip of the world. Prints the API URL once it is ready. Once the fleet is up, a part that exits
on its own is started again as Compose would (`rollmap.restarts`): the router, the mapper and the
API whatever their exit, a robot only after a failure; one that keeps exiting soon after each start
is given up on, which for a service stops the fleet with exit 1. Ctrl-C, SIGTERM or the end of
``--duration`` stops the robots first (each waits for the mapper to acknowledge its durable
outbox, ``--data-dir/outbox/ID.sqlite``, until the 10 s stop timeout), then the API, the mapper
and the router, each with a timeout; the map stays in ``--data-dir`` for the next run.
"""

from __future__ import annotations

import argparse

from rollmap.argtypes import non_negative_float, non_negative_int, positive_float, tcp_port

SERVICES = ("router", "mapper", "api")
"""The fleet's services in start order; robots start after them and stop before them."""
ROBOT_CONFIG_ERROR = 2
"""`rollmap robot`'s exit code for a configuration it cannot run with (a bad file or argument)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    from services.logging_setup import add_logging_args

    p = subparsers.add_parser(
        "up",
        help="run router, mapper, API and N simulated robots on this machine",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--robots", type=non_negative_int, default=5, help="number of simulated robots (default 5)")
    p.add_argument("--world", default=None, help="world TOML the robots drive in (default: the twin's default world)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="wall seconds to run, then shut down (default: until Ctrl-C)")
    p.add_argument("--api-port", type=tcp_port, default=8080, help="HTTP port of the API (default 8080)")
    p.add_argument("--router-port", type=tcp_port, default=7447, help="Zenoh router port on 127.0.0.1 (default 7447)")
    p.add_argument("--data-dir", default="./rollmap-data", help="map database and logs (default ./rollmap-data)")
    p.add_argument("--time-scale", type=non_negative_float, default=1.0,
                   help="robot seconds per wall second for the simulated robots (default 1 = real time)")
    p.add_argument("--speed", type=positive_float, default=0.5, help="robots' cruise speed, m/s (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the robots' twins (robot k uses seed+k)")
    p.add_argument("--library", default=None, help="terrain library TOML the robots classify with "
                   "(default: the shipped fleet library, 2.5 s windows)")
    p.add_argument("--window-s", type=positive_float, default=None,
                   help="robots' steady window length, s (default 2.5; match the library's)")
    p.add_argument("--secure", action="store_true",
                   help="Zenoh authentication and access control with credentials kept in DATA_DIR/secrets "
                   "(made by `rollmap secrets init` on first use); API writes need DATA_DIR/secrets/api-token")
    add_logging_args(p)
    p.set_defaults(func=run)


def fleet_plan(args) -> list[tuple[str, list[str]]]:
    """(name, argv) of every process, in start order: router, mapper, api, robots.

    The world (against the terrain catalogue the robots use) and the library are read here, before
    anything starts: a bad one raises ValueError naming the file and field, where it would
    otherwise make every robot exit after the router, mapper and API are already up. The library is
    built into the robots' classifier, as each robot builds it: a file that loads but holds numbers
    the classifier cannot use (a std of 1e200) or features it does not know is refused here too.
    """
    from pathlib import Path

    from rollmap.commands.estimate import load_classifier
    from rollmap.commands.robot import DEFAULT_CLASSIFIER
    from rollmap.supervisor import rollmap_command
    from services.estimator.fleet_missions import fleet_strips, world_bounds
    from services.estimator.twin import load_terrains, load_world
    from services.security import SecretsLayout, robot_user

    world = load_world(args.world)
    world.compile(load_terrains())
    strips = fleet_strips(world_bounds(world), args.robots)
    if args.library is not None:
        load_classifier(args.library, DEFAULT_CLASSIFIER)
    endpoint = f"tcp/127.0.0.1:{args.router_port}"
    data = Path(args.data_dir)
    secrets = SecretsLayout(data / "secrets") if getattr(args, "secure", False) else None

    def auth(user: str) -> list[str]:
        return [] if secrets is None else ["--zenoh-credentials", str(secrets.credential_file(user))]

    plan = [
        ("router", rollmap_command("router", "--listen", endpoint,
                                   *([] if secrets is None else ["--zenoh-users", str(secrets.users_file)]))),
        ("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(data / "map.sqlite"), *auth("mapper"))),
        ("api", rollmap_command("api", "--connect", endpoint, "--host", "127.0.0.1", "--port", str(args.api_port),
                                *auth("api"))),
    ]
    mission_s = 600.0 if args.duration is None else args.duration * max(args.time_scale, 1.0) + 10.0
    for k, (x0, y0, x1, y1) in enumerate(strips, start=1):
        argv = rollmap_command(
            "robot", "--id", f"r{k}", "--connect", endpoint, f"--area={x0},{y0},{x1},{y1}",
            "--speed", str(args.speed), "--duration", str(mission_s), "--time-scale", str(args.time_scale),
            "--seed", str(args.seed + k), "--outbox", str(data / "outbox" / f"r{k}.sqlite"),
            *auth(robot_user(f"r{k}")),
        )
        if args.world is not None:
            argv += ["--world", str(args.world)]
        if args.library is not None:
            argv += ["--library", str(args.library)]
        if args.window_s is not None:
            argv += ["--window-s", str(args.window_s)]
        plan.append((f"r{k}", argv))
    return plan


def _robots(children: dict) -> list:
    """The robot children (every child that is not one of the SERVICES), in start order."""
    return [c for name, c in children.items() if name not in SERVICES]


def wants_restart(name: str, exit_code: int) -> bool:
    """Compose's restart policies (`rollmap.restarts`): a service runs again whatever its exit, a
    robot only after a failure, and not after an exit on its configuration, which another start
    would repeat; a robot that finished its mission (0) stays down."""
    return name in SERVICES or exit_code not in (0, ROBOT_CONFIG_ERROR)


def _given_up(ended) -> str:
    """The line that says a child (a `rollmap.restarts.Exit` with ``gave_up``) is not started again."""
    return (f"{ended.name} exited {ended.quick_exits} times in a row, each within {ended.stable_s:g} s of its "
            f"start (last exit code {ended.code}); not starting it again")


def _report_exit(log, ended, child) -> bool:
    """Log one child's exit (a `rollmap.restarts.Exit`) while the fleet runs. False for a service given
    up on, which is to stop the fleet (every exit of a check is logged first, then the fleet stops)."""
    if ended.restart_in_s is not None:
        log.warning("%s exited with code %s after %.1f s; starting it again in %.1f s. Its log ends:\n%s",
                    ended.name, ended.code, ended.uptime_s, ended.restart_in_s, child.log_tail(1500))
    elif ended.gave_up:
        if ended.name in SERVICES:
            return False
        log.error("%s:\n%s", _given_up(ended), child.log_tail())
    elif ended.code != 0:
        log.error("robot %s exited with %s:\n%s", ended.name, ended.code, child.log_tail())
    else:
        log.info("robot %s finished its mission", ended.name)
    return True


def claim_data_dir(data) -> str | None:
    """The error line when ``data`` (a Path) cannot hold this fleet's map and logs, or None.

    It is created (with ``logs/``) and must be writable, and its map must not be held by another
    process: an unusable directory failed with a traceback at the first child's log, and a second
    fleet on one data dir saw its mapper refuse the map only after its router was up. The map's lock
    is let go at once for the mapper to take. A missing map is nobody's, and is not created here (the
    mapper makes it; until then `up` reports that no map was written)."""
    import errno
    import os
    import sqlite3

    from services.sqlite_file import DatabaseInUseError, lock_exclusive

    map_path = data / "map.sqlite"
    try:
        (data / "logs").mkdir(parents=True, exist_ok=True)
        if not os.access(data, os.W_OK | os.X_OK):
            return f"--data-dir {data}: {os.strerror(errno.EACCES)}"
        if map_path.exists():
            os.close(lock_exclusive(map_path))
    except DatabaseInUseError:
        return f"--data-dir {data} is in use: another process (another fleet's mapper?) holds {map_path}"
    except OSError as exc:
        return f"--data-dir {data}: {exc.strerror}"
    except sqlite3.OperationalError as exc:  # the map cannot be opened: lock_exclusive names it and why
        return f"--data-dir {data}: {exc}"
    return None


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import sys
    import time
    from pathlib import Path

    from rollmap.restarts import Restarter
    from rollmap.supervisor import Child, ChildFailed, stop_together, tcp_port_in_use
    from services.logging_setup import configure_from_args
    from services.signals import stop_on_signals

    configure_from_args("up", args)
    try:
        plan = fleet_plan(args)
    except ValueError as exc:
        print(f"rollmap up: {exc}", file=sys.stderr)
        return 2
    for flag, port in (("--router-port", args.router_port), ("--api-port", args.api_port)):
        if tcp_port_in_use(port):
            print(f"rollmap up: {flag} {port}: another process already listens on 127.0.0.1:{port}", file=sys.stderr)
            return 2
    problem = claim_data_dir(Path(args.data_dir))
    if problem:
        print(f"rollmap up: {problem}", file=sys.stderr)
        return 2
    if args.secure:
        import os

        from services.security import CredentialsError, SecretsLayout, write_fleet_secrets

        secrets = SecretsLayout(Path(args.data_dir) / "secrets")
        try:
            write_fleet_secrets(secrets.root, [f"r{k}" for k in range(1, args.robots + 1)])
        except (CredentialsError, OSError) as exc:  # a kept secrets file it cannot use, a directory it cannot write
            print(f"rollmap up: --secure: {exc}", file=sys.stderr)
            return 2
        os.environ["ROLLMAP_API_TOKEN_FILE"] = str(secrets.api_token_file)  # the API child inherits it
    log = logging.getLogger("rollmap.up")
    data = Path(args.data_dir)
    logs = data / "logs"
    stop = stop_on_signals((signal.SIGINT, signal.SIGTERM, signal.SIGHUP))  # SIGHUP: its terminal or ssh closed

    children: dict[str, Child] = {}
    started = time.monotonic()
    api_url = f"http://127.0.0.1:{args.api_port}"
    status = 0
    restarter = Restarter(wants_restart)
    try:
        for name, argv in plan:
            if stop.is_set():
                break
            child = children[name] = Child(name, argv, logs / f"{name}.log").start()
            if name == "router":
                child.wait_tcp(args.router_port, abort=stop)
            elif name == "mapper":
                child.wait_log("mapper ready", timeout_s=30, abort=stop)
            elif name == "api" and child.wait_http_ok(f"{api_url}/readyz", timeout_s=30, abort=stop):
                print(f"rollmap API: {api_url}  (docs {api_url}/docs; logs in {logs})", flush=True)
        if not stop.is_set():
            log.info("fleet up: %d robots, map in %s", len(children) - len(SERVICES), data / "map.sqlite")
        while not stop.is_set():
            if args.duration is not None and time.monotonic() - started >= args.duration:
                break
            given_up = []
            for ended in restarter.check(children, time.monotonic(), stop):
                if not _report_exit(log, ended, children[ended.name]):
                    given_up.append(ended)
            if given_up:
                raise ChildFailed("\n".join(f"{_given_up(ended)}:\n{children[ended.name].log_tail()}"
                                             for ended in given_up))
            robots = _robots(children)
            if robots and all(c.proc.poll() == ROBOT_CONFIG_ERROR for c in robots):
                log.error("every robot exited on its configuration (exit code %d); stopping the fleet",
                          ROBOT_CONFIG_ERROR)
                status = 2
                break
            stop.wait(0.5)
    except ChildFailed as exc:
        log.error("%s", exc)
        status = 1
    finally:
        if restarter.waiting:
            log.warning("%s had exited and waited to start again when the fleet stopped; "
                        "their exit codes below are those of that exit", ", ".join(restarter.waiting))
        exits = stop_together(_robots(children), timeout_s=10.0)
        for name in reversed(SERVICES):  # the API, then the mapper, then the router
            if name in children:
                exits[name] = children[name].stop(timeout_s=10.0)
        log.info("stopped: exit codes %s", exits)
        if restarter.restarts:
            log.warning("started again while the fleet ran: %s", restarter.restarts)
        killed = [name for name, child in children.items() if child.killed]
        if killed:
            log.error("stopping took SIGKILL for %s (their last writes may be lost)", ", ".join(killed))
            status = status or 1
        map_path = data / "map.sqlite"
        if map_path.exists():
            print(f"rollmap up: stopped; the map is kept in {map_path}", flush=True)
        else:
            print(f"rollmap up: stopped before the mapper wrote a map ({map_path})", flush=True)
    return status
