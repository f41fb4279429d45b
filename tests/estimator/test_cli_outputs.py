"""What `rollmap calibrate`, `rollmap sim` and `rollmap paper` leave on disk, and how they refuse.

Every case runs the real CLI (``rollmap.cli.main`` or a subprocess) on real files in ``tmp_path``:
a recalibrated terrain holds only the current torque line of each profile name, a profile or
library that cannot be written is one line on stderr with exit status 2 and no temporary file left,
concurrent calibrations of one shared library keep every terrain, symlinks and file modes survive
a rewrite, and an interrupted simulation never pairs a log with another run's files.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rollmap.cli import main
from services.estimator.classify import RICH_FEATURES
from services.estimator.library import TerrainLibrary, load_library, save_library
from services.estimator.logio import write_log
from services.estimator.paper_experiments import freewheel_calibration_mission
from services.estimator.profile import DEFAULT_PROFILE, load_profile
from services.estimator.twin import GroundTruth, simulate, straight_mission

REPO = Path(__file__).resolve().parents[2]
PROFILE = load_profile(DEFAULT_PROFILE)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """Straights on tar road at 0.3 and 0.5 m/s, and freewheel holds whose 0.05 m/s ones last only
    4 s (a third of a wheel revolution once trimmed) while the 0.3 m/s ones cover almost two."""
    folder = tmp_path_factory.mktemp("logs")
    out = {}
    for speed in (0.3, 0.5):
        log, _ = simulate(PROFILE, straight_mission(speed, 4.0), world="tar_road", seed=3)
        out[f"tar_{speed}"] = write_log(folder / f"tar_{speed}.rmlog", log,
                                        sample_period_s=PROFILE.timing.sample_period_s)
    mission = freewheel_calibration_mission((0.05, 0.3), PROFILE.body.wheel_radius_m, revolutions=0.25)
    log, _ = simulate(PROFILE, mission, freewheel=True, seed=5)
    out["freewheel"] = write_log(folder / "freewheel.csv", log)
    return out


def terrain(library: Path, *logs: Path, label: str = "tar_road") -> list[str]:
    return ["calibrate", "terrain", "--label", label, "--profile", str(DEFAULT_PROFILE), "--library", str(library),
            "--window-s", "2.5", *map(str, logs)]


def one_error_line(capsys, command: str) -> str:
    """The single error line on stderr of a refused command (progress bars and warnings aside); stdout
    stays empty."""
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = [ln for ln in captured.err.replace("\r", "\n").splitlines()
             if ln.startswith(f"rollmap {command}: ") and not ln.startswith(f"rollmap {command}: warning: ")]
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    return lines[0]


def temporary_files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.endswith(".tmp") or p.name.startswith(".staging-")]


def profile_copy(tmp_path: Path, edit=lambda text: text, name: str = "robot.toml") -> Path:
    path = tmp_path / name
    path.write_text(edit(DEFAULT_PROFILE.read_text()))
    return path


# ----------------------------------------------------------------------------- calibrate terrain


def test_recalibrating_keeps_only_the_current_line_of_a_profile_name(tmp_path, logs, capsys):
    """The line of the profile being calibrated is replaced (with a note), or removed
    with a warning when the new data has one speed; another robot's line stays."""
    library = tmp_path / "fleet.toml"
    assert main(terrain(library, logs["tar_0.3"], logs["tar_0.5"])) == 0
    assert "note" not in capsys.readouterr().err
    lib = load_library(library)
    sig = lib.terrains["tar_road"]
    other = sig.robots[PROFILE.name].model_copy(update={"intercept_nm": 1.0})
    save_library(library, lib.with_terrain("tar_road", sig.model_copy(update={"robots": {"robot-b": other}})))

    assert main(terrain(library, logs["tar_0.3"], logs["tar_0.5"])) == 0
    err = capsys.readouterr().err
    assert f"note: replaced the tar_road torque line stored for profile '{PROFILE.name}'" in err
    assert set(load_library(library).terrains["tar_road"].robots) == {PROFILE.name, "robot-b"}

    assert main(terrain(library, logs["tar_0.3"])) == 0
    err = capsys.readouterr().err
    assert "warning: every window is at one speed ([0.3] m/s)" in err and "line stored before was removed" in err
    robots = load_library(library).terrains["tar_road"].robots
    assert robots == {"robot-b": other}

    assert main(terrain(library, logs["tar_0.3"], label="asphalt")) == 0  # one speed, nothing stored before
    err = capsys.readouterr().err
    assert "warning: every window is at one speed" in err and "removed" not in err


