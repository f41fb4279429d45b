"""Torque features of wheel-service windows: the paper's rolling-torque statistics at 6.5 Hz.

The paper reads rolling resistance from an RTOB at 2 kHz (Fig. 4). A wheel service logging the
driver's current and the wheel speed a few times a second gives the same quantity more coarsely:

- drive torque per side, wheel side: ``K_t * n * eta * (|I| - bias)``, signed by the direction of
  the wheel speed when the driver reports an unsigned magnitude (the RTOB's ``K_tn I``, friction
  lumped into the bias);
- inertial torque from the speed derivative: ``(M_theta R^2 + eta n^2 J_m) theta_dd`` with
  ``theta_dd = dv/dt / R`` per side, the body and wheels of eq. (19)-(20) plus each motor's rotor
  reflected through its gear, as the twin's plant has it (``inertia_matrix_kgm2``);
- rolling torque = drive - inertial (eq. (5)), and ``C_r = tau / (R N)`` (eq. (6)) on straight
  samples.

A skid-steer robot scrubs its tyres sideways to turn, which raises the current far above rolling
resistance (the paper drops curved paths for the same reason, Section IV). Turning is kept as a
measured quantity instead: yaw rate ``(v_R - v_L) / W``, the torque-versus-yaw-rate slope inside
the window (the scrubbing resistance, itself a terrain property) and ``C_r`` over the straight
samples only. Features are direction-invariant (torque opposing the motion, speed magnitudes):
which way a driver happened to go is not a terrain property.

The driver's current readings themselves are kept too, as the window's order statistics per side
(magnitude as logged, no bias removed, no clip). The torque above maps two different readings to
the same zero: the 0.59 A rest bias and the driver's 0 A, which on BorealTC comes almost only on
the inner wheel of a turn (20-37 % of inner-wheel samples in turns on ASPHALT, FLOORING, ICE and
SNOW, at most 0.3 % on the outer wheel) and when slowing down, i.e. a wheel being braked, whose
negative current the unsigned driver cannot report. How often the inner side brakes rather than
drives is the skid-steer balance of lateral friction against rolling resistance, a terrain
property. The readings also skip the inertial term, whose speed derivative from 1/127 m/s steps
is noisy. They raised BorealTC's per-window accuracy from 90.3 % to 90.7 % under the published
protocol and from 71.8 % to 74.2 % grouped by run, measured before the rotor's inertia joined the
inertial torque; with it these features give 90.7 % and 73.6 % trained on the protocol's placed
windows, 91.3 % and 75.5 % on every window start (``evaluate`` module docstring).

Spectral features are band powers of the window's Hann-weighted periodogram up to Nyquist
(3.25 Hz at 6.5 Hz): the paper's 3 dB cutoffs (0.7 Hz tar road, 4.0 Hz cement) fall at or beyond
what this rate can see, so the band shape is kept rather than one cutoff.

All functions work on whole runs at once: ``run_window_features`` computes every window start of a
run in one vectorised pass, and a protocol picks the starts it needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from services.estimator.dataset.reader import CurrentModel, WheelRun
from services.estimator.profile import RobotProfile
from services.estimator.twin.twin import body_mass_matrix

MOVING_SPEED_MPS = 0.05  # slower than this (about 6 speed quanta of 1/127 m/s) counts as standing
STRAIGHT_YAW_RATE_RADPS = 0.15  # slower turning than this counts as driving straight
SLOPE_MIN_YAW_SPREAD_RAD2PS2 = 1e-4  # sum of squared yaw-rate deviations below this: no turn slope
SLOPE_MIN_SPEED_SPREAD_M2PS2 = 1e-4  # about two speed quanta of spread over a window
SIDES = ("left", "right")


def inertia_matrix_kgm2(profile: RobotProfile, gear_efficiency: float) -> np.ndarray:
    """Wheel-side inertia [left, right] in kg m^2: ``tau = (M_theta R^2 + eta n^2 J_m I) theta_dd``.

    ``M_theta R^2`` is eq. (19)-(20); the rotor's ``n^2 J_m`` is on the diagonal, as in the twin's
    plant (``body_mass_matrix``), because it is almost as large as the body's share (0.74 against
    0.82 kg m^2 on the Husky): left out, every acceleration reads as rolling resistance. The rotor
    is on the motor side of the gear, like the current's torque ``K_t I``, so its inertial torque
    reaches the wheel through the same efficiency ``eta`` as the drive torque ``K_t n eta I`` does
    (``K_t I = J_m n theta_dd + tau_gear / (eta n)``); the twin has no gear loss, i.e. ``eta = 1``.
    """
    motors = [getattr(profile.motor, side) for side in SIDES]
    return body_mass_matrix(profile, tuple(gear_efficiency * motor.rotor_inertia_kgm2 for motor in motors))


@dataclass(frozen=True)
class WheelSignals:
    """Per-sample physical signals of one run, columns [left, right], wheel side."""

    sample_period_s: float
    wheel_radius_m: float
    speed_mps: np.ndarray
    drive_torque_nm: np.ndarray
    inertial_torque_nm: np.ndarray
    rolling_torque_nm: np.ndarray
    yaw_rate_radps: np.ndarray
    forward_speed_mps: np.ndarray
    cr_scale_nm: np.ndarray  # R * N per side: divides a rolling torque into C_r (eq. (6))
    current_reading_a: np.ndarray  # |I| as the driver logged it: no bias removed, no clip


def wheel_signals(run: WheelRun, profile: RobotProfile, current: CurrentModel, sample_period_s: float) -> WheelSignals:
    """Torques and kinematics of every sample of ``run``."""
    radius_m = profile.body.wheel_radius_m
    torque_per_a = np.array(
        [
            getattr(profile.motor, side).torque_constant_nm_per_a * getattr(profile.motor, side).gear_ratio * current.gear_efficiency
            for side in SIDES
        ]
    )
    speed = run.speed_mps
    if current.signed:
        magnitude = np.maximum(np.abs(run.current_a) - current.bias_a, 0.0)
        drive = np.sign(run.current_a) * magnitude * torque_per_a
    else:
        direction = np.where(speed < 0, -1.0, 1.0)
        drive = direction * np.maximum(run.current_a - current.bias_a, 0.0) * torque_per_a
    if run.n_samples >= 3:
        accel_mps2 = np.gradient(speed, sample_period_s, axis=0)
    else:
        accel_mps2 = np.zeros_like(speed)
    theta_dd = accel_mps2 / radius_m
    inertial = theta_dd @ inertia_matrix_kgm2(profile, current.gear_efficiency).T
    return WheelSignals(
        sample_period_s=sample_period_s,
        wheel_radius_m=radius_m,
        speed_mps=speed,
        drive_torque_nm=drive,
        inertial_torque_nm=inertial,
        rolling_torque_nm=drive - inertial,
        yaw_rate_radps=(speed[:, 1] - speed[:, 0]) / profile.body.track_width_m,
        forward_speed_mps=speed.mean(axis=1),
        cr_scale_nm=np.array([radius_m * profile.normal_load_n(side) for side in SIDES]),
        current_reading_a=np.abs(run.current_a),
    )


def _band_names(prefix: str, window_samples: int, sample_period_s: float) -> list[str]:
    freqs = np.fft.rfftfreq(window_samples, sample_period_s)[1:]
    return [f"{prefix}_band_{f:.2f}hz_log_power" for f in freqs]


def feature_names(window_samples: int, sample_period_s: float) -> list[str]:
    """Column names of ``run_window_features``, in order."""
    names: list[str] = []
    for side in SIDES:
        names += [
            f"{side}_resist_mean_nm",
            f"{side}_resist_std_nm",
            f"{side}_resist_q1_nm",
            f"{side}_resist_median_nm",
            f"{side}_resist_q3_nm",
            f"{side}_drive_mean_nm",
            f"{side}_drive_total_variation_nm",
            f"{side}_speed_abs_mean_mps",
            f"{side}_speed_std_mps",
            f"{side}_speed_abs_min_mps",
            f"{side}_speed_abs_max_mps",
            f"{side}_power_mean_w",
            f"{side}_resist_speed_slope_nm_s_per_m",
        ]
        names += _band_names(f"{side}_drive", window_samples, sample_period_s)
        names += [f"{side}_resist_order_{k}_nm" for k in range(window_samples)]
        names += [f"{side}_current_order_{k}_a" for k in range(window_samples)]
    names += [
        "speed_abs_mean_mps",
        "speed_std_mps",
        "accel_abs_mean_mps2",
        "yaw_rate_abs_mean_radps",
        "yaw_rate_abs_max_radps",
        "moving_frac",
        "straight_frac",
        "spin_frac",
        "cr_straight",
        "cr_all",
        "cr_turning",
        "turn_slope_nm_per_radps",
        "turn_intercept_nm",
        "outer_minus_inner_nm",
        "left_right_corr",
        "sum_lag1_autocorr",
    ]
    names += _band_names("sum_drive", window_samples, sample_period_s)
    names += _band_names("speed", window_samples, sample_period_s)
    return names


def _log_band_powers(windows: np.ndarray) -> np.ndarray:
    """log10 of the Hann-weighted periodogram per rfft bin above DC, per window (rows)."""
    taper = np.hanning(windows.shape[1] + 2)[1:-1]
    detrended = windows - windows.mean(axis=1, keepdims=True)
    power = np.abs(np.fft.rfft(detrended * taper, axis=1)[:, 1:]) ** 2
    return np.log10(power + 1e-6)


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    count = mask.sum(axis=1)
    total = np.where(mask, values, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _row_corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    denom = np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 1e-12, (a * b).sum(axis=1) / np.maximum(denom, 1e-12), 0.0)


def _row_slope(x: np.ndarray, y: np.ndarray, min_spread: float) -> np.ndarray:
    """Least-squares slope of y against x per row; NaN where x barely varies (``min_spread``)."""
    x_c = x - x.mean(axis=1, keepdims=True)
    spread = (x_c * x_c).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(spread > min_spread, (x_c * (y - y.mean(axis=1, keepdims=True))).sum(axis=1) / spread, np.nan)


def run_window_features(signals: WheelSignals, window_samples: int) -> np.ndarray:
    """Features of every window ``[k, k + window_samples)`` of a run, row k (n - w + 1 rows).

    Columns follow ``feature_names``; NaN marks a feature the window cannot give (``cr_straight``
    without straight driving, the turn slope without a spread of yaw rates).
    """
    n = signals.speed_mps.shape[0]
    if n < window_samples:
        return np.empty((0, len(feature_names(window_samples, signals.sample_period_s))))

    def win(x: np.ndarray) -> np.ndarray:
        return sliding_window_view(x, window_samples)

    direction = np.where(signals.speed_mps < 0, -1.0, 1.0)
    resist = signals.rolling_torque_nm * direction  # torque opposing the motion (eq. (5))
    drive = signals.drive_torque_nm * direction
    columns: list[np.ndarray] = []
    for i in range(2):
        r = win(resist[:, i])
        d = win(drive[:, i])
        v = win(np.abs(signals.speed_mps[:, i]))
        q = np.quantile(r, [0.25, 0.5, 0.75], axis=1)
        columns += [r.mean(axis=1), r.std(axis=1), q[0], q[1], q[2], d.mean(axis=1)]
        columns += [np.abs(np.diff(d, axis=1)).mean(axis=1), v.mean(axis=1), v.std(axis=1), v.min(axis=1), v.max(axis=1)]
        columns.append((d * v).mean(axis=1) / signals.wheel_radius_m)  # mechanical power, torque * omega
        # Resistance rising with speed (viscous-like: snow, loam) versus flat (hard ground).
        columns.append(_row_slope(v, r, SLOPE_MIN_SPEED_SPREAD_M2PS2))
        columns += list(_log_band_powers(d).T)
        columns += list(np.sort(r, axis=1).T)  # every order statistic: the window's whole distribution
        columns += list(np.sort(win(signals.current_reading_a[:, i]), axis=1).T)

    speed = win(np.abs(signals.forward_speed_mps))
    accel = win(np.abs(np.gradient(signals.forward_speed_mps, signals.sample_period_s)) if n >= 3 else np.zeros(n))
    yaw = win(np.abs(signals.yaw_rate_radps))
    side_speed = win(np.abs(signals.speed_mps).mean(axis=1))
    moving = side_speed > MOVING_SPEED_MPS
    straight = moving & (yaw < STRAIGHT_YAW_RATE_RADPS)
    spinning = win((signals.speed_mps[:, 0] * signals.speed_mps[:, 1] < 0).astype(float)) > 0
    resist_sum = win(resist.sum(axis=1))
    drive_sum = win(drive.sum(axis=1))
    cr = win((resist / signals.cr_scale_nm).mean(axis=1))
    columns += [
        speed.mean(axis=1),
        win(signals.forward_speed_mps).std(axis=1),
        accel.mean(axis=1),
        yaw.mean(axis=1),
        yaw.max(axis=1),
        moving.mean(axis=1),
        straight.mean(axis=1),
        spinning.mean(axis=1),
        _masked_mean(cr, straight),
        _masked_mean(cr, moving),
        _masked_mean(cr, moving & ~straight),
    ]
    # Scrubbing resistance: least-squares line of the summed torque against |yaw rate|.
    slope = _row_slope(yaw, drive_sum, SLOPE_MIN_YAW_SPREAD_RAD2PS2)
    intercept = drive_sum.mean(axis=1) - np.nan_to_num(slope) * yaw.mean(axis=1)
    # In a turn the outer side pushes and the inner side is dragged: their torque difference.
    outer_is_right = win(np.abs(signals.speed_mps[:, 1]) > np.abs(signals.speed_mps[:, 0]))
    d_left, d_right = win(drive[:, 0]), win(drive[:, 1])
    outer_minus_inner = np.where(outer_is_right, d_right - d_left, d_left - d_right).mean(axis=1)
    columns += [
        slope,
        intercept,
        outer_minus_inner,
        _row_corr(d_left, d_right),
        _row_corr(resist_sum[:, :-1], resist_sum[:, 1:]),
    ]
    columns += list(_log_band_powers(drive_sum).T)
    columns += list(_log_band_powers(win(signals.forward_speed_mps)).T)
    return np.column_stack(columns)
