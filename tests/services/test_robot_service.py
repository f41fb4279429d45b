"""The robot service: the pure RobotRun on the twin, then real `rollmap robot` processes on Zenoh."""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import time

import httpx
import numpy as np
import pytest

from rollmap.supervisor import Child, rollmap_command, wait_until
from schemas.base import WireError
from schemas.robot import Pose, RobotStatus, TerrainObservation, TorqueBatch
from services.estimator.fleet_missions import lawnmower_mission
from services.estimator.pipeline import Estimator
from services.estimator.profile import load_profile
from services.estimator.service import MAPPING_WINDOWS, RobotConfig, RobotRun, sim_chunks
from services.mapper.plausibility import MAX_CR, MIN_CR, check_plausible
from services.estimator.twin import Twin, straight_mission
from services.metrics import parse_text

TAR_ROAD_CR = 0.020  # terrains.toml
START = (3.0, -2.0, math.pi / 2)


@pytest.fixture(scope="module")
def tar_road_run():
    """A 6 m straight at 0.4 m/s on tar road, started at map pose START, through RobotRun."""
    profile = load_profile()
    twin = Twin(profile, straight_mission(0.4, distance_m=6.0), world="tar_road", seed=3, start_pose=START)
    run = RobotRun(profile, RobotConfig("r1", "run-a", start_pose=START, pose_rate_hz=10.0), None)
    messages = [run.status("starting")]
    for chunk in sim_chunks(twin, 100):
        messages += run.feed(*chunk)
    messages += run.finish()
    return profile, messages


def _of(messages, kind, model):
    if kind == "torque":
        return [TorqueBatch.from_bytes(p) for k, p in messages if k == kind]
    return [model.model_validate_json(p) for k, p in messages if k == kind]


def test_observations_carry_the_terrain_cr_and_the_map_placement(tar_road_run):
    profile, messages = tar_road_run
    obs = _of(messages, "observation", TerrainObservation)
    assert len(obs) >= 4  # 6 m at 0.4 m/s: ~13 s of cruise in windows of at most 2.5 s
    assert [o.seq for o in obs] == list(range(len(obs)))
    for o in obs:
        assert o.cr == pytest.approx(TAR_ROAD_CR, rel=0.10)
        assert o.label == "unknown" and o.probabilities == {"unknown": 1.0}  # no classifier given
        assert 2.0 <= o.t_end_s - o.t_start_s <= 2.5
        assert o.speed_mps == pytest.approx(0.4, rel=0.02)
        # eq. (6) per wheel: tau = C_r R N_w
        assert o.left.mean_torque_nm == pytest.approx(o.left.cr * 0.075 * profile.normal_load_n("left"), rel=1e-9)
        # The odom path runs along odom +x; map->odom (3, -2, +90 deg) puts it along map +y at x = 3.
        path = o.path_map_m()
        assert np.allclose(path[:, 0], 3.0, atol=0.02)
        assert path[-1, 1] > path[0, 1] > -2.0
    assert abs(sum(o.distance_m for o in obs) - 6.0) < 2.0


