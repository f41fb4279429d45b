"""``rollmap estimate``: output on a twin log, and one clear error per kind of bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from rollmap.cli import main
from services.estimator.logio import write_log
from services.estimator.profile import DEFAULT_PROFILE
from services.estimator.twin import simulate, straight_mission


@pytest.fixture(scope="module")
def log_csv(tmp_path_factory, profile):
    log, _ = simulate(profile, straight_mission(0.3, 3.0), world="tar_road", seed=5)
    path = tmp_path_factory.mktemp("logs") / "straight.csv"
    write_log(path, log)
    return path


def corrupted(tmp_path, source, line_no, edit):
    """A copy of ``source`` with line ``line_no`` (1-based) replaced by ``edit(fields)``."""
    lines = source.read_text().splitlines()
    lines[line_no - 1] = edit(lines[line_no - 1].split(","))
    out = tmp_path / "bad.csv"
    out.write_text("\n".join(lines) + "\n")
    return out


def test_json_output_has_windows_and_decimated_path(log_csv):
    proc = subprocess.run([sys.executable, "-m", "rollmap.cli", "estimate", str(log_csv), "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["profile"] == "paper-ddr"
    (w,) = doc["windows"]
    assert w["speed_mps"] == pytest.approx(0.3, rel=0.01)
    assert w["cr"] == pytest.approx(0.020, rel=0.1)  # tar road
    assert set(w["left"]) >= {"mean_torque_nm", "q1_nm", "outliers_nm", "cr", "cutoff_hz", "eccentricity_nm"}
    path = doc["path"]
    steps = {round(b - a, 9) for a, b in zip(path["time_s"][:-2], path["time_s"][1:-1])}
    assert steps == {0.05}  # every 100th sample at 2 kHz: 20 Hz, not more (the last sample is kept as well)
    assert path["x_m"][-1] == pytest.approx(3.0, abs=0.03)


def test_table_output(log_csv, capsys):
    assert main(["estimate", str(log_csv)]) == 0
    out = capsys.readouterr().out
    assert "1 steady straight window(s)" in out and "C_r" in out and "travelled" in out


def header_without_current_right(fields):
    return ",".join(f for f in fields if f != "current_ref_right_a")


BAD_LOGS = {
    "missing column": (1, header_without_current_right, r"line 1.*current_ref_right_a"),
    "time not increasing": (40, lambda f: ",".join(["0.001"] + f[1:]), r"line 40.*column 'time_s'"),
    "NaN": (60, lambda f: ",".join(f[:2] + ["nan"] + f[3:]), r"line 60.*column 'current_ref_right_a'.*not finite"),
    "encoder jump": (80, lambda f: ",".join(f[:3] + [str(int(f[3]) + 5000)] + f[4:]),
                     r"line 80.*column 'encoder_left_counts'"),
    "absurd current": (90, lambda f: ",".join(f[:1] + ["1e100"] + f[2:]),
                       r"line 90, column 'current_ref_left_a': current reference 1e\+100 A is beyond the plausible "
                       r"magnitude of 40 A"),
}


@pytest.mark.parametrize("case", BAD_LOGS)
def test_bad_log_exits_nonzero_naming_file_line_column(tmp_path, log_csv, capsys, case):
    line_no, edit, pattern = BAD_LOGS[case]
    bad = corrupted(tmp_path, log_csv, line_no, edit)
    assert main(["estimate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err
    assert __import__("re").search(pattern, err), err


def test_wrong_profile_field_names_file_and_field(tmp_path, log_csv, capsys):
    profile = tmp_path / "bad_profile.toml"
    profile.write_text(DEFAULT_PROFILE.read_text().replace("mass_kg = 12.0", "mass_kg = -12.0"))
    assert main(["estimate", str(log_csv), "--profile", str(profile)]) == 2
    err = capsys.readouterr().err
    assert str(profile) in err and "body.mass_kg" in err


@pytest.mark.parametrize(("line", "edited", "key", "problem"), [
    ("mass_kg = 12.0", "mass_kg = inf", "body.mass_kg", "a finite number"),
    ("gear_ratio = 19.0  ", "gear_ratio = inf  ", "motor.left.gear_ratio", "a finite number"),
    ("wheel_radius_m = 0.075", "wheel_radius_m = inf", "body.wheel_radius_m", "a finite number"),
    ("torque_constant_error_frac = 0.0", "torque_constant_error_frac = nan", "twin.torque_constant_error_frac",
     "a finite number"),
    ("torque_constant_error_frac = 0.0", "torque_constant_error_frac = -1.0", "twin.torque_constant_error_frac",
     "greater than -1"),
    ("rotor_inertia_error_frac = 0.05", "rotor_inertia_error_frac = -1.5", "twin.rotor_inertia_error_frac",
     "greater than -1"),
])
def test_non_finite_profile_values_and_error_fractions_of_minus_one_name_file_and_key(
        tmp_path, log_csv, capsys, line, edited, key, problem):
    text = DEFAULT_PROFILE.read_text()
    assert line in text
    profile = tmp_path / "bad_profile.toml"
    profile.write_text(text.replace(line, edited, 1))
    assert main(["estimate", str(log_csv), "--profile", str(profile)]) == 2
    err = capsys.readouterr().err
    assert f"{profile}: field '{key}': Input should be {problem}" in err


def test_a_profile_that_is_a_directory_or_not_utf8_names_the_file(tmp_path, log_csv, capsys):
    (tmp_path / "dir.toml").mkdir()
    assert main(["estimate", str(log_csv), "--profile", str(tmp_path / "dir.toml")]) == 2
    assert f"{tmp_path / 'dir.toml'}: cannot read: Is a directory" in capsys.readouterr().err
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"name = \"x\"\n\xff\n")
    assert main(["estimate", str(log_csv), "--profile", str(binary)]) == 2
    assert f"{binary}: not a text file (TOML is UTF-8): byte 11 is not UTF-8" in capsys.readouterr().err


def test_a_library_with_nan_is_refused_before_any_window_is_labelled(tmp_path, log_csv, capsys):
    import tomllib

    import tomli_w

    from services.estimator.fleet_library import FLEET_LIBRARY

    doc = tomllib.loads(FLEET_LIBRARY.read_text())
    doc["terrains"]["gravel"]["feature_mean"][0] = float("nan")
    library = tmp_path / "nan.toml"
    library.write_text(tomli_w.dumps(doc))
    assert main(["estimate", str(log_csv), "--library", str(library), "--window-s", "2.5"]) == 2
    captured = capsys.readouterr()
    assert f"{library}: field 'terrains.gravel.feature_mean.0': Input should be a finite number" in captured.err
    assert "(nan)" not in captured.out


@pytest.mark.parametrize(("argv", "message"), [
    (["--window-s", "0"], "argument --window-s: must be a finite number > 0, got '0'"),
    (["--window-s", "-2.5"], "argument --window-s: must be a finite number > 0, got '-2.5'"),
    (["--path-rate-hz", "nan"], "argument --path-rate-hz: must be a finite number > 0, got 'nan'"),
])
def test_out_of_range_numbers_are_refused_naming_the_argument(log_csv, parse_error, argv, message):
    assert message in parse_error(["estimate", str(log_csv), *argv])


def test_profile_with_another_sample_period_rejects_the_log(tmp_path, log_csv, capsys):
    profile = tmp_path / "slow.toml"
    profile.write_text(DEFAULT_PROFILE.read_text().replace("sample_period_s = 0.0005", "sample_period_s = 0.001"))
    assert main(["estimate", str(log_csv), "--profile", str(profile)]) == 2
    err = capsys.readouterr().err
    assert str(log_csv) in err and "time_s" in err


def test_window_length_shorter_than_minimum_is_refused(log_csv, capsys):
    assert main(["estimate", str(log_csv), "--window-s", "1"]) == 2
    assert "max_duration_s" in capsys.readouterr().err


def test_window_length_option_cuts_windows(log_csv, capsys):
    assert main(["estimate", str(log_csv), "--json", "--window-s", "3"]) == 0
    windows = json.loads(capsys.readouterr().out)["windows"]
    assert len(windows) >= 2 and all(w["t_end_s"] - w["t_start_s"] <= 3.0 + 1e-9 for w in windows)
