"""What a terrain library must satisfy before a robot classifies with it, and the rules that then hold.

- Terrain names are wire labels and at most ``MAX_LABELS - 1`` = 63 of them fit one observation (63
  terrains + ``unknown`` = 64 probability keys), else the robot would publish no observation at all.
- A terrain calibrated from fewer windows than the six rich features (3-5) still recognises its own
  surface: its singular covariance is shrunk toward a diagonal of the per-feature variances.
- ``unknown`` is more likely than every terrain exactly when a window is outside every terrain's gate.
- Finite but absurd numbers (a std of 1e200, a mean of 1e308) are refused by name, not turned into an
  overflow traceback or NaN probabilities.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import tomli_w
from scipy.stats import chi2

from rollmap.cli import main
from services.estimator.calibration import classifier_window_config, terrain_signature
from services.estimator.classify import (
    DEFAULT_GATE_QUANTILE,
    RICH_FEATURES,
    GaussianClasses,
    TerrainClassifier,
    classify_windows,
    gaussian_classes,
    mahalanobis_sq,
    observation_log_likelihoods,
)
from services.estimator.fleet_library import FLEET_LIBRARY
from services.estimator.library import DEFAULT_LIBRARY, LibraryError, TerrainLibrary, load_library
from services.estimator.pipeline import estimate_log
from services.estimator.profile import DEFAULT_PROFILE, load_profile
from services.estimator.service import RobotConfig, RobotRun, sim_chunks
from services.estimator.twin import Twin, simulate, straight_mission

PROFILE = load_profile(DEFAULT_PROFILE)


def _write(tmp_path, doc: dict, name: str = "lib.toml"):
    path = tmp_path / name
    path.write_text(tomli_w.dumps(doc))
    return path


def _fleet_doc() -> dict:
    return load_library(FLEET_LIBRARY).model_dump(exclude_none=True)


def _with_terrain_count(count: int) -> dict:
    """The fleet library with copies of its gravel signature added up to ``count`` terrains."""
    doc = _fleet_doc()
    for i in range(count - len(doc["terrains"])):
        doc["terrains"][f"gravel_copy_{i:02d}"] = doc["terrains"]["gravel"]
    return doc


# --- 1. names and number of terrains: what the wire's TerrainObservation takes ---

@pytest.mark.parametrize("name", ["Wet-Gravel", "wet gravel", "_gravel", "g" * 49, "Unknown", "unknown"])
def test_a_terrain_name_the_wire_refuses_is_refused_naming_file_and_terrain(tmp_path, name):
    doc = _fleet_doc()
    doc["terrains"][name] = doc["terrains"].pop("gravel")
    with pytest.raises(LibraryError, match=rf"lib\.toml: .*terrains\.{name} is (reserved|not a terrain label)"):
        load_library(_write(tmp_path, doc))


def test_more_terrains_than_one_observation_carries_are_refused(tmp_path):
    with pytest.raises(LibraryError, match=r"lib\.toml: .*64 terrains, at most 63"):
        load_library(_write(tmp_path, _with_terrain_count(64)))


def test_the_largest_library_the_wire_takes_publishes_every_window(tmp_path):
    """63 terrains + ``unknown``: every window's observation passes the wire's validation."""
    library = load_library(_write(tmp_path, _with_terrain_count(63)))
    twin = Twin(PROFILE, straight_mission(0.4, distance_m=6.0), world="tar_road", seed=3)
    run = RobotRun(PROFILE, RobotConfig(robot_id="r1", run_id="run1"), TerrainClassifier(library))
    for chunk in sim_chunks(twin, 100):
        run.feed(*chunk)
    run.finish()
    assert run.windows_rejected == 0 and run.observations_published >= 3


def test_calibrate_refuses_a_label_before_reading_any_log(tmp_path, capsys):
    library = tmp_path / "lib.toml"
    missing_log = tmp_path / "never_read.csv"
    assert main(["calibrate", "terrain", "--label", "Wet-Gravel", "--profile", str(DEFAULT_PROFILE),
                 "--library", str(library), str(missing_log)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--label 'Wet-Gravel' is not a terrain label" in err
    assert "never_read" not in err and not library.exists()


def test_calibrate_refuses_a_64th_terrain_but_replaces_one_of_63(tmp_path, capsys):
    library = _write(tmp_path, _with_terrain_count(63))
    before = library.read_text()
    missing_log = tmp_path / "never_read.csv"
    argv = ["calibrate", "terrain", "--profile", str(DEFAULT_PROFILE), "--library", str(library), str(missing_log)]
    assert main([*argv, "--label", "wet_gravel"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no room for --label 'wet_gravel'" in err and "at most 63" in err
    assert "never_read" not in err
    assert main([*argv, "--label", "gravel_copy_00"]) == 2  # an existing name passes, then the log is read
    assert "never_read.csv" in capsys.readouterr().err
    assert library.read_text() == before


def test_empty_feature_names_are_refused_by_name(tmp_path):
    doc = _fleet_doc()
    doc["feature_names"] = []
    for sig in doc["terrains"].values():
        sig.update(feature_mean=[], feature_cov=[])
    with pytest.raises(LibraryError, match=r"lib\.toml: .*feature_names is empty"):
        load_library(_write(tmp_path, doc))


# --- 2. a terrain calibrated from a handful of windows ---

def _gravel_windows(speeds_mps, distance_m: float, seeds) -> list:
    out = []
    for v, seed in zip(speeds_mps, seeds):
        log, _ = simulate(PROFILE, straight_mission(v, distance_m=distance_m), world="gravel", seed=seed)
        out += estimate_log(PROFILE, log, window_config=classifier_window_config()).windows
    return out


@pytest.fixture(scope="module")
def gravel_runs():
    calibration = _gravel_windows((0.2, 0.3, 0.4), 10.0, (11, 11, 11))
    fresh = _gravel_windows((0.3, 0.4), 12.0, (12, 13))
    return calibration, fresh


@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_a_terrain_calibrated_from_fewer_windows_than_features_recognises_its_surface(gravel_runs, n):
    """With 3-5 windows the library holds 2-4 degrees of freedom for six features, so the sample
    covariance is singular; shrunk toward its diagonal, a fresh window of the same surface is a few
    sigma away, not tens, and both models call (nearly) every one of the 14 fresh windows gravel."""
    calibration, fresh = gravel_runs
    sig = terrain_signature(calibration[:n], profile_name=PROFILE.name,
                            rtob_bandwidth_radps=PROFILE.observer.rtob_bandwidth_radps)
    assert np.linalg.matrix_rank(np.array(sig.feature_cov), hermitian=True) == n - 1
    library = TerrainLibrary(feature_names=list(RICH_FEATURES)).with_terrain("gravel", sig)
    got = {m: [c.label for c in classify_windows(fresh, library, method=m, smooth=False)] for m in ("rich", "paper")}
    assert len(fresh) == 14
    assert got["rich"].count("gravel") >= 13  # 14/14 at n = 3, 4, 5, 6 (before: 3, 6, 8, 14)
    assert got["paper"].count("gravel") >= 13
    # the shrinkage keeps every feature's own variance: times the predictive (n+1)/n, plus the ridge of
    # 1e-3 of the mean variance
    variance = np.diag(sig.feature_cov) * (n + 1) / n
    cov = np.linalg.inv(gaussian_classes(library, "rich").inv_covs[0])
    np.testing.assert_allclose(np.diag(cov), variance + 1e-3 * variance.mean(), rtol=1e-9)


# --- 3. unknown wins exactly outside every gate ---

@pytest.mark.parametrize("method", ["paper", "rich"])
def test_unknown_is_most_likely_exactly_outside_every_gate(method):
    """Random windows around every terrain of the fleet library, from well inside to well outside
    its gate (and at half the calibration length): ``unknown`` has the highest likelihood iff every
    d^2/gate > 1."""
    classes = gaussian_classes(load_library(FLEET_LIBRARY), method)
    rng = np.random.default_rng(7)
    rows = []
    for mean, inv_cov, gate in zip(classes.means, classes.inv_covs, classes.gate_d2):
        chol = np.linalg.cholesky(np.linalg.inv(inv_cov))
        z = rng.standard_normal((400, classes.dim))
        radius = rng.uniform(0.3, 2.0, size=(400, 1)) * math.sqrt(gate)
        rows.append(mean + (z / np.linalg.norm(z, axis=1, keepdims=True) * radius) @ chol.T)
    x = np.vstack(rows)
    duration = rng.choice(classes.window_s[:1] * np.array([1.0, 0.5]), size=len(x))
    ll, _ = observation_log_likelihoods(x, classes, duration)
    ratio = classes.window_s[None, :] / duration[:, None]
    relative = mahalanobis_sq(x, classes) / np.maximum(ratio, 1.0) / classes.gate_d2[None, :]
    clear = np.all(np.abs(relative - 1.0) > 1e-6, axis=1)  # not on a gate's boundary
    outside = np.all(relative > 1.0, axis=1)
    unknown_wins = ll[:, -1] > ll[:, :-1].max(axis=1)
    assert 0.2 < outside.mean() < 0.8  # both cases are well represented
    np.testing.assert_array_equal(unknown_wins[clear], outside[clear])


def test_a_tight_terrain_outside_its_gate_does_not_beat_unknown():
    """The reviewer's case: a window just outside a wide terrain's gate (d^2/gate 1.10) and outside a
    tight one's (1.36). The tight terrain's density there was above the wide one's gate density,
    which was unknown's likelihood, so the window was called the tight terrain."""
    gate = float(chi2.ppf(DEFAULT_GATE_QUANTILE, 2))
    covs = np.array([np.eye(2), 0.01 * np.eye(2)])
    classes = GaussianClasses(("wide", "tight"), np.array([[0.0, 0.0], [5.0, 0.0]]), np.linalg.inv(covs),
                              np.linalg.slogdet(covs)[1], np.full(2, gate), None)
    x = np.array([[1.05 * math.sqrt(gate), 0.0]])
    relative = mahalanobis_sq(x, classes)[0] / gate
    assert np.all(relative > 1.0) and relative[0] < 1.2
    ll, _ = observation_log_likelihoods(x, classes)
    assert ll[0, 1] > ll[0, 0]  # the tight terrain is the likelier of the two
    assert ll[0, -1] > ll[0, :-1].max()