def test_poses_torques_and_status_follow_the_run(tar_road_run):
    profile, messages = tar_road_run
    poses = _of(messages, "pose", Pose)
    torques = _of(messages, "torque", None)
    statuses = _of(messages, "status", RobotStatus)
    duration_s = torques[-1].start_time_s + len(torques[-1].torque_nm) * profile.timing.sample_period_s
    assert len(poses) == pytest.approx(duration_s * 10.0, abs=2)  # 10 Hz
    assert [p.seq for p in poses] == list(range(len(poses)))
    assert poses[-1].x_m == pytest.approx(6.0, abs=0.06)  # 1 % of distance (dead reckoning)
    assert poses[-1].map_to_odom.x_m == 3.0 and poses[-1].frame_id == "r1/odom"
    # One torque batch per 50 ms chunk, contiguous in time, float32 rolling torque.
    assert all(len(t.torque_nm) == 100 for t in torques[:-1])
    starts = np.array([t.start_time_s for t in torques])
    assert np.allclose(np.diff(starts), 0.05)
    cruise = np.concatenate([t.torque_nm for t in torques[len(torques) // 3 : len(torques) // 2]])
    assert cruise.mean() == pytest.approx(TAR_ROAD_CR * 0.075 * 52.97, rel=0.1)
    assert statuses[0].state == "starting" and {"driving", "idle"} <= {s.state for s in statuses}
    assert statuses[-1].samples_processed > 0


def test_a_window_the_mapper_would_refuse_is_not_published_and_spends_no_seq():
    """Braking downhill gives a C_r of -0.26: inside the schema's [-1, 2], below the mapper's
    plausible MIN_CR. The robot runs the mapper's own check (`check_plausible`) before it gives the
    window a seq, so it counts the window as rejected and the next one takes that seq; published, it
    was refused by the mapper and, never acknowledged, blocked every later acknowledgement."""
    profile = load_profile()
    twin = Twin(profile, straight_mission(0.4, distance_m=4.0), world="tar_road", seed=3)
    estimator = Estimator(profile, window_config=MAPPING_WINDOWS)
    windows = [w for chunk in sim_chunks(twin, 100) for w in estimator.feed(*chunk).windows]
    windows += estimator.finish()
    assert len(windows) >= 2 and MIN_CR <= windows[0].cr <= MAX_CR
    doc = json.loads(RobotRun(profile, RobotConfig("r1", "probe"), None).observation(windows[0]).to_json_bytes())
    valid = TerrainObservation.model_validate_json(json.dumps({**doc, "cr": -0.26}))  # the schema takes it
    with pytest.raises(WireError, match=r"cr -0.26 is outside \[-0.2, 1\]"):
        check_plausible(valid)
    run = RobotRun(profile, RobotConfig("r1", "run-a"), None)
    downhill = dataclasses.replace(windows[0], cr=-0.26)
    assert run.observation(downhill) is None and run.windows_rejected == 1
    published = [run.observation(w) for w in windows]
    assert [o.seq for o in published] == list(range(len(windows)))  # seq 0 was not spent on the refused one
    assert run.observations_published == len(windows)


def test_lawnmower_lanes_stay_inside_the_strip():
    strip = (-20.0, -12.0, 20.0, -4.0)
    mission, start = lawnmower_mission(strip, speed_mps=0.5, lane_spacing_m=4.0, duration_s=300.0)
    assert start == (-18.5, -10.5, 0.0)
    profile = load_profile()
    twin = Twin(profile, mission, world="polished_cement", start_pose=start, seed=0)
    twin_log, truth = twin.step(int(200.0 / profile.timing.sample_period_s))
    assert truth.x_m.min() > strip[0] + 1.0 and truth.x_m.max() < strip[2] - 1.0
    assert truth.y_m.min() > strip[1] + 1.0 and truth.y_m.max() < strip[3] - 1.0
    assert truth.y_m.max() - truth.y_m.min() > 4.5  # it stepped to the next lane


def test_random_straights_stay_inside_the_bounds():
    from services.estimator.fleet_missions import random_mission

    bounds = (-10.0, -10.0, 10.0, 10.0)
    mission = random_mission(bounds, (0.0, 0.0, 0.0), seed=4, duration_s=90.0)
    assert mission == random_mission(bounds, (0.0, 0.0, 0.0), seed=4, duration_s=90.0)  # seeded
    profile = load_profile()
    _, truth = Twin(profile, mission, world="tar_road", seed=0).step(int(90.0 / profile.timing.sample_period_s))
    assert truth.x_m.min() > -9.0 and truth.x_m.max() < 9.0
    assert truth.y_m.min() > -9.0 and truth.y_m.max() < 9.0
    assert np.hypot(truth.x_m[-1], truth.y_m[-1]) > 1.0  # it went somewhere


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"speed_mps": -0.5}, "speed_mps must be a finite number > 0, got -0.5"),
    ({"speed_mps": 0.0}, "speed_mps must be a finite number > 0, got 0.0"),
    ({"lane_spacing_m": 0.0}, "lane_spacing_m must be a finite number > 0, got 0.0"),
    ({"duration_s": math.inf}, "duration_s must be a finite number > 0, got inf"),
])
def test_lawnmower_refuses_a_speed_or_spacing_that_would_never_fill_the_duration(kwargs, message):
    with pytest.raises(ValueError, match=message):
        lawnmower_mission((-20.0, -12.0, 20.0, -4.0), **{"duration_s": 5.0, **kwargs})


