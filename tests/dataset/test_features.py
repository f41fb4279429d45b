"""Torque features from current and wheel speed, checked against the physics they invert."""

from __future__ import annotations

import numpy as np
import pytest

from services.estimator.dataset.features import (
    feature_names,
    inertia_matrix_kgm2,
    run_window_features,
    wheel_signals,
)
from services.estimator.dataset.reader import WheelRun, load_mapping_and_profile

MAPPING, PROFILE = load_mapping_and_profile()
PERIOD_S = MAPPING.timing.sample_period_s
GRAVITY_MPS2 = 9.80665
TORQUE_PER_A = 0.044 * 78.71 * 0.7  # K_t * n * eta of the Husky, 2.42 N*m per A at the wheel


def _run(current_a: np.ndarray, speed_mps: np.ndarray) -> WheelRun:
    n = current_a.shape[0]
    return WheelRun(time_s=np.arange(n) * PERIOD_S, current_a=current_a, speed_mps=speed_mps, terrain="T", run_id="T/0", source="test")


def test_steady_straight_driving_gives_torque_and_cr():
    """At constant speed the rolling torque is K_t n eta (|I| - bias) and C_r = tau / (R N)."""
    n = 40
    cr_true = 0.05
    torque_nm = cr_true * 0.13 * PROFILE.body.normal_load_left_n  # per side, eq. (5)-(6)
    assert PROFILE.body.normal_load_left_n == pytest.approx(70 * GRAVITY_MPS2 / 2, rel=1e-3)
    current = np.full((n, 2), torque_nm / TORQUE_PER_A + 0.59)
    speed = np.full((n, 2), 0.5)
    signals = wheel_signals(_run(current, speed), PROFILE, MAPPING.current, PERIOD_S)
    np.testing.assert_allclose(signals.rolling_torque_nm, torque_nm, rtol=1e-12)
    assert signals.yaw_rate_radps == pytest.approx(np.zeros(n))
    features = run_window_features(signals, 11)
    names = feature_names(11, PERIOD_S)
    assert features.shape == (n - 10, len(names))
    row = dict(zip(names, features[0]))
    assert row["cr_straight"] == pytest.approx(cr_true, rel=1e-9)
    assert row["straight_frac"] == 1.0 and row["moving_frac"] == 1.0
    assert row["left_resist_std_nm"] == pytest.approx(0.0, abs=1e-12)


def test_reversing_keeps_the_resistance_positive():
    """An unsigned current takes its sign from the speed; the features see torque opposing motion."""
    current = np.full((20, 2), 3.0)
    signals = wheel_signals(_run(current, np.full((20, 2), -0.4)), PROFILE, MAPPING.current, PERIOD_S)
    assert np.all(signals.drive_torque_nm < 0)
    row = dict(zip(feature_names(11, PERIOD_S), run_window_features(signals, 11)[0]))
    assert row["left_resist_mean_nm"] == pytest.approx((3.0 - 0.59) * TORQUE_PER_A)