def test_a_library_over_other_features_is_refused_unchanged(tmp_path, logs, capsys):
    """Appending to it would give a library `rollmap estimate` refuses."""
    library = tmp_path / "old.toml"
    save_library(library, TerrainLibrary(feature_names=["log_cr", "log_cutoff_hz"]))
    before = library.read_bytes()
    assert main(terrain(library, logs["tar_0.3"], logs["tar_0.5"])) == 2
    line = one_error_line(capsys, "calibrate terrain")
    assert "old.toml: feature_names ['log_cr', 'log_cutoff_hz'] are not the classifier's" in line
    assert str(list(RICH_FEATURES)) in line
    assert library.read_bytes() == before


def test_a_library_that_cannot_be_written_fails_before_the_logs_are_read(tmp_path, capsys):
    """The library's location is checked first (the log named here does not even exist)."""
    (tmp_path / "afile").write_text("x")
    assert main(terrain(tmp_path / "afile" / "fleet.toml", tmp_path / "missing.csv")) == 2
    line = one_error_line(capsys, "calibrate terrain")
    assert line == f"rollmap calibrate terrain: cannot write {tmp_path}/afile/fleet.toml: Not a directory"


def test_a_failed_save_after_computing_is_one_line_and_leaves_nothing(tmp_path, logs, capsys):
    """Saving is inside the error handling. The library's name is as long as a lock file's
    name may be, so the check passes and only the save's longer temporary name is refused."""
    library = tmp_path / ("l" * (255 - len(".lock") - len(".toml")) + ".toml")
    assert main(terrain(library, logs["tar_0.3"], logs["tar_0.5"])) == 2
    line = one_error_line(capsys, "calibrate terrain")
    assert line.endswith(f"{library.name}: File name too long")
    assert not library.exists() and not temporary_files(tmp_path)


CONCURRENT_RUN = """
import sys, time
import services.estimator.library as library
save = library.save_library
def slow_save(*args):  # hold the loaded library long enough that an unlocked second run would load it too
    time.sleep(1.5)
    save(*args)
library.save_library = slow_save
from rollmap.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_two_calibrations_at_once_on_one_library_keep_both_terrains(tmp_path, logs):
    """Two real processes, started together on the same data, each saving slowly."""
    library = tmp_path / "fleet.toml"
    procs = [subprocess.Popen([sys.executable, "-c", CONCURRENT_RUN,
                               *terrain(library, logs["tar_0.3"], logs["tar_0.5"], label=label)],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for label in ("asphalt", "tar_road")]
    for proc in procs:
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
    assert sorted(load_library(library).terrains) == ["asphalt", "tar_road"]
    assert not temporary_files(tmp_path)


def test_a_symlinked_library_stays_a_symlink_and_keeps_its_mode(tmp_path, logs):
    """The fleet's shared, group-writable file is updated where the link points."""
    real = tmp_path / "shared" / "fleet.toml"
    real.parent.mkdir()
    save_library(real, TerrainLibrary(feature_names=list(RICH_FEATURES)))
    real.chmod(0o664)
    link = tmp_path / "fleet.toml"
    link.symlink_to(real)
    assert main(terrain(link, logs["tar_0.3"], logs["tar_0.5"])) == 0
    assert link.is_symlink() and link.resolve() == real
    assert list(load_library(real).terrains) == ["tar_road"]
    assert real.stat().st_mode & 0o777 == 0o664
    assert (real.parent / "fleet.toml.lock").exists() and not temporary_files(tmp_path)


