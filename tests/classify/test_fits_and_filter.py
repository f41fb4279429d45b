"""Pure-math checks: friction fit, line fit, steady intervals, Gaussian gate, forward filter, library I/O."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from services.estimator.calibration import fit_friction, fit_line
from services.estimator.classify import (
    UNKNOWN,
    GaussianClasses,
    TerrainClassifier,
    forward_filter,
    observation_log_likelihoods,
    switch_probability,
)
from services.estimator.library import (
    LibraryError,
    TerrainLibrary,
    TerrainSignature,
    load_library,
    save_library,
)
from services.estimator.fleet_library import FLEET_LIBRARY


def test_friction_fit_recovers_asymmetric_coulomb_and_viscous():
    rng = np.random.default_rng(1)
    w = np.array([-300.0, -150.0, -50.0, 50.0, 150.0, 300.0])  # motor rad/s
    truth = 0.0021 * (w > 0) - 0.0019 * (w < 0) + 2.0e-6 * w
    fit = fit_friction(w, truth * (1 + 1e-3 * rng.standard_normal(w.size)))
    assert fit.coulomb_pos_nm == pytest.approx(0.0021, rel=0.01)
    assert fit.coulomb_neg_nm == pytest.approx(0.0019, rel=0.01)
    assert fit.viscous_nms_per_rad == pytest.approx(2.0e-6, rel=0.02)
    assert np.max(np.abs(fit.residual_pct)) < 0.5


def test_friction_fit_needs_both_directions():
    with pytest.raises(ValueError, match="both directions"):
        fit_friction([10.0, 20.0], [0.01, 0.02])


def test_line_fit_and_r2():
    x = np.array([0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    line = fit_line(x, 0.0477 + 0.002 * x)
    assert line.slope == pytest.approx(0.002, abs=1e-12)
    assert line.intercept == pytest.approx(0.0477, abs=1e-12)
    assert line.r_squared == pytest.approx(1.0)


def _two_classes() -> GaussianClasses:
    means = np.array([[0.0, 0.0], [10.0, 0.0]])
    covs = np.array([np.eye(2), np.eye(2)])
    gate_d2 = np.full(2, -2 * math.log(1 - 0.999))  # chi2(2) quantile has a closed form
    return GaussianClasses(("a", "b"), means, np.linalg.inv(covs), np.linalg.slogdet(covs)[1], gate_d2)


def test_unknown_wins_exactly_outside_the_mahalanobis_gate():
    classes = _two_classes()
    gate = math.sqrt(classes.gate_d2[0])
    x = np.array([[gate - 0.05, 0.0], [gate + 0.05, 0.0], [0.0, np.nan]])
    ll, d2 = observation_log_likelihoods(x, classes)
    assert np.argmax(ll[0]) == 0
    assert np.argmax(ll[1]) == 2
    assert np.argmax(ll[2]) == 2 and not np.isfinite(d2[2])


def test_forward_filter_holds_through_one_ambiguous_window_and_follows_a_real_switch():
    # states a, b, unknown; window 3 is weakly b, windows 6.. are strongly b
    ll = np.log(np.array([[0.9, 0.05, 0.05]] * 3 + [[0.4, 0.5, 0.1]] + [[0.9, 0.05, 0.05]] * 2
                         + [[0.01, 0.98, 0.01]] * 3))
    p = switch_probability(np.full(len(ll), 1.0), patch_length_m=5.0)
    post = np.exp(forward_filter(ll, p, np.full(3, -math.log(3))))
    labels = post.argmax(axis=1)
    assert labels[3] == 0  # the filter keeps 'a' through the ambiguous window
    assert labels[6] == 1 and labels[-1] == 1
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    # infinite distance (a new log) restarts the filter: the posterior is the observation alone
    reset = np.exp(forward_filter(ll[:1], np.array([1.0]), np.log(post[-1])))
    np.testing.assert_allclose(reset[0], [0.9, 0.05, 0.05], rtol=1e-9)


def _sig(cr: float) -> TerrainSignature:
    return TerrainSignature(
        cr_mean=cr, cr_std=0.1 * cr, cutoff_hz_mean=1.0, cutoff_hz_std=0.1, n_windows=10,
        speeds_mps=[0.1, 0.2], feature_mean=[math.log(cr), 0.0, -2.0, -3.0],
        feature_cov=np.diag([0.01, 0.02, 0.03, 0.04]).tolist(),
    )


def test_library_round_trip_and_errors_name_the_field(tmp_path):
    lib = TerrainLibrary(feature_names=["log_cr", "log_cutoff_hz", "log_texture_frac", "log_band_ratio"])
    lib = lib.with_terrain("tar_road", _sig(0.02)).with_terrain("grass", _sig(0.07))
    path = tmp_path / "lib.toml"
    save_library(path, lib)
    assert load_library(path) == lib
    assert list(load_library(path).terrains) == ["grass", "tar_road"]
    path.write_text(path.read_text().replace("cr_std", "cr_stdev", 1))
    with pytest.raises(LibraryError, match=r"lib\.toml.*terrains\.grass\.cr_st"):
        load_library(path)
    with pytest.raises(ValueError, match="reserved"):
        lib.with_terrain("unknown", _sig(0.03))


def _library_file(tmp_path, changes):
    """A two-terrain library written as TOML with ``changes`` ((key path, value) pairs) in its grass terrain."""
    import tomli_w

    lib = TerrainLibrary(feature_names=["log_cr", "log_cutoff_hz", "log_texture_frac", "log_band_ratio"])
    doc = lib.with_terrain("tar_road", _sig(0.02)).with_terrain("grass", _sig(0.07)).model_dump(exclude_none=True)
    for keys, value in changes:
        table = doc["terrains"]["grass"]
        for key in keys[:-1]:
            table = table[key]
        table[keys[-1]] = value
    path = tmp_path / "lib.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


NOT_A_COVARIANCE = r"lib\.toml: .*terrains\.grass\.feature_cov is not a covariance matrix: "


@pytest.mark.parametrize(("changes", "message"), [
    ([(("feature_mean", 0), math.nan)],
     r"lib\.toml: field 'terrains\.grass\.feature_mean\.0': Input should be a finite number"),
    ([(("cr_mean",), math.inf)], r"lib\.toml: field 'terrains\.grass\.cr_mean': Input should be a finite number"),
    ([(("feature_cov", 1, 1), -0.02)], NOT_A_COVARIANCE + "a variance on the diagonal is not > 0"),
    ([(("feature_cov", 0, 1), 0.005)], NOT_A_COVARIANCE + "it is not symmetric"),
    # variances 0.01 and 0.02 with covariance 0.1 (a correlation of 7): an eigenvalue of -0.085
    ([(("feature_cov", 0, 1), 0.1), (("feature_cov", 1, 0), 0.1)],
     NOT_A_COVARIANCE + r"it is not positive semi-definite \(eigenvalue -0\.085"),
])
def test_library_with_a_non_finite_number_or_a_non_covariance_names_the_file_and_key(tmp_path, changes, message):
    with pytest.raises(LibraryError, match=message):
        load_library(_library_file(tmp_path, changes))


def test_a_singular_covariance_from_fewer_windows_than_features_loads_and_classifies(tmp_path):
    import tomli_w

    from services.estimator.classify import RICH_FEATURES, gaussian_classes

    # the fewest windows `calibrate terrain` takes (3) give a covariance of rank 2 over six features
    x = np.random.default_rng(0).normal(size=(3, len(RICH_FEATURES)))
    singular = np.cov(x, rowvar=False)
    assert np.linalg.matrix_rank(singular) == 2
    doc = load_library(FLEET_LIBRARY).model_dump(exclude_none=True)
    doc["terrains"]["gravel"].update(feature_cov=singular.tolist(), n_windows=3)
    path = tmp_path / "few.toml"
    path.write_text(tomli_w.dumps(doc))
    classes = gaussian_classes(load_library(path), "rich")
    assert np.all(np.isfinite(classes.log_dets)) and "gravel" in classes.names


def test_profile_friction_rewrite_keeps_comments_and_validates(tmp_path):
    from services.estimator.calibration import profile_text_with_friction
    from services.estimator.profile import DEFAULT_PROFILE, load_profile

    w = np.array([-200.0, -80.0, 80.0, 200.0])
    fits = {
        "left": fit_friction(w, 0.003 * (w > 0) - 0.001 * (w < 0) + 1e-6 * w),
        "right": fit_friction(w, 0.002 * (w > 0) - 0.002 * (w < 0) + 4e-6 * w),
    }
    original = DEFAULT_PROFILE.read_text()
    text = profile_text_with_friction(original, fits)
    assert "# Identified motor friction" in text and "[twin]" in text
    path = tmp_path / "p.toml"
    path.write_text(text)
    prof = load_profile(path)
    assert prof.friction.left.coulomb_pos_nm == pytest.approx(0.003, rel=1e-5)
    assert prof.friction.right.viscous_nms_per_rad == pytest.approx(4e-6, rel=1e-5)
    assert prof.twin == load_profile(DEFAULT_PROFILE).twin
    assert len(text.splitlines()) == len(original.splitlines())


def test_a_shorter_window_gets_a_proportionally_wider_gate():
    base = _two_classes()
    classes = GaussianClasses(base.names, base.means, base.inv_covs, base.log_dets, base.gate_d2,
                              window_s=np.array([4.0, 4.0]))
    x = np.array([[1.2 * math.sqrt(base.gate_d2[0]), 0.0]] * 2)
    ll, d2 = observation_log_likelihoods(x, classes, np.array([4.0, 2.0]))
    assert np.argmax(ll[0]) == 2  # a calibration-length window 1.2 gates out: unknown
    assert np.argmax(ll[1]) == 0  # half as long: its spread is twice the variance, inside the gate
    assert d2[1] == pytest.approx(d2[0] / 2)


def test_a_window_without_a_cutoff_is_unknown_and_the_filter_keeps_its_belief():
    """The paper method needs the 3 dB cutoff; a window whose read-off measured no corner (null) is
    `unknown`, first of a run or not, but for the filter it is a missing observation: the belief
    it had (p(gravel) 0.99) carries through it to the next window, decaying only with the distance
    driven (it used to be reset to a certain `unknown`; for a while the null window itself then
    took the carried or, at a run's start, a uniform belief's first label, a guess)."""
    library = load_library(FLEET_LIBRARY)
    gravel = library.terrains["gravel"]

    def window(i: int, cutoff_hz: float) -> SimpleNamespace:
        x0 = 0.75 * i  # 2.5 s windows at 0.3 m/s, back to back
        return SimpleNamespace(cr=gravel.cr_mean, cutoff_hz=cutoff_hz, distance_m=0.75, t_start_s=2.5 * i,
                               t_end_s=2.5 * (i + 1), start_pose=(x0, 0.0, 0.0), end_pose=(x0 + 0.75, 0.0, 0.0))

    windows = [window(i, math.nan if i in (0, 3) else gravel.cutoff_hz_mean) for i in range(6)]
    smoothed = TerrainClassifier(library, method="paper").classify(windows)
    assert [c.label for c in smoothed] == [UNKNOWN, "gravel", "gravel", UNKNOWN, "gravel", "gravel"]
    assert smoothed[0].probabilities[UNKNOWN] == smoothed[3].probabilities[UNKNOWN] == pytest.approx(1.0)
    carried = TerrainClassifier(library, method="paper")
    carried.classify(windows[:4])  # ends on the window without a cutoff
    belief = dict(zip(carried.states, np.exp(carried.log_state)))
    assert max(belief, key=belief.get) == "gravel" and belief["gravel"] > 0.8