def test_random_straights_refuse_a_negative_speed():
    from services.estimator.fleet_missions import random_mission

    with pytest.raises(ValueError, match="speed_mps must be a finite number > 0, got -0.5"):
        random_mission((-10.0, -10.0, 10.0, 10.0), (0.0, 0.0, 0.0), seed=4, speed_mps=-0.5, duration_s=5.0)


@pytest.mark.parametrize("flag", ["--speed", "--lane-spacing", "--duration", "--window-s", "--pose-rate"])
def test_robot_refuses_zero_negative_and_non_finite_numbers_naming_the_argument(parse_error, flag):
    for value in ("0", "-0.5", "nan", "inf"):
        assert f"argument {flag}: must be a finite number > 0, got '{value}'" in parse_error(
            ["robot", "--id", "r1", flag, value])


@pytest.mark.parametrize("flag", ["--time-scale", "--drain-timeout"])
def test_robot_refuses_negative_times_naming_the_argument(parse_error, flag):
    assert f"argument {flag}: must be a finite number >= 0, got '-1'" in parse_error(["robot", "--id", "r1", flag, "-1"])


def _scrape(port: int) -> dict[str, float]:
    """GET /metrics of a service; {metric name: value} summed over label sets (0 if it fails)."""
    try:
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2.0).text
    except httpx.HTTPError:
        return collections.defaultdict(float)
    values: dict[str, float] = collections.defaultdict(float)
    for series, value in parse_text(text).items():
        values[series.split("{", 1)[0]] += value
    return values


def _poll(fn, timeout_s: float, child: Child | None = None):
    """wait_until, failing at once if ``child`` exits with an error meanwhile."""
    def check():
        if child is not None and child.proc.poll() not in (None, 0):
            pytest.fail(f"{child.name} exited with {child.proc.returncode}:\n{child.log_tail()}")
        return fn()
    return wait_until(check, timeout_s=timeout_s, every_s=0.25)


def test_robot_process_is_online_while_it_runs_and_its_windows_reach_the_map(
    zenoh_router, mapper_service, api_server, service_children, tmp_path, free_port
):
    metrics_port = free_port
    robot = Child(
        "robot",
        rollmap_command("robot", "--id", "r5", "--run-id", "run-r5", "--connect", zenoh_router,
                        "--world", "tar_road", "--classifier", "none", "--area", "0,0,20,6",
                        "--duration", "30", "--time-scale", "3", "--outbox", str(tmp_path / "r5.sqlite"),
                        "--metrics-port", str(metrics_port)),
        tmp_path / "robot.log",
    )
    service_children.append(robot.start())
    online = _poll(lambda: httpx.get(f"{api_server}/v1/robots/r5").status_code == 200
                   and httpx.get(f"{api_server}/v1/robots/r5").json()["online"], timeout_s=30, child=robot)
    assert online, robot.log_tail()
    view = _poll(lambda: (v := httpx.get(f"{api_server}/v1/robots/r5").json())["current_terrain"] and v,
                 timeout_s=20)
    assert view["current_terrain"] == "unknown" and view["current_cr"] == pytest.approx(TAR_ROAD_CR, rel=0.15)
    assert view["map_pose"]["y_m"] == pytest.approx(1.5, abs=0.2)  # first lane: strip y0 + margin
    metrics = _poll(lambda: (m := _scrape(metrics_port))["rollmap_robot_observations_acked_total"] >= 2 and m,
                    timeout_s=20, child=robot)
    assert metrics, _scrape(metrics_port)
    # --time-scale 3: three robot seconds per wall second (the pacer holds it; the twin is faster)
    assert metrics["rollmap_robot_realtime_factor"] == pytest.approx(3.0, rel=0.15)
    # one sample per 500 us tick (the profile's timing) of robot time so far, give or take a 50 ms chunk
    assert metrics["rollmap_robot_samples_processed_total"] == pytest.approx(
        metrics["rollmap_robot_time_seconds"] / 0.0005, abs=100)
    assert metrics["rollmap_robot_observations_published_total"] >= metrics["rollmap_robot_observations_acked_total"]
    assert metrics["rollmap_robot_windows_rejected_total"] == 0 and metrics["process_resident_memory_bytes"] > 0
    assert robot.proc.wait(timeout=60) == 0
    assert _poll(lambda: not httpx.get(f"{api_server}/v1/robots/r5").json()["online"], timeout_s=10)
    stats = _poll(lambda: [r for r in httpx.get(f"{api_server}/v1/runs").json()["runs"]
                           if r["run_id"] == "run-r5" and r["observations"] >= 5], timeout_s=10)
    assert stats, "the robot's observations never reached the mapper"
    cells = httpx.get(f"{api_server}/v1/map/cells", params={"bbox": "0,0,20,6"}).json()["cells"]
    assert cells and all(c["cr_mean"] == pytest.approx(TAR_ROAD_CR, rel=0.15) for c in cells)


