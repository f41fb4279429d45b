"""Window features on signals whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, signal

from services.estimator.features import (
    SpectrumConfig, _grid_start, _mean_std, _order_statistics, _whittle_fit, _whittle_terms, box_plot, harmonic_fit,
    MAX_READ_OFF_BAND_MULTIPLE, lorentzian_cutoff_hz, observer_gain2, welch_psd, window_features,
)

TS = 0.0005


def first_order_noise(n, corner_hz, rms, rng):
    """White noise through a first-order low-pass: the Lorentzian spectrum of the twin's texture."""
    pole = math.exp(-2 * math.pi * corner_hz * TS)
    x = signal.lfilter([math.sqrt(1 - pole**2)], [1, -pole], rng.normal(size=n))
    return rms * x


def test_box_plot_tukey_whiskers_and_outliers():
    data = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 30.0, -20.0])
    q1, median, q3, low, high, outliers = box_plot(data)
    assert (q1, median, q3) == (2.25, 4.5, 6.75)
    # whiskers reach the furthest points within 1.5 IQR (6.75) of the box: 1 and 8
    assert (low, high) == (1.0, 8.0)
    assert sorted(outliers) == [-20.0, 30.0]


@pytest.mark.parametrize("kind", ["noise", "ties", "sorted", "reversed"])
def test_order_statistics_are_exact(kind):
    rng = np.random.default_rng(7)
    x = {"noise": rng.normal(size=5001), "ties": np.round(rng.normal(size=5001) * 3),
         "sorted": np.sort(rng.normal(size=5001)), "reversed": np.sort(rng.normal(size=5001))[::-1].copy()}[kind]
    ranks = [0, 1249, 1250, 2500, 3749, 3750, 5000]
    assert _order_statistics(x, ranks) == dict(zip(ranks, np.sort(x)[ranks].tolist()))
    q1, median, q3, *_ = box_plot(x)
    np.testing.assert_allclose((q1, median, q3), np.percentile(x, [25, 50, 75]), rtol=0, atol=1e-15)


@pytest.mark.parametrize("n", [1, 2, 7, 10_001])
def test_mean_std_equals_numpy(n):
    """A torque offset far above its spread: the two passes keep the std exact where one pass of
    sums of squares would cancel."""
    x = 1e4 + np.random.default_rng(n).normal(0.0, 0.01, n)
    mean, std = _mean_std(x)
    assert mean == pytest.approx(np.mean(x), rel=1e-14)
    assert std == pytest.approx(np.std(x), rel=1e-9, abs=1e-12)
    # a row of the estimator's history, strided as a transposed (n, 2) pair is
    pair = np.column_stack([x, -x])
    assert _mean_std(pair.T[1]) == pytest.approx((-np.mean(x), np.std(x)), rel=1e-9, abs=1e-12)


def test_harmonic_fit_recovers_eccentricity_and_removes_it():
    rng = np.random.default_rng(1)
    theta = np.cumsum(np.full(40_000, 4.0 * TS))  # 4 rad/s: 12.7 revolutions in 20 s
    torque = 0.05 + 0.006 * np.sin(theta + 0.7) + 0.002 * np.cos(3 * theta) + rng.normal(0, 0.003, theta.size)
    amplitude, cleaned = harmonic_fit(torque, theta, harmonics=3)
    assert amplitude == pytest.approx(0.006, abs=1e-4)
    # the harmonics go, the mean stays (noise 0.003 / sqrt(40000) = 1.5e-5 on it)
    assert np.mean(cleaned) == pytest.approx(0.05, abs=5e-5)
    assert np.std(cleaned) == pytest.approx(0.003, rel=0.03)


def test_welch_equals_scipy():
    x = np.random.default_rng(2).normal(size=33_333) + np.linspace(0, 1, 33_333)
    f, p = welch_psd(x, TS, 4.0)
    f_ref, p_ref = signal.welch(x, fs=1 / TS, window="hann", nperseg=8000, detrend="linear")
    np.testing.assert_allclose(f, f_ref)
    np.testing.assert_allclose(p, p_ref, rtol=1e-10)