# --- 4. finite but absurd numbers ---

def _default_doc() -> dict:
    return load_library(DEFAULT_LIBRARY).model_dump(exclude_none=True)


def _set(field: str, value: float, **more: float):
    def change(doc: dict) -> None:
        sig = doc["terrains"]["gravel"]
        if field == "feature_mean":
            sig["feature_mean"][0] = value
        else:
            sig[field] = value
        sig.update(more)
    return change


@pytest.mark.parametrize(("method", "change", "message"), [
    ("paper", _set("cr_std", 1e200), r"'gravel': cr_std/cutoff_hz_std give the paper classifier no finite"),
    ("paper", _set("cr_std", 1e-170), r"'gravel': cr_std/cutoff_hz_std give the paper classifier no finite"),
    ("paper", _set("cr_mean", 1e308), r"'gravel': cr_mean/cutoff_hz_mean is too large for the paper classifier"),
    ("rich", _set("feature_mean", 1e308), r"'gravel': feature_mean is too large for the rich classifier"),
    # C_r 1e153 +- 1e153 is 1 sigma from zero, but 4e155 of grass's sigmas from grass
    ("paper", _set("cr_mean", 1e153, cr_std=1e153), r"terrains 'gravel' and 'grass': a window at the cr_mean"),
], ids=["paper-std-1e200", "paper-std-1e-170", "paper-mean-1e308", "rich-mean-1e308", "paper-far-apart"])
def test_absurd_library_numbers_are_refused_by_terrain_and_field(tmp_path, method, change, message):
    doc = _default_doc()
    change(doc)
    library = load_library(_write(tmp_path, doc))  # finite numbers: the file itself is valid
    with pytest.raises(ValueError, match=message):
        gaussian_classes(library, method)