def test_inertial_term_removes_the_acceleration_torque():
    """Accelerating straight at 0.3 m/s^2 on C_r = 0.05: the current pays the rolling torque, the body
    and wheels' M_theta R^2 theta_dd (eq. (19)-(20)) and the rotors' n^2 J_m theta_dd, all through
    K_t n eta (the rotor sits before the gear). The features give back the rolling torque and C_r."""
    n = 40
    accel_mps2 = 0.3
    cr_true = 0.05
    speed = np.repeat((0.1 + accel_mps2 * PERIOD_S * np.arange(n))[:, None], 2, axis=1)
    theta_dd = accel_mps2 / 0.13
    body_nm = (70 / 2 + 0.06 / 0.13**2) * 0.13**2 * theta_dd  # both sides alike: M/2 + J_w / R^2 per side
    rotor_nm = 0.7 * 78.71**2 * 1.2e-4 * theta_dd  # eta n^2 J_m, wheel side
    rolling_nm = cr_true * 0.13 * PROFILE.body.normal_load_left_n  # eq. (5)-(6)
    assert (rolling_nm, body_nm, rotor_nm) == pytest.approx((2.232, 1.503, 1.201), abs=1e-3)
    inertia = inertia_matrix_kgm2(PROFILE, MAPPING.current.gear_efficiency)
    yaw_kgm2 = 2 * 8.3 * 0.13**2 / 0.55**2  # the diagonal minus the coupling: 2 J R^2 / W^2, J_w, the rotor
    assert inertia[0, 0] - inertia[0, 1] == pytest.approx(yaw_kgm2 + 0.06 + 0.7 * 78.71**2 * 1.2e-4)
    current = np.full((n, 2), (rolling_nm + body_nm + rotor_nm) / TORQUE_PER_A + 0.59)
    signals = wheel_signals(_run(current, speed), PROFILE, MAPPING.current, PERIOD_S)
    np.testing.assert_allclose(signals.inertial_torque_nm, body_nm + rotor_nm, rtol=1e-9)
    np.testing.assert_allclose(signals.rolling_torque_nm, rolling_nm, rtol=1e-9)
    row = dict(zip(feature_names(11, PERIOD_S), run_window_features(signals, 11)[5]))
    assert row["cr_straight"] == pytest.approx(cr_true, rel=1e-9)


def test_turning_is_measured_and_excluded_from_straight_cr():
    """A pivot turn (v_L = -v_R) has yaw rate 2 v / W, no straight samples, a spin fraction of 1."""
    current = np.full((20, 2), 9.0)
    speed = np.tile([-0.3, 0.3], (20, 1))
    signals = wheel_signals(_run(current, speed), PROFILE, MAPPING.current, PERIOD_S)
    assert signals.yaw_rate_radps == pytest.approx(np.full(20, 0.6 / 0.55))
    row = dict(zip(feature_names(11, PERIOD_S), run_window_features(signals, 11)[0]))
    assert np.isnan(row["cr_straight"]) and row["straight_frac"] == 0.0
    assert row["spin_frac"] == 1.0 and row["yaw_rate_abs_mean_radps"] == pytest.approx(0.6 / 0.55)


def test_band_powers_find_a_texture_frequency():
    """A torque ripple at one rfft bin shows in that bin's band power, not the others."""
    n = 11
    k = 2
    t = np.arange(40)
    ripple = 0.5 * np.sin(2 * np.pi * k * t / n)
    current = np.repeat((4.0 + ripple)[:, None], 2, axis=1)
    signals = wheel_signals(_run(current, np.full((40, 2), 0.5)), PROFILE, MAPPING.current, PERIOD_S)
    names = feature_names(n, PERIOD_S)
    bands = [i for i, name in enumerate(names) if name.startswith("left_drive_band_")]
    row = run_window_features(signals, n)[0]
    assert int(np.argmax(row[bands])) == k - 1
    assert names[bands[k - 1]] == f"left_drive_band_{k * 6.5 / n:.2f}hz_log_power"


def test_current_readings_keep_what_the_torque_clip_discards():
    """A 0 A reading and the 0.59 A rest bias are both zero torque; the current order statistics
    still tell them apart, and they are the reading as logged (no bias removed)."""
    speed = np.full((11, 2), 0.3)
    rows = []
    for low_a in (0.0, 0.59):
        current = np.full((11, 2), 2.0)
        current[:4, 0] = low_a
        signals = wheel_signals(_run(current, speed), PROFILE, MAPPING.current, PERIOD_S)
        rows.append(dict(zip(feature_names(11, PERIOD_S), run_window_features(signals, 11)[0])))
    zero, bias = rows
    assert zero["left_resist_order_0_nm"] == bias["left_resist_order_0_nm"] == pytest.approx(0.0)
    assert zero["left_current_order_0_a"] == 0.0 and bias["left_current_order_0_a"] == 0.59
    assert zero["left_current_order_10_a"] == 2.0 and zero["right_current_order_0_a"] == 2.0