@pytest.mark.parametrize("corner_hz", [0.7, 4.0])
def test_lorentzian_cutoff_of_first_order_noise_through_the_observer(corner_hz):
    """A long record through the known observer response: the fit divides it out."""
    rng = np.random.default_rng(3)
    bandwidths = (300.0, 30.0)
    raw = first_order_noise(1_200_000, corner_hz, 0.01, rng)  # 600 s
    seen = raw
    for g in bandwidths:
        seen = signal.lfilter([1 - math.exp(-g * TS)], [1, -math.exp(-g * TS)], seen)
    seen = seen + rng.normal(0, 1e-4, seen.size)
    f, p = welch_psd(seen, TS, 8.0)
    assert lorentzian_cutoff_hz(f, p, 12.0, observer_gain2(f, bandwidths)) == pytest.approx(corner_hz, rel=0.05)
    # ignoring the observer's response would read its 4.8 Hz low-pass as part of the ground
    assert lorentzian_cutoff_hz(f, p, 12.0) < 0.9 * corner_hz


@pytest.mark.parametrize("seed", range(6))
def test_whittle_fit_reaches_the_likelihood_optimum(seed):
    """Short records (the scatter of a 10 m straight), from the grid start the cutoff estimate uses:
    the compiled fit ends at a stationary point whose cost is no higher than that of a general
    bounded optimiser from the same start, and its analytic Hessian agrees with finite differences
    of its gradient there."""
    rng = np.random.default_rng(seed)
    f = np.linspace(0.125, 12.0, 96)
    corner, s0, floor = rng.uniform(0.5, 6.0), 1e-4, 2e-7
    psd = (s0 / (1 + (f / corner) ** 2) + floor) * rng.exponential(size=f.size)  # chi-squared, 2 dof
    gain2 = observer_gain2(f, (300.0, 30.0))
    psd = psd * gain2
    lower = np.log([psd.min() * 1e-3, f[0] / 20, psd.min() * 1e-3])
    upper = np.log([psd.max() * 1e3, f[-1] * 20, psd.max()])
    start = _grid_start(f, psd, gain2, 40)
    x = _whittle_fit(start, lower, upper, f, psd, gain2)
    cost, grad, hess, _ = _whittle_terms(x, f, psd, gain2)
    free = (x > lower + 1e-9) & (x < upper - 1e-9)
    assert np.all(np.abs(grad[free]) < 1e-5)  # the cost (~1e3) resolves no smaller steps
    reference = optimize.minimize(lambda p: _whittle_terms(p, f, psd, gain2)[:2], start, jac=True,
                                  method="L-BFGS-B", bounds=list(zip(lower, upper)))
    assert cost <= reference.fun + 1e-9
    step = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        numeric = (_whittle_terms(x + e, f, psd, gain2)[1] - _whittle_terms(x - e, f, psd, gain2)[1]) / (2 * step)
        np.testing.assert_allclose(hess[:, k], numeric, rtol=1e-4, atol=1e-6)


def test_white_noise_has_no_corner():
    f, p = welch_psd(np.random.default_rng(4).normal(size=200_000), TS, 8.0)
    assert math.isnan(lorentzian_cutoff_hz(f, p, 12.0))


BINS_HZ = np.arange(0.0, 12.5, 0.125)  # an 8 s Welch segment's bins up to the 12 Hz fit band
GAIN2 = observer_gain2(BINS_HZ, (300.0, 30.0))
"""The observer's squared gain at those bins, for bandwidths of 300 and 30 rad/s."""


def _through_the_observer(corner_hz: float) -> np.ndarray:
    """A Lorentzian terrain part with its ``corner_hz`` over a floor, as the observer passes it to the fit."""
    return (1e-4 / (1 + (BINS_HZ / corner_hz) ** 2) + 2e-8) * GAIN2


@pytest.mark.parametrize("terrain_psd", [
    pytest.param(lambda f: np.full(f.size, 1e-4), id="flat"),
    pytest.param(lambda f: 1e-4 / (1 + (f / 60.0) ** 2) + 1e-8, id="corner-60-hz"),
    pytest.param(lambda f: 1e-10 / np.maximum(f, 0.125) ** 2, id="roll-off"),
    pytest.param(lambda f: 1e-8 / np.maximum(f, 0.125) ** 2 + 1e-12, id="roll-off-over-floor"),
])
def test_a_corner_the_band_does_not_see_is_not_read_off(terrain_psd):
    """Noiseless spectra through the observer whose corner lies outside the 0.25-12 Hz band: flat
    over it (the fit's corner runs to its upper bound, 12 e^3 = 241 Hz, which was reported as the
    ground's cutoff), a corner at 60 Hz (the terrain part falls 0.17 dB by 12 Hz: no roll-off in
    the data), and a roll-off over the whole band (the corner runs to, or stalls
    0.085 in log short of, the lower bound 0.25 / e^3 Hz): no cutoff, the documented null."""
    assert math.isnan(lorentzian_cutoff_hz(BINS_HZ, terrain_psd(BINS_HZ) * GAIN2, 12.0, GAIN2))