@pytest.fixture(scope="module")
def gravel_log(tmp_path_factory):
    from services.estimator.logio import write_log

    log, _ = simulate(PROFILE, straight_mission(0.3, distance_m=6.0), world="gravel", seed=3)
    path = tmp_path_factory.mktemp("log") / "gravel.rmlog"
    return write_log(path, log, sample_period_s=PROFILE.timing.sample_period_s)


@pytest.mark.parametrize(("method", "change"), [("paper", _set("cr_std", 1e200)),
                                                ("rich", _set("feature_mean", 1e308))], ids=["paper", "rich"])
def test_estimate_with_an_absurd_library_is_one_line_and_exit_2(tmp_path, capsys, gravel_log, method, change):
    doc = _default_doc()
    change(doc)
    library = _write(tmp_path, doc)
    assert main(["estimate", str(gravel_log), "--library", str(library), "--method", method, "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1
    assert captured.err.startswith(f"rollmap estimate: {library}: terrain 'gravel': ")
    assert main(["estimate", str(gravel_log), "--library", str(DEFAULT_LIBRARY), "--method", method, "--json"]) == 0


def test_estimate_json_refuses_a_non_finite_number_with_a_message():
    from rollmap.commands.estimate import json_text

    with pytest.raises(ValueError, match=r"--json: the result holds a number JSON cannot carry"):
        json_text({"windows": [{"terrain": {"probabilities": {"grass": math.nan}}}]})