@pytest.fixture(scope="module")
def gravel_log(tmp_path_factory):
    """An 8 m straight on gravel as a robot log, and the observations RobotRun makes of it offline."""
    from services.estimator.classify import TerrainClassifier
    from services.estimator.fleet_library import FLEET_LIBRARY
    from services.estimator.library import load_library
    from services.estimator.logio import write_log
    from services.estimator.service import replay_chunks
    from services.estimator.twin import simulate

    profile = load_profile()
    robot_log, _ = simulate(profile, straight_mission(0.5, distance_m=8.0), world="gravel", seed=5)
    path = write_log(tmp_path_factory.mktemp("log") / "gravel.rmlog", robot_log,
                     sample_period_s=profile.timing.sample_period_s)
    offline = RobotRun(profile, RobotConfig("r6", "run-r6", start_pose=(1.0, 2.0, 0.0)),
                       TerrainClassifier(load_library(FLEET_LIBRARY), smooth=False))
    expected = [TerrainObservation.model_validate_json(p)
                for chunk in replay_chunks(path, 100, profile) for k, p in offline.feed(*chunk) if k == "observation"]
    expected += [TerrainObservation.model_validate_json(p) for _, p in offline.finish()]
    return path, expected


def test_replayed_log_reaches_the_map_window_for_window(api_server, mapper_service, zenoh_router,
                                                        service_children, tmp_path, gravel_log):
    path, expected = gravel_log
    assert len(expected) >= 3 and all(o.label == "gravel" for o in expected)

    robot = Child("robot", rollmap_command("robot", "--id", "r6", "--run-id", "run-r6", "--connect", zenoh_router,
                                           "--source", "replay", "--log", str(path), "--time-scale", "0",
                                           "--start-pose", "1,2,0", "--outbox", str(tmp_path / "r6.sqlite")),
                  tmp_path / "robot.log")
    service_children.append(robot.start())
    assert robot.proc.wait(timeout=60) == 0, robot.log_tail()
    runs = _poll(lambda: [r for r in httpx.get(f"{api_server}/v1/runs").json()["runs"]
                          if r["run_id"] == "run-r6" and r["observations"] == len(expected)], timeout_s=30)
    assert runs, httpx.get(f"{api_server}/v1/runs").json()
    stats = httpx.get(f"{api_server}/v1/runs/run-r6/stats").json()
    assert {g["label"] for g in stats["groups"]} == {"gravel"}
    cells = httpx.get(f"{api_server}/v1/map/cells", params={"bbox": "0,0,12,4"}).json()["cells"]
    assert cells and {c["label"] for c in cells} == {"gravel"}
    assert all(abs((c["iy"] + 0.5) * 0.25 - 2.0) <= 0.25 for c in cells)  # along map y = 2


def test_observations_wait_in_the_outbox_for_a_mapper_across_robot_restarts(
    zenoh_router, api_server, service_children, tmp_path, gravel_log
):
    from services.estimator.outbox import Outbox

    path, expected = gravel_log
    outbox = tmp_path / "r7.sqlite"

    def robot(run_id: str, drain_timeout_s: float) -> Child:
        argv = rollmap_command("robot", "--id", "r7", "--run-id", run_id, "--connect", zenoh_router, "--source",
                               "replay", "--log", str(path), "--time-scale", "0", "--start-pose", "1,2,0",
                               "--outbox", str(outbox), "--drain-timeout", str(drain_timeout_s))
        child = Child(f"robot-{run_id}", argv, tmp_path / f"robot-{run_id}.log")
        service_children.append(child.start())
        return child

    first = robot("run-a", 1.0)  # no mapper yet: nothing is acknowledged
    assert first.proc.wait(timeout=60) == 0, first.log_tail()
    assert "kept in" in first.log_tail() and "run run-a: %d" % len(expected) in first.log_tail()
    box = Outbox(outbox)
    assert box.pending_runs() == {"run-a": (len(expected), 0, len(expected) - 1)}
    box.close()

    mapper = Child("mapper", rollmap_command("mapper", "--connect", zenoh_router, "--db", str(tmp_path / "map.sqlite")),
                   tmp_path / "mapper.log")
    service_children.append(mapper.start())
    mapper.wait_log("mapper ready", timeout_s=30)
    second = robot("run-b", 30.0)  # the restarted robot re-sends run-a, then drives run-b
    assert second.proc.wait(timeout=90) == 0, second.log_tail()
    box = Outbox(outbox)
    assert box.pending_runs() == {} and box.acked_seq("run-a") == box.acked_seq("run-b") == len(expected) - 1
    box.close()
    runs = {r["run_id"]: r["observations"] for r in httpx.get(f"{api_server}/v1/runs").json()["runs"]}
    assert runs == {"run-a": len(expected), "run-b": len(expected)}