def test_a_bad_sample_is_named_with_its_file_on_stderr(tmp_path, logs, capsys):
    """The reader refuses an encoder jump with the limits `rollmap estimate` uses."""
    lines = logs["freewheel"].read_text().splitlines()
    fields = lines[2000].split(",")
    fields[3] = str(int(fields[3]) + 100000)
    lines[2000] = ",".join(fields)
    bad = tmp_path / "jump.csv"
    bad.write_text("\n".join(lines) + "\n")
    expected = f"{bad}: line 2001, column 'encoder_left_counts': encoder jumped by"
    assert main(terrain(tmp_path / "fleet.toml", bad)) == 2
    assert expected in one_error_line(capsys, "calibrate terrain")
    profile = profile_copy(tmp_path)
    assert main(["calibrate", "friction", str(bad), "--profile", str(profile)]) == 2
    assert expected in one_error_line(capsys, "calibrate friction")


# ----------------------------------------------------------------------------- calibrate friction


def test_short_freewheel_holds_are_fitted_with_a_warning_naming_their_speed(tmp_path, logs, capsys):
    """Under one revolution the eccentricity does not average out of the hold's mean."""
    profile = profile_copy(tmp_path)
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile)]) == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert len(warnings) == 2, warnings
    assert "the hold at +0.050 m/s" in warnings[0] and "the hold at -0.050 m/s" in warnings[1]
    assert all("wheel revolutions" in w and "two revolutions plus 1.5 s" in w for w in warnings)
    assert load_profile(profile).friction != PROFILE.friction


@pytest.mark.parametrize("spell", ["[friction.{w}]   # motor side, N m", "[ friction.{w} ]", '[friction."{w}"]'])
def test_any_valid_spelling_of_a_friction_header_is_rewritten_in_place(tmp_path, logs, capsys, spell):
    """The section is found and rewritten, not appended a second time."""
    def respell(text):
        for wheel in ("left", "right"):
            text = text.replace(f"[friction.{wheel}]\n", spell.format(w=wheel) + "\n", 1)
        return text

    profile = profile_copy(tmp_path, respell)
    before = profile.read_text()
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile)]) == 0
    after = profile.read_text()
    assert len(after.splitlines()) == len(before.splitlines())
    headers = [ln for ln in after.splitlines() if "friction" in ln and "left" in ln and ln.lstrip().startswith("[")]
    assert headers == [spell.format(w="left")]
    assert load_profile(profile).friction.left.coulomb_pos_nm != PROFILE.friction.left.coulomb_pos_nm
    assert not temporary_files(tmp_path)


def test_friction_as_inline_tables_is_refused_not_rewritten(tmp_path, logs, capsys):
    def inline(text):
        start, end = text.index("[friction.left]"), text.index("\n[twin]") + 1
        return (text[:start] + "[friction]\n"
                "left = { coulomb_pos_nm = 0.0021, coulomb_neg_nm = 0.0019, viscous_nms_per_rad = 2.0e-6 }\n"
                "right = { coulomb_pos_nm = 0.0026, coulomb_neg_nm = 0.0024, viscous_nms_per_rad = 3.0e-6 }\n\n"
                + text[end:])

    profile = profile_copy(tmp_path, inline)
    before = profile.read_text()
    assert load_profile(profile).friction == PROFILE.friction
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile)]) == 2
    line = one_error_line(capsys, "calibrate friction")
    assert line == (f"rollmap calibrate friction: {profile} not written: friction.left is not written as a "
                    "[friction.left] section (an inline table or dotted keys); make it one for calibrate to rewrite it")
    assert profile.read_text() == before and not temporary_files(tmp_path)


def test_quoted_keys_are_rewritten_and_a_rewrite_that_would_not_load_is_refused(tmp_path, logs, capsys):
    """The rewritten text is loaded before it replaces the profile. A quoted key is replaced;
    one spelled with an escape (valid TOML, but not recognised) would be a duplicate key: refused."""
    profile = profile_copy(tmp_path, lambda t: t.replace("coulomb_pos_nm = 0.0021", '"coulomb_pos_nm" = 0.0021', 1))
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile)]) == 0
    assert load_profile(profile).friction.left.coulomb_pos_nm != PROFILE.friction.left.coulomb_pos_nm
    capsys.readouterr()

    escaped = '"coulomb\\u005fpos_nm" = 0.0021'
    profile = profile_copy(tmp_path, lambda t: t.replace("coulomb_pos_nm = 0.0021", escaped, 1))
    before = profile.read_text()
    assert load_profile(profile).friction == PROFILE.friction
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile)]) == 2
    line = one_error_line(capsys, "calibrate friction")
    assert line.startswith(f"rollmap calibrate friction: {profile} not written: the rewritten profile does not load: "
                           "not valid TOML: Cannot overwrite a value (at line ")
    assert profile.read_text() == before and not temporary_files(tmp_path)


