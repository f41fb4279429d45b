"""How the service commands refuse what they cannot run with: one line on stderr naming the option or
file and the reason, exit 2, no traceback, and nothing started or written.

- A ``--zenoh-config`` file that is missing, not JSON5 or not a Zenoh config (or the same file given
  by ``$ROLLMAP_ZENOH_CONFIG``), and a ``--connect``/``--listen`` endpoint Zenoh cannot parse, for
  ``rollmap mapper``, ``api``, ``robot`` and ``router``: they ended in a Python traceback with
  Zenoh's multi-line parser text and the Rust source line that raised it (the router: on stdout).
- A config that parses but that ``zenoh.open`` refuses (a peer's listen port in use) is one line on
  stderr and exit 2 in the mapper, the API and the robot, not a traceback (Zenoh's own log, on
  stdout, may add its own line).
- ``rollmap robot``, ``sim`` and ``paper`` print their errors on stderr, as every other command does,
  not on stdout, where a caller reading the command's output took them for it.
- ``rollmap up --library`` builds the robots' classifier from the library before it starts anything,
  so a library that loads but that classifier cannot use is refused by ``up``, not by every robot
  after the router, mapper and API are up (a robot configuration ``up`` cannot check beforehand, its
  outbox, is in ``test_up.py``).

Every case runs the real command in its own process.
"""

from __future__ import annotations

import os
import socket
import subprocess

import pytest
import tomli_w

from rollmap.supervisor import free_tcp_port, rollmap_command
from services.estimator.fleet_library import FLEET_LIBRARY
from services.estimator.library import load_library
from services.estimator.outbox import Outbox

ENDPOINT_FORM = "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]"


def _refused(argv: list[str], *, env: dict | None = None, timeout_s: float = 60) -> str:
    """The one stderr line with which ``rollmap argv`` refuses to run (exit 2, nothing on stdout)."""
    done = subprocess.run(rollmap_command(*argv), capture_output=True, text=True, timeout=timeout_s,
                          env=None if env is None else {**os.environ, **env})
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stdout + done.stderr
    assert done.stdout == ""
    lines = done.stderr.splitlines()
    assert len(lines) == 1, done.stderr
    return lines[0]


def _zenoh_configs(tmp_path) -> dict:
    """(file, reason) of each kind of config file Zenoh cannot use."""
    not_json5 = tmp_path / "truncated.json5"
    not_json5.write_text('{ mode: "client",\n  connect: ')
    not_zenoh = tmp_path / "other.json5"
    not_zenoh.write_text('{ mode: "client", conect: { endpoints: ["tcp/127.0.0.1:7447"] } }')
    return {
        "missing": (tmp_path / "absent.json5", "No such file or directory (os error 2)"),
        "not JSON5": (not_json5, "not valid JSON5: line 2, column 12: expected "),
        "not a Zenoh config": (not_zenoh, "not a Zenoh config: line 1, column 19: unknown field `conect`, expected "),
    }


def _service_argv(command: str, tmp_path) -> list[str]:
    """``command`` with what it needs besides its Zenoh flags, its files in tmp_path."""
    if command == "mapper":
        return ["mapper", "--db", str(tmp_path / "map.sqlite")]
    if command == "robot":
        return ["robot", "--id", "r1", "--outbox", str(tmp_path / "r1.sqlite")]
    if command == "api":
        return ["api", "--port", str(free_tcp_port())]
    return ["router"]


@pytest.mark.parametrize("command", ["mapper", "api", "robot", "router"])
def test_an_unusable_zenoh_config_is_one_line_naming_option_file_and_reason(tmp_path, command):
    for case, (path, reason) in _zenoh_configs(tmp_path).items():
        line = _refused([*_service_argv(command, tmp_path), "--zenoh-config", str(path)])
        assert line.startswith(f"rollmap {command}: --zenoh-config {path}: {reason}"), case
        assert " at /" not in line and ".rs:" not in line, case  # no Rust source location
    assert not (tmp_path / "map.sqlite").exists() and not (tmp_path / "r1.sqlite").exists()  # nothing opened


def test_a_zenoh_config_from_the_environment_is_named_by_its_variable(tmp_path):
    path, reason = _zenoh_configs(tmp_path)["not JSON5"]
    line = _refused(_service_argv("mapper", tmp_path), env={"ROLLMAP_ZENOH_CONFIG": str(path)})
    assert line.startswith(f"rollmap mapper: $ROLLMAP_ZENOH_CONFIG {path}: {reason}")


@pytest.mark.parametrize("command", ["mapper", "api", "robot", "router"])
def test_an_endpoint_zenoh_cannot_parse_is_one_line_naming_the_option(tmp_path, command):
    flag = "--listen" if command == "router" else "--connect"
    line = _refused([*_service_argv(command, tmp_path), flag, "tcp/127.0.0.1:7447,tcp:7447"])
    assert line == f"rollmap {command}: {flag} tcp/127.0.0.1:7447,tcp:7447: {ENDPOINT_FORM}: tcp:7447"