def test_a_bad_log_is_an_error_naming_the_file_and_line(zenoh_router, service_children, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,current_ref_left_a,current_ref_right_a,encoder_left_counts,encoder_right_counts\n"
                   "0.0,0.1,0.1,0,0\n0.0005,0.1,oops,1,1\n")
    robot = Child("robot", rollmap_command("robot", "--id", "r8", "--connect", zenoh_router, "--source", "replay",
                                           "--log", str(bad), "--time-scale", "0", "--outbox", str(tmp_path / "r8.sqlite")),
                  tmp_path / "robot.log")
    service_children.append(robot.start())
    assert robot.proc.wait(timeout=60) == 2
    message = robot.log_tail()
    assert "bad.csv" in message and "line 3" in message, message


def test_a_live_stream_over_tcp_reaches_the_map_across_a_garbled_row_and_lost_rows(
    api_server, mapper_service, zenoh_router, service_children, tmp_path, gravel_log, free_port
):
    import socket

    from services.estimator.logio import read_log, write_log

    path, expected = gravel_log
    lines = write_log(tmp_path / "gravel.csv", read_log(path)).read_bytes().splitlines(keepends=True)
    mid = len(lines) // 2
    stream = b"".join(lines[:mid] + [b"0.1,0.2,0.3\n"] + lines[mid + 100:])  # a cut row, then 50 ms lost
    metrics_port = free_port
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(30)
        link = f"tcp:127.0.0.1:{server.getsockname()[1]}"
        robot = Child("robot", rollmap_command("robot", "--id", "r9", "--run-id", "run-r9", "--connect", zenoh_router,
                                               "--source", "live", "--live-input", link, "--start-pose", "1,2,0",
                                               "--outbox", str(tmp_path / "r9.sqlite"),
                                               "--metrics-port", str(metrics_port)),
                      tmp_path / "robot.log")
        service_children.append(robot.start())
        connection, _ = server.accept()
        with connection:
            for k in range(0, len(stream), 64 * 1024):  # the robot's link, a burst every 10 ms
                connection.sendall(stream[k:k + 64 * 1024])
                time.sleep(0.01)
            metrics = _poll(lambda: (m := _scrape(metrics_port))["rollmap_robot_samples_processed_total"]
                            == len(lines) - 1 - 100 and m, timeout_s=30, child=robot)
            assert metrics, robot.log_tail()
            assert metrics["rollmap_robot_input_rows_rejected_total"] == 1
            assert metrics["rollmap_robot_input_discontinuities_total"] == 1
        assert robot.proc.wait(timeout=60) == 0, robot.log_tail()  # the link closed: the run ends
    assert "line %d: expected 5 comma-separated fields" % (mid + 1) in robot.log_tail()
    assert "samples_lost" in robot.log_tail() and "100 samples lost" in robot.log_tail()
    runs = _poll(lambda: [r for r in httpx.get(f"{api_server}/v1/runs").json()["runs"]
                          if r["run_id"] == "run-r9" and r["observations"] >= len(expected) - 2], timeout_s=30)
    assert runs, httpx.get(f"{api_server}/v1/runs").json()
    cells = httpx.get(f"{api_server}/v1/map/cells", params={"bbox": "0,0,12,4"}).json()["cells"]
    assert cells and {c["label"] for c in cells} == {"gravel"}
    assert all(abs((c["iy"] + 0.5) * 0.25 - 2.0) <= 0.25 for c in cells)  # along map y = 2
