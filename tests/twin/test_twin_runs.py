"""Twin runs: determinism, chunking, terrain regions, missions, world and mission files, the CLI."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rollmap.cli import main
from services.estimator.logio import RobotLog, read_log
from services.estimator.profile import load_profile
from services.estimator.twin import (
    GroundTruth, Mission, Segment, Twin, TwinFileError, load_mission, load_terrains, load_world, simulate,
    square_mission, straight_mission,
)
from services.estimator.twin.terrain import DEFAULT_TERRAINS
from services.estimator.twin.twin import MAX_STEP_SAMPLES
from services.estimator.twin.world import WORLD_DIR

PROFILE = load_profile()
CATALOGUE = load_terrains()
HALF_TRACK = PROFILE.body.track_width_m / 2


def _equal(a, b) -> bool:
    return all(
        np.array_equal(getattr(a, f.name), getattr(b, f.name))
        for f in dataclasses.fields(a)
        if f.name != "source"
    )


def test_same_seed_same_run_other_seed_other_noise():
    mission = straight_mission(0.3, 1.0)
    log_a, truth_a = simulate(PROFILE, mission, seed=7)
    log_b, truth_b = simulate(PROFILE, mission, seed=7)
    log_c, truth_c = simulate(PROFILE, mission, seed=8)
    assert _equal(log_a, log_b) and _equal(truth_a, truth_b)
    assert not np.array_equal(log_a.current_ref_a, log_c.current_ref_a)
    assert not np.array_equal(truth_a.texture_torque_nm, truth_c.texture_torque_nm)
    # the noise changes the details, not the physics: both runs end 1 m on
    assert truth_c.x_m[-1] == pytest.approx(truth_a.x_m[-1], abs=0.01)


def test_chunked_run_equals_whole_run_bit_for_bit():
    mission = square_mission(1.0, 0.3)
    whole_log, whole_truth = simulate(PROFILE, mission, seed=5)
    twin = Twin(PROFILE, mission, seed=5)
    logs, truths = [], []
    for n in [1, 7, 1000, 12345, 3, 10**9]:
        log, truth = twin.step(n)
        logs.append(log)
        truths.append(truth)
    assert twin.done and twin.samples_done == len(whole_log)
    assert len(twin.step(100)[0]) == 0
    assert _equal(RobotLog.concatenate(logs), whole_log)
    assert _equal(GroundTruth.concatenate(truths), whole_truth)


def test_terrain_under_each_wheel_switches_at_the_region_boundary():
    """Fig. 13: driving east across x = 5 m from polished cement onto rubber carpet."""
    world = load_world(WORLD_DIR / "two_surfaces.toml")
    log, truth = simulate(PROFILE, straight_mission(0.2, 10.0), world=world, seed=1)
    names = np.array(CATALOGUE.names)
    for i, side in enumerate((HALF_TRACK, -HALF_TRACK)):
        contact_x = truth.x_m - side * np.sin(truth.yaw_rad)
        contact_y = truth.y_m + side * np.cos(truth.yaw_rad)
        index = truth.terrain_left_index if i == 0 else truth.terrain_right_index
        np.testing.assert_array_equal(index, world.terrain_at(CATALOGUE, contact_x, contact_y))
        expected = np.where(contact_x >= 5.0, "rubber_carpet", "polished_cement")
        np.testing.assert_array_equal(names[index], expected)
        switch = int(np.argmax(index != index[0]))
        assert contact_x[switch - 1] < 5.0 <= contact_x[switch]
        # the true rolling torque steps from R C_r N_w of one surface to the other's
        rcn = PROFILE.body.wheel_radius_m * PROFILE.normal_load_n("left")
        before = truth.rolling_torque_nm[switch - 20000 : switch - 2000, i].mean()
        after = truth.rolling_torque_nm[switch + 2000 : switch + 20000, i].mean()
        assert before == pytest.approx(rcn * CATALOGUE.cr[CATALOGUE.index("polished_cement")], rel=0.1)
        assert after == pytest.approx(rcn * CATALOGUE.cr[CATALOGUE.index("rubber_carpet")], rel=0.1)
    assert list(truth.terrain_left[[0, -1]]) == ["polished_cement", "rubber_carpet"]


def test_default_world_has_five_terrains_and_later_regions_win():
    world = load_world()
    assert world.frame_id == "map" and len({name for name, _ in world.regions}) >= 5
    corners = np.concatenate([poly for _, poly in world.regions])
    assert corners.min() >= -20.0 and corners.max() <= 20.0
    # the sand pit lies inside the lawn and is listed after it
    assert CATALOGUE.names[world.terrain_at(CATALOGUE, np.array(13.5), np.array(-4.0))] == "sand"
    assert CATALOGUE.names[world.terrain_at(CATALOGUE, np.array(8.0), np.array(-8.0))] == "grass"
    assert CATALOGUE.names[world.terrain_at(CATALOGUE, np.array(0.0), np.array(0.0))] == "polished_cement"


def test_turn_in_place_and_square_close():
    turn = Mission(segments=(Segment(kind="turn", angle_deg=-90.0, yaw_rate_radps=0.8),))
    _, truth = simulate(PROFILE, turn, world="grass", start_pose=(2.0, 3.0, 0.5))
    assert math.degrees(truth.yaw_rad[-1] - 0.5) == pytest.approx(-90.0, abs=1.5)
    assert np.hypot(truth.x_m - 2.0, truth.y_m - 3.0).max() < 0.01
    _, truth = simulate(PROFILE, square_mission(2.0, 0.3), world="polished_cement")
    assert np.hypot(truth.x_m[-1], truth.y_m[-1]) < 0.1
    assert math.degrees(truth.yaw_rad[-1]) == pytest.approx(360.0, abs=3.0)
    assert truth.x_m.max() == pytest.approx(2.0, abs=0.05) and truth.y_m.max() == pytest.approx(2.0, abs=0.1)


def test_hold_segments_ramp_between_speeds():
    mission = Mission(
        segments=(
            Segment(kind="hold", speed_mps=0.2, duration_s=3.0, accel_mps2=0.4),
            Segment(kind="hold", speed_mps=-0.1, duration_s=3.0, accel_mps2=0.4),
        ),
        settle_s=0.5,
    )
    pieces = mission.pieces()
    assert pieces.end_s == pytest.approx(0.5 + 3.0 + 0.75 + 3.0 + 0.25)
    _, truth = simulate(PROFILE, mission, world="tar_road")
    t = truth.time_s
    assert truth.speed_mps[(t > 2.0) & (t < 3.4)].mean() == pytest.approx(0.2, rel=0.01)
    assert truth.speed_mps[(t > 5.5) & (t < 7.2)].mean() == pytest.approx(-0.1, rel=0.02)
    assert abs(truth.speed_mps[-1]) < 1e-3


def test_a_segment_after_a_hold_starts_from_rest_after_a_ramp_at_the_holds_rate():
    """A straight starts from rest: after a 0.3 m/s hold the reference must come down at the hold's
    0.5 m/s^2 (0.6 s), not step to zero, which would ask for more current than the motors have."""
    mission = Mission(
        segments=(
            Segment(kind="hold", speed_mps=0.3, duration_s=2.0, accel_mps2=0.5),
            Segment(kind="straight", distance_m=1.0, speed_mps=0.2, accel_mps2=0.5),
        ),
        settle_s=0.5,
    )
    p = mission.pieces()
    ends = p.speed0_mps + p.accel_mps2 * np.diff(np.append(p.t_start_s, p.end_s))
    np.testing.assert_allclose(p.speed0_mps[1:], ends[:-1], atol=1e-12)  # the reference never steps
    assert p.end_s == pytest.approx(0.6 + 2.0 + 0.6 + (0.4 + 4.6 + 0.4))
    _, truth = simulate(PROFILE, mission, world="tar_road")
    decel = np.diff(truth.speed_mps) / PROFILE.timing.sample_period_s
    assert decel.min() > -1.0  # m/s^2: the hold's ramp, not the current limit's -4.6 m/s^2
    assert abs(truth.speed_mps[-1]) < 1e-3


@pytest.mark.parametrize("name", ["paper_straight", "square_4m", "freewheel_sweep", "yard_tour"])
def test_shipped_missions_load(name):
    mission = load_mission(name)
    assert mission.duration_s > 10.0 and mission.segments


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[[segment]]\nkind = "straight"\nspeed_mps = 0.1\n', "needs 'distance_m'"),
        ('[[segment]]\nkind = "pause"\nduration_s = 1.0\nradius_m = 2.0\n', "'radius_m' does not apply"),
        ('[[segment]]\nkind = "jump"\n', "segment.0.kind"),
        ('[[segment]]\nkind = "straight"\ndistance_m = -1.0\nspeed_mps = 0.1\n', "segment.0.distance_m"),
        ('settle = 1.0\n[[segment]]\nkind = "pause"\nduration_s = 1.0\n', "field 'settle'"),
        ("[[segment]\n", "not valid TOML"),
    ],
)
def test_bad_mission_file_names_the_field(tmp_path, text, needle):
    path = _write(tmp_path, "m.toml", text)
    with pytest.raises(TwinFileError) as exc:
        load_mission(path)
    assert str(path) in str(exc.value) and needle in str(exc.value)


def test_bad_world_file_names_the_field(tmp_path):
    path = _write(tmp_path, "w.toml", 'default_terrain = "grass"\n[[region]]\nterrain = "grass"\npolygon = [[0, 0], [1, 0]]\n')
    with pytest.raises(TwinFileError, match=r"region\.0\.polygon"):
        load_world(path)
    path = _write(tmp_path, "w2.toml", 'default_terrain = "grass"\n[[region]]\nterrain = "lava"\npolygon = [[0, 0], [1, 0], [0, 1]]\n')
    with pytest.raises(TwinFileError, match=r"w2.toml: field 'region.0.terrain': unknown terrain 'lava'"):
        Twin(PROFILE, straight_mission(0.1, 1.0), world=path)


def test_a_directory_a_binary_file_or_a_non_finite_number_is_an_error_naming_the_file(tmp_path):
    (tmp_path / "dir.toml").mkdir()
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe bad")
    with pytest.raises(TwinFileError, match=r"dir\.toml: cannot read: Is a directory"):
        load_world(tmp_path / "dir.toml")
    with pytest.raises(TwinFileError, match=r"binary\.toml: not a text file \(TOML is UTF-8\): byte 0"):
        load_mission(binary)
    path = _write(tmp_path, "inf.toml", '[[segment]]\nkind = "straight"\ndistance_m = inf\nspeed_mps = 0.1\n')
    with pytest.raises(TwinFileError, match=r"inf\.toml: field 'segment\.0\.distance_m': Input should be a finite"):
        load_mission(path)


def test_cli_sim_writes_log_truth_and_run_record(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["sim", "--straight", "0.3", "--distance", "1.5", "--world", "tar_road", "--seed", "4",
                 "--out", str(out), "--format", "rmlog"])
    assert code == 0
    run = json.loads((out / "run.json").read_text())
    assert run["seed"] == 4 and run["terrains"] == ["tar_road"] and run["log"] == "log.rmlog"
    log = read_log(out / "log.rmlog", sample_period_s=PROFILE.timing.sample_period_s)
    truth = GroundTruth.load(out / "truth.npz")
    assert len(log) == len(truth) == run["samples"]
    expected_log, expected_truth = simulate(PROFILE, straight_mission(0.3, 1.5), world="tar_road", seed=4)
    assert _equal(log, expected_log) and _equal(truth, expected_truth)
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["samples"] == len(log)


def test_cli_sim_csv_freewheel_and_bad_input(tmp_path, capsys):
    out = tmp_path / "fw"
    assert main(["sim", "--mission", "freewheel_sweep", "--freewheel", "--out", str(out)]) == 0
    log = read_log(out / "log.csv")
    assert np.all(GroundTruth.load(out / "truth.npz").rolling_torque_nm == 0.0)
    assert len(log) > 50000
    assert main(["sim", "--straight", "0.1", "--world", "lava", "--out", str(tmp_path / "x")]) == 2
    assert "neither a world file nor a terrain name" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize(
    ("argv", "option", "expected"),
    [
        (["--square", "-2"], "--square", "a finite number > 0, got '-2'"),
        (["--straight", "0"], "--straight", "a finite number other than 0, got '0'"),
        (["--straight", "0.3", "--accel", "-1"], "--accel", "a finite number > 0, got '-1'"),
        (["--straight", "0.3", "--distance", "0"], "--distance", "a finite number > 0, got '0'"),
        (["--square", "2", "--speed", "inf"], "--speed", "a finite number other than 0, got 'inf'"),
        (["--straight", "0.3", "--start", "0", "nan", "0"], "--start", "a finite number, got 'nan'"),
        (["--straight", "0.3", "--seed", "-1"], "--seed", "a whole number >= 0, got '-1'"),
    ],
)
def test_cli_sim_bad_number_names_the_option(tmp_path, capsys, argv, option, expected):
    """One line naming the option (argparse's, exit 2), not a pydantic dump of a Segment's fields."""
    with pytest.raises(SystemExit) as exc:
        main(["sim", *argv, "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"rollmap sim: error: argument {option}: must be {expected}"
    assert not any("validation error" in line for line in err)
    assert not (tmp_path / "x").exists()


def test_cli_sim_refuses_a_mission_beyond_the_sample_bound_before_simulating(tmp_path, capsys):
    """A pause of 1e12 s is 4e15 samples of 500 us: refused with one line, exit 2, at once (it
    used to allocate them and die of MemoryError). The bound is MAX_STEP_SAMPLES, 2000 s here."""
    mission = _write(tmp_path, "huge.toml", 'settle_s = 1e12\n[[segment]]\nkind = "pause"\nduration_s = 1e12\n')
    for argv in (["--mission", str(mission)], ["--straight", "0.3", "--distance", "100000"]):
        assert main(["sim", *argv, "--out", str(tmp_path / "x")]) == 2
        out = capsys.readouterr().err.strip().splitlines()
        assert len(out) == 1 and out[0].startswith("rollmap sim: the mission lasts ")
        assert f"at most {MAX_STEP_SAMPLES} samples (2000 s)" in out[0]
        assert not (tmp_path / "x").exists()
    # just inside the bound the twin is built, and a long mission still runs in chunks
    ts = PROFILE.timing.sample_period_s
    inside = Mission(segments=(Segment(kind="pause", duration_s=MAX_STEP_SAMPLES * ts - 2.0),), settle_s=1.0)
    twin = Twin(PROFILE, inside)
    assert 0.999 * MAX_STEP_SAMPLES < twin.check_step(10**12) == twin.total_samples <= MAX_STEP_SAMPLES
    long = Twin(PROFILE, Mission(segments=(Segment(kind="pause", duration_s=1e6),)))
    with pytest.raises(ValueError, match="at most"):
        long.step(long.total_samples)
    assert len(long.step(1000)[0]) == 1000


def test_cli_sim_refuses_a_plant_that_leaves_the_finite_numbers(tmp_path, capsys):
    """texture_rms_frac = 1e300 blows the plant up in its first sample; the log would hold
    encoder counts of -2**63 (a NaN cast to int64). Refused with one line, exit 2, no log."""
    catalogue = DEFAULT_TERRAINS.read_text().replace("texture_rms_frac = 0.10", "texture_rms_frac = 1e300", 1)
    terrains = _write(tmp_path, "terrains.toml", catalogue)
    code = main(["sim", "--straight", "0.3", "--distance", "0.5", "--world", "polished_cement",
                 "--terrains", str(terrains), "--out", str(tmp_path / "x")])
    assert code == 2
    out = capsys.readouterr().err.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("rollmap sim: the twin's plant left the finite numbers at t = ")
    assert not any((tmp_path / "x" / name).exists() for name in ("log.csv", "truth.npz", "run.json"))