def test_the_router_names_a_listen_endpoint_it_cannot_open_on_stderr():
    """Zenoh's own log (its WARN of the listener) goes to stdout: only rollmap's line is checked there."""
    done = subprocess.run(rollmap_command("router", "--listen", "tcp/127.0.0.1:99999"), capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.splitlines() == [
        "rollmap router: cannot start (--listen tcp/127.0.0.1:99999): invalid port value"]
    assert "rollmap router" not in done.stdout and "Traceback" not in done.stdout


@pytest.mark.parametrize("command", ["mapper", "api", "robot"])
def test_a_zenoh_config_that_parses_but_cannot_be_opened_is_one_error_line(tmp_path, command):
    """A peer config whose listen port another process holds parses, and only ``zenoh.open`` fails:
    that was a traceback (the API's out of uvicorn's startup, exit 3). The mapper and the API log
    the line (after uvicorn's startup lines), the robot prints it."""
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        config = tmp_path / "peer.json5"
        config.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:%d"]}, '
                          'scouting: {multicast: {enabled: false}}}' % port)
        done = subprocess.run(rollmap_command(*_service_argv(command, tmp_path), "--zenoh-config", str(config)),
                              capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stdout + done.stderr, done.stderr
    reason = f"Zenoh cannot open the session: Can not create a new TCP listener bound to tcp/127.0.0.1:{port}: "
    [line] = [line for line in done.stderr.splitlines() if reason in line]
    assert "Address already in use" in line and ".rs:" not in line, line
    assert not (tmp_path / "map.sqlite").exists()  # the map is opened only with a session


def test_robot_errors_are_one_line_on_stderr(tmp_path):
    """Each of the robot's refusals: a bad source, an outbox it cannot open, a run id its outbox
    already holds, and a metrics port it cannot bind (inside its run, with the outbox open)."""
    outbox = tmp_path / "r1.sqlite"
    assert _refused(["robot", "--id", "r1", "--source", "replay", "--log", str(tmp_path / "no.csv"),
                     "--outbox", str(outbox)]) == f"rollmap robot: {tmp_path / 'no.csv'}: no such log file"
    assert _refused(["robot", "--id", "r1", "--outbox", str(tmp_path)]) == (
        f"rollmap robot: outbox {tmp_path}: {tmp_path}: cannot open: Is a directory")
    box = Outbox(outbox)
    box.add("run-a", 0, b"an observation of an earlier run-a")
    box.close()
    assert _refused(["robot", "--id", "r1", "--run-id", "run-a", "--outbox", str(outbox)]).startswith(
        f"rollmap robot: run id 'run-a' already has observations in outbox {outbox} (1 unacknowledged)")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert _refused(["robot", "--id", "r1", "--run-id", "run-b", "--outbox", str(outbox), "--metrics-port",
                         str(port), "--connect", f"tcp/127.0.0.1:{free_tcp_port()}"]) == (
            f"rollmap robot: --metrics-port {port}: Address already in use")


def test_sim_and_paper_errors_are_one_line_on_stderr(tmp_path):
    missing = tmp_path / "absent.toml"
    assert _refused(["sim", "--mission", str(missing), "--out", str(tmp_path / "run")]) == (
        f"rollmap sim: {missing}: no such file")
    assert _refused(["paper", "--profile", str(missing), "--out", str(tmp_path / "paper")]) == (
        f"rollmap paper: {missing}: no such file")
    assert not (tmp_path / "run").exists() and not (tmp_path / "paper").exists()


def _library(tmp_path, change) -> str:
    doc = load_library(FLEET_LIBRARY).model_dump(exclude_none=True)
    change(doc)
    path = tmp_path / "library.toml"
    path.write_text(tomli_w.dumps(doc))
    return str(path)


def _huge_mean(doc: dict) -> None:
    doc["terrains"]["gravel"]["feature_mean"][0] = 1e308


def _renamed_features(doc: dict) -> None:
    doc["feature_names"] = [f"feature_{k}" for k in range(len(doc["feature_names"]))]


def _not_a_label(doc: dict) -> None:
    doc["terrains"]["Wet Gravel"] = doc["terrains"].pop("gravel")


@pytest.mark.parametrize(("change", "message"), [
    (_huge_mean, "terrain 'gravel': feature_mean is too large for the rich classifier: "),
    (_renamed_features, "library feature_names ['feature_0', "),
    (_not_a_label, "Value error, terrains.Wet Gravel is not a terrain label the robots can send "),
], ids=["mean-1e308", "unknown-features", "terrain-not-a-label"])
def test_up_refuses_a_library_its_robots_cannot_classify_with_before_starting_anything(tmp_path, change, message):
    library = _library(tmp_path, change)
    data = tmp_path / "data"
    line = _refused(["up", "--robots", "2", "--library", library, "--data-dir", str(data),
                     "--api-port", str(free_tcp_port()), "--router-port", str(free_tcp_port())])
    assert line.startswith(f"rollmap up: {library}: {message}")
    assert not data.exists()  # no router, mapper, API or robot was started
    # the robot itself refuses it with the same words
    assert _refused(["robot", "--id", "r1", "--library", library, "--outbox", str(tmp_path / "r1.sqlite")]) == (
        line.replace("rollmap up: ", "rollmap robot: ", 1))