@pytest.mark.parametrize(("out", "reason"), [
    ("nodir/robot.toml", "No such file or directory"),
    ("adir", "Is a directory"),
    ("afile/robot.toml", "Not a directory"),
])
def test_a_profile_that_cannot_be_written_is_one_line_and_leaves_nothing(tmp_path, logs, capsys, out, reason):
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    profile = profile_copy(tmp_path)
    before = profile.read_text()
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(profile),
                 "--out", str(tmp_path / out)]) == 2
    assert one_error_line(capsys, "calibrate friction") == (
        f"rollmap calibrate friction: cannot write {tmp_path / out}: {reason}")
    assert profile.read_text() == before and not temporary_files(tmp_path)
    assert list((tmp_path / "adir").iterdir()) == []


def test_a_symlinked_profile_stays_a_symlink_and_keeps_its_mode(tmp_path, logs):
    real = profile_copy(tmp_path, name="real.toml")
    real.chmod(0o600)
    link = tmp_path / "robot.toml"
    link.symlink_to(real)
    assert main(["calibrate", "friction", str(logs["freewheel"]), "--profile", str(link)]) == 0
    assert link.is_symlink() and link.resolve() == real
    assert load_profile(real).friction != PROFILE.friction
    assert real.stat().st_mode & 0o777 == 0o600


# ----------------------------------------------------------------------------- sim and paper


@pytest.mark.parametrize("command", [
    ["sim", "--straight", "0.3", "--distance", "1", "--world", "tar_road"],
    ["paper", "--quick"],
])
def test_an_out_that_is_a_file_is_refused_before_computing(tmp_path, capsys, command):
    """One line on stderr, exit 2, at once."""
    (tmp_path / "afile").write_text("x")
    started = time.monotonic()
    for out in ("afile", "afile/sub"):
        assert main([*command, "--out", str(tmp_path / out)]) == 2
        assert one_error_line(capsys, command[0]) == (
            f"rollmap {command[0]}: cannot write to --out {tmp_path / out}: Not a directory")
    assert time.monotonic() - started < 10.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"] and (tmp_path / "afile").read_text() == "x"


def _consistent_run(out: Path) -> dict:
    """The run.json of ``out``, checked against the log and truth beside it."""
    from services.estimator.logio import read_log

    run = json.loads((out / "run.json").read_text())
    assert len(read_log(out / run["log"])) == run["samples"] == len(GroundTruth.load(out / "truth.npz"))
    return run


def test_a_new_run_replaces_every_file_of_the_previous_one(tmp_path, capsys):
    """A csv run after an rmlog run leaves no rmlog log beside the new run.json."""
    out = tmp_path / "run"
    assert main(["sim", "--straight", "0.3", "--distance", "1", "--world", "tar_road", "--format", "rmlog",
                 "--out", str(out)]) == 0
    assert main(["sim", "--straight", "0.2", "--distance", "1", "--world", "grass", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["log.csv", "run.json", "truth.npz"]
    assert _consistent_run(out)["terrains"] == ["grass"]


def test_an_interrupted_sim_never_pairs_a_log_with_another_runs_files(tmp_path):
    """Ctrl-C while the new log is being written leaves the previous run whole."""
    out = tmp_path / "run"
    assert subprocess.run([sys.executable, "-m", "rollmap.cli", "sim", "--straight", "0.3", "--distance", "1",
                           "--world", "tar_road", "--seed", "1", "--out", str(out)], cwd=REPO,
                          capture_output=True, timeout=300).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = subprocess.Popen([sys.executable, "-m", "rollmap.cli", "sim", "--straight", "0.1", "--distance", "20",
                             "--world", "grass", "--seed", "2", "--out", str(out)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not any(out.glob(".staging-*/log.csv")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=120) != 0, "the run ended before it could be interrupted"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # no staging directory left either
    assert _consistent_run(out)["seed"] == 1
