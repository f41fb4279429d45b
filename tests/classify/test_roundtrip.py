"""Twin -> logs -> `rollmap calibrate` -> library -> classify, through the real CLI code paths.

Physics the numbers come from: on a twin terrain the steady rolling torque is R C_r N_w
(eq. (5)-(6)), so the calibrated C_r must be the catalogue's and the torque line's intercept
R C_r N_w with a slope near zero (Fig. 12); the friction fit must return the twin's plant
friction (Fig. 8); a surface that was never calibrated must come out as ``unknown``.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from rollmap.cli import main
from services.estimator.calibration import classifier_window_config, terrain_signature
from services.estimator.classify import UNKNOWN, classify_windows
from services.estimator.library import load_library
from services.estimator.logio import write_log
from services.estimator.paper_experiments import freewheel_calibration_mission
from services.estimator.pipeline import estimate_log
from services.estimator.profile import DEFAULT_PROFILE, WHEELS, load_profile
from services.estimator.twin import load_terrains, simulate, straight_mission

KNOWN = ("polished_cement", "tar_road", "grass")
LEFT_OUT = "rubber_carpet"
SPEEDS_MPS = (0.2, 0.5)
DISTANCE_M = 6.0
PROFILE = load_profile(DEFAULT_PROFILE)


def _windows(terrain: str, seed: int) -> list:
    out = []
    for v in SPEEDS_MPS:
        log, _ = simulate(PROFILE, straight_mission(v, DISTANCE_M), world=terrain, seed=seed)
        out.append(estimate_log(PROFILE, log, window_config=classifier_window_config()).windows)
    return out


@pytest.fixture(scope="module")
def library_path(tmp_path_factory):
    d = tmp_path_factory.mktemp("library")
    lib = d / "fleet.toml"
    for terrain in KNOWN:
        logs = []
        for v in SPEEDS_MPS:
            log, _ = simulate(PROFILE, straight_mission(v, DISTANCE_M), world=terrain, seed=11)
            logs.append(str(write_log(d / f"{terrain}-{v}.rmlog", log, sample_period_s=PROFILE.timing.sample_period_s)))
        code = main(["calibrate", "terrain", "--label", terrain, "--profile", str(DEFAULT_PROFILE),
                     "--library", str(lib), *logs])
        assert code == 0
    return lib


def test_calibrated_signatures_are_the_twin_terrains(library_path):
    lib = load_library(library_path)
    catalogue = load_terrains()
    assert sorted(lib.terrains) == sorted(KNOWN)
    r = PROFILE.body.wheel_radius_m
    n = PROFILE.normal_load_n("left")
    for terrain, sig in lib.terrains.items():
        cr = float(catalogue.cr[catalogue.index(terrain)])
        assert sig.cr_mean == pytest.approx(cr, rel=0.05)
        line = sig.robots[PROFILE.name]
        assert line.intercept_nm == pytest.approx(r * cr * n, rel=0.05)
        assert abs(line.slope_nm_per_mps) * max(SPEEDS_MPS) < 0.05 * r * cr * n  # flat at low speed


def test_runs_driven_in_reverse_give_the_same_signature():
    """Rolling resistance opposes the motion in either direction: reverse runs at two speeds give
    the two speeds (as magnitudes) and the flat line at R C_r N_w that forward runs give."""
    r, n = PROFILE.body.wheel_radius_m, PROFILE.normal_load_n("left")
    cr = float(load_terrains().cr[load_terrains().index("tar_road")])
    windows = []
    for v in SPEEDS_MPS:
        log, _ = simulate(PROFILE, straight_mission(-v, DISTANCE_M), world="tar_road", seed=12)
        windows += estimate_log(PROFILE, log, window_config=classifier_window_config()).windows
    assert windows and all(w.speed_mps < 0 for w in windows)
    sig = terrain_signature(windows, profile_name=PROFILE.name, rtob_bandwidth_radps=300.0)
    assert sig.speeds_mps == pytest.approx(list(SPEEDS_MPS), rel=0.05)
    assert sig.cr_mean == pytest.approx(cr, rel=0.05)
    line = sig.robots[PROFILE.name]
    assert line.intercept_nm == pytest.approx(r * cr * n, rel=0.05)
    assert abs(line.slope_nm_per_mps) * max(SPEEDS_MPS) < 0.05 * r * cr * n


def test_known_surfaces_are_classified_on_new_runs(library_path):
    """Seven calibration windows per terrain: the rich model (pooled covariance, F gate) classifies
    new runs; the paper's baseline, whose per-terrain std comes from those few windows alone,
    may call some ``unknown`` but never confuses two surfaces (their C_r differ by > 40 %)."""
    lib = load_library(library_path)
    labels = {"rich": [], "paper": []}
    truth = []
    for terrain in KNOWN:
        for run in _windows(terrain, seed=22):
            for method in labels:
                labels[method] += [c.label for c in classify_windows(run, lib, method=method, smooth=False)]
            truth += [terrain] * len(run)
    truth = np.array(truth)
    assert truth.size >= 12
    assert np.mean(np.array(labels["rich"]) == truth) >= 0.99
    paper = np.array(labels["paper"])
    assert np.all((paper == truth) | (paper == UNKNOWN))


def test_a_surface_nobody_calibrated_is_unknown(library_path):
    lib = load_library(library_path)
    for method in ("rich", "paper"):
        for smooth in (False, True):
            labels = [c.label for run in _windows(LEFT_OUT, seed=33)
                      for c in classify_windows(run, lib, method=method, smooth=smooth)]
            assert len(labels) >= 4
            assert np.mean(np.array(labels) == UNKNOWN) >= 0.9, (method, smooth, labels)


def test_friction_calibration_recovers_the_twin_plant(tmp_path, capsys):
    log, _ = simulate(PROFILE, freewheel_calibration_mission((0.1, 0.3, 0.6), PROFILE.body.wheel_radius_m),
                      freewheel=True, seed=5)
    log_path = write_log(tmp_path / "freewheel.csv", log)
    profile_path = tmp_path / "robot.toml"
    shutil.copy(DEFAULT_PROFILE, profile_path)
    profile_path.write_text(profile_path.read_text().replace("coulomb_pos_nm = 0.0021", "coulomb_pos_nm = 0.0", 1))
    assert load_profile(profile_path).friction.left.coulomb_pos_nm == 0.0
    assert main(["calibrate", "friction", str(log_path), "--profile", str(profile_path)]) == 0
    assert "max |residual|" in capsys.readouterr().out
    fitted = load_profile(profile_path)
    for wheel in WHEELS:
        truth = getattr(PROFILE.twin, f"friction_{wheel}")
        got = getattr(fitted.friction, wheel)
        for term in ("coulomb_pos_nm", "coulomb_neg_nm", "viscous_nms_per_rad"):
            assert getattr(got, term) == pytest.approx(getattr(truth, term), rel=0.05), (wheel, term)


def test_bad_inputs_are_named_and_change_nothing(tmp_path, capsys, parse_error, library_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,current_ref_left_a,current_ref_right_a,encoder_left_counts,encoder_right_counts\n"
                   "0.0,0.1,0.1,0,0\n0.0005,abc,0.1,1,1\n")
    before = library_path.read_text()
    assert main(["calibrate", "terrain", "--label", "tar_road", "--profile", str(DEFAULT_PROFILE),
                 "--library", str(library_path), str(bad)]) == 2
    message = capsys.readouterr().err
    assert "bad.csv" in message and "line 3" in message
    assert main(["calibrate", "terrain", "--label", "unknown", "--profile", str(DEFAULT_PROFILE),
                 "--library", str(library_path), str(bad)]) == 2
    assert "reserved" in capsys.readouterr().err
    assert "argument --window-s: must be a finite number > 0, got '0'" in parse_error(
        ["calibrate", "terrain", "--label", "tar_road", "--profile", str(DEFAULT_PROFILE),
         "--library", str(library_path), "--window-s", "0", str(bad)])
    assert library_path.read_text() == before


def test_shipped_library_classifies_fresh_twin_runs():
    """The shipped library (regenerate_twin_default.sh, calibration seed 101) on other seeds."""
    lib = load_library()
    assert sorted(lib.terrains) == sorted(load_terrains().names)
    for terrain in ("gravel", "sand"):
        log, _ = simulate(PROFILE, straight_mission(0.4, DISTANCE_M), world=terrain, seed=44)
        windows = estimate_log(PROFILE, log, window_config=classifier_window_config()).windows
        assert windows
        assert [c.label for c in classify_windows(windows, lib)] == [terrain] * len(windows)