@pytest.mark.parametrize("seed", range(8))
def test_no_cutoff_above_the_fitted_band(seed):
    """Periodograms averaged over 16 segments (a long straight) of a texture whose corner is
    100 Hz: every read-off is null or within twice the band's top (where the band shows a roll-off),
    never the search's 241 Hz limit; and a corner inside the band (6 Hz, the twin's gravel) is
    still read within 10 %."""
    rng = np.random.default_rng(seed)
    scatter = rng.gamma(16, 1 / 16, size=(2, BINS_HZ.size))
    cutoff = lorentzian_cutoff_hz(BINS_HZ, _through_the_observer(100.0) * scatter[0], 12.0, GAIN2)
    assert math.isnan(cutoff) or cutoff <= MAX_READ_OFF_BAND_MULTIPLE * 12.0
    gravel = _through_the_observer(6.0) * scatter[1]
    assert lorentzian_cutoff_hz(BINS_HZ, gravel, 12.0, GAIN2) == pytest.approx(6.0, rel=0.1)


def test_a_corner_just_above_the_band_is_still_read_off():
    """A 16 Hz corner rolls the terrain part off by 1.9 dB at the band's 12 Hz top: a measured
    corner, read off near 16 Hz, not null (a null cost the paper classifier a fifth of the twin's
    2.5 s gravel windows when every read-off above 12 Hz was dropped)."""
    assert lorentzian_cutoff_hz(BINS_HZ, _through_the_observer(16.0), 12.0, GAIN2) == pytest.approx(16.0, rel=0.1)


@pytest.mark.parametrize("seed", range(5))
def test_eccentricity_of_a_window_shorter_than_one_revolution(seed):
    """5 s at 0.05 m/s is half a revolution of a 0.075 m wheel: the 0.006 N m eccentricity line is
    still read within 35 % through texture of 1 mN m; fitting three harmonics there, which half a
    revolution cannot tell apart, gave 2-12 times the amplitude."""
    rng = np.random.default_rng(seed)
    n, radius = 10_000, 0.075
    theta = np.cumsum(np.full((n, 2), 0.05 / radius * TS), axis=0)
    torque = 0.08 + 0.006 * np.cos(theta + 0.4) + np.column_stack([first_order_noise(n, 4.0, 0.001, rng)
                                                                   for _ in range(2)])
    w = window_features(time_s=np.arange(n) * TS, rolling_torque_nm=torque, wheel_angle_rad=theta,
                        start_pose=(0, 0, 0), end_pose=(0.25, 0, 0), distance_m=0.25, sample_period_s=TS,
                        wheel_radius_m=radius, normal_load_n=(52.97, 52.97), observer_bandwidths_radps=(),
                        config=SpectrumConfig(harmonics=3))
    assert w.left.eccentricity_nm == pytest.approx(0.006, rel=0.35)
    assert w.right.eccentricity_nm == pytest.approx(0.006, rel=0.35)


def test_window_features_cr_speed_and_spectrum_units():
    rng = np.random.default_rng(5)
    n = 60_000  # 30 s at 0.3 m/s
    radius, load = 0.075, (52.97, 52.97)
    theta = np.cumsum(np.full((n, 2), 0.3 / radius * TS), axis=0)
    torque = radius * 0.02 * 52.97 + np.column_stack([first_order_noise(n, 0.7, 0.01, rng) for _ in range(2)])
    w = window_features(time_s=np.arange(n) * TS, rolling_torque_nm=torque, wheel_angle_rad=theta,
                        start_pose=(0, 0, 0), end_pose=(9, 0, 0), distance_m=9.0, sample_period_s=TS,
                        wheel_radius_m=radius, normal_load_n=load, observer_bandwidths_radps=(),
                        config=SpectrumConfig())
    assert w.speed_mps == pytest.approx(0.3, rel=1e-9)
    assert w.cr == pytest.approx(0.02, rel=0.03)
    assert w.left.cr == pytest.approx(w.left.mean_torque_nm / (radius * 52.97))
    assert w.spectrum_freq_hz[-1] <= 50.0 and len(w.spectrum_freq_hz) == len(w.spectrum_psd)
    # the PSD integrates to the texture's variance (N^2 m^2)
    assert np.trapezoid(w.spectrum_psd, w.spectrum_freq_hz) == pytest.approx(2 * 0.01**2 / 2, rel=0.15)
    d = w.to_dict()
    assert isinstance(d["spectrum_psd"], list) and d["left"]["mean_torque_nm"] == w.left.mean_torque_nm
