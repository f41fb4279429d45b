"""The twin's plant against the physics in docs/physics.md, with numbers from the physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit
from scipy import optimize, signal

from services.estimator.profile import DEFAULT_PROFILE, WHEELS, load_profile
from services.estimator.twin import (
    Mission, Segment, TerrainCatalogue, Twin, freewheel_mission, load_terrains, simulate, straight_mission,
)
from services.estimator.twin.friction import friction_torque_nm
from services.estimator.twin.terrain import texture_step

PROFILE = load_profile()
CATALOGUE = load_terrains()
TS = PROFILE.timing.sample_period_s
FS = 1.0 / TS


def _friction_nm(motor_speed_radps: np.ndarray, wheel: str) -> np.ndarray:
    f = PROFILE.plant_friction(wheel)
    return np.array(
        [friction_torque_nm(w, f.coulomb_pos_nm, f.coulomb_neg_nm, f.viscous_nms_per_rad) for w in motor_speed_radps]
    )


def _whole_revolutions(angle_rad: np.ndarray, first: int, last: int) -> slice:
    """Samples from ``first`` covering a whole number of wheel revolutions (eccentricity averages out)."""
    revs = math.floor((angle_rad[last] - angle_rad[first]) / (2 * math.pi))
    assert revs >= 3
    end = int(np.searchsorted(angle_rad, angle_rad[first] + revs * 2 * math.pi))
    return slice(first, end)


def _cruise(truth, speed_mps: float) -> tuple[int, int]:
    """First and last sample of the cruise phase, 1 s in from each end."""
    idx = np.flatnonzero(np.isclose(np.abs(truth.speed_mps), abs(speed_mps), rtol=0.02))
    return idx[0] + int(1.0 / TS), idx[-1] - int(1.0 / TS)


def _wheel_torque_from_log(log, truth, window: slice, i: int, wheel: str) -> float:
    """Mean of K_t I_ref n - n tau_f(n w): what drives the wheel, net of the true motor friction."""
    motor = getattr(PROFILE.motor, wheel)
    n = motor.gear_ratio
    kt = motor.torque_constant_nm_per_a * (1 + PROFILE.twin.torque_constant_error_frac)
    drive = kt * log.current_ref_a[window, i] * n
    friction = n * _friction_nm(n * truth.wheel_speed_radps[window, i], wheel)
    return float(np.mean(drive - friction))


def _without_texture(catalogue: TerrainCatalogue) -> TerrainCatalogue:
    return TerrainCatalogue(catalogue.names, catalogue.cr, catalogue.corner_hz, np.zeros_like(catalogue.cr))


@pytest.mark.parametrize("terrain", CATALOGUE.names)
def test_steady_state_torque_is_rolling_resistance(terrain):
    """Eq. (5)-(6): at constant speed the net drive torque is R C_r N_w (texture off), within 1 %."""
    log, truth = simulate(PROFILE, straight_mission(0.2, 3.0), world=terrain, terrains=_without_texture(CATALOGUE))
    first, last = _cruise(truth, 0.2)
    for i, wheel in enumerate(WHEELS):
        window = _whole_revolutions(truth.wheel_angle_rad[:, i], first, last)
        expected = PROFILE.body.wheel_radius_m * CATALOGUE.cr[CATALOGUE.index(terrain)] * PROFILE.normal_load_n(wheel)
        assert _wheel_torque_from_log(log, truth, window, i, wheel) == pytest.approx(expected, rel=0.01)
        assert np.mean(truth.rolling_torque_nm[window, i]) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("terrain", CATALOGUE.names)
def test_steady_state_torque_matches_true_rolling_torque_with_texture(terrain):
    """With the texture on, the drive torque follows the true rolling torque, within 1 % of R C_r N_w."""
    log, truth = simulate(PROFILE, straight_mission(0.2, 3.0), world=terrain, seed=3)
    first, last = _cruise(truth, 0.2)
    for i, wheel in enumerate(WHEELS):
        window = _whole_revolutions(truth.wheel_angle_rad[:, i], first, last)
        scale = PROFILE.body.wheel_radius_m * CATALOGUE.cr[CATALOGUE.index(terrain)] * PROFILE.normal_load_n(wheel)
        measured = _wheel_torque_from_log(log, truth, window, i, wheel)
        assert abs(measured - np.mean(truth.rolling_torque_nm[window, i])) < 0.01 * scale
        texture = truth.texture_torque_nm[:, i]
        assert texture.std() == pytest.approx(CATALOGUE.texture_rms_frac[CATALOGUE.index(terrain)] * scale, rel=0.25)


@pytest.mark.parametrize(
    ("terrain", "speed_mps", "accel_mps2"),
    [("sand", 0.05, 0.2), ("polished_cement", 0.6, 0.5), ("grass", 0.3, 0.3)],
)
def test_speed_is_held_on_a_10m_straight(terrain, speed_mps, accel_mps2):
    """The paper's run: 10 m at constant speed; mean speed error << 1 %, the robot ends 10 m on."""
    _, truth = simulate(PROFILE, straight_mission(speed_mps, 10.0, accel_mps2), world=terrain, seed=1)
    first, last = _cruise(truth, speed_mps)
    cruise_s = (last - first) * TS
    assert cruise_s > 10.0 / speed_mps - speed_mps / accel_mps2 - 3.0
    assert np.mean(truth.speed_mps[first:last]) == pytest.approx(speed_mps, rel=1e-3)
    assert truth.x_m[-1] == pytest.approx(10.0, rel=0.005)
    assert abs(truth.y_m[-1]) < 0.05
    assert abs(truth.speed_mps[-1]) < 1e-3


@njit
def _texture_process(pole, white):
    out = np.empty_like(white)
    state = 0.0
    gain = np.sqrt(1.0 - pole * pole)
    for k in range(white.shape[0]):
        state = texture_step(state, pole, gain, white[k])
        out[k] = state
    return out


def _corner_hz(x: np.ndarray, guess_hz: float) -> float:
    """Fit the first-order low-pass PSD P0 / (1 + (f/fc)^2) to a Welch spectrum (log domain)."""
    f, psd = signal.welch(x, fs=FS, nperseg=1 << int(round(math.log2(FS * 6 / guess_hz))))
    sel = (f > 0) & (f < 8 * guess_hz)

    def model(freq, log_p0, log_fc):
        return log_p0 - np.log1p((freq / np.exp(log_fc)) ** 2)

    (_, log_fc), _ = optimize.curve_fit(model, f[sel], np.log(psd[sel]), p0=(np.log(psd[1]), np.log(guess_hz)))
    return math.exp(log_fc)


@pytest.mark.parametrize("terrain", CATALOGUE.names)
def test_texture_spectrum_has_the_terrain_corner(terrain):
    """Table 1: the texture's 3 dB corner is the terrain's corner_hz, within 10 %; unit variance."""
    k = CATALOGUE.index(terrain)
    corner = CATALOGUE.corner_hz[k]
    white = np.random.default_rng(11).standard_normal(int(3000 / corner * FS))
    x = _texture_process(CATALOGUE.texture_pole(TS)[k], white)
    assert _corner_hz(x, corner) == pytest.approx(corner, rel=0.10)
    assert x.std() == pytest.approx(1.0, rel=0.03)


def test_twin_texture_is_that_process_driven_by_its_seeded_noise():
    """The twin's texture torque is texture_rms_frac * R C_r N_w times the process above, fed by
    the documented noise stream (2 phases, then 4 normals per sample: 2 current, 2 texture)."""
    mission = Mission(segments=(Segment(kind="hold", speed_mps=0.3, duration_s=5.0),), settle_s=0.0)
    _, truth = simulate(PROFILE, mission, world="tar_road", seed=9)
    rng = np.random.default_rng(9)
    rng.uniform(size=2)
    noise = rng.standard_normal((len(truth), 4))
    k = CATALOGUE.index("tar_road")
    for i, wheel in enumerate(WHEELS):
        scale = CATALOGUE.texture_rms_frac[k] * PROFILE.body.wheel_radius_m * CATALOGUE.cr[k] * PROFILE.normal_load_n(wheel)
        expected = scale * _texture_process(CATALOGUE.texture_pole(TS)[k], noise[:, 2 + i])
        np.testing.assert_allclose(truth.texture_torque_nm[:, i], expected, rtol=1e-12, atol=1e-15)


def test_eccentricity_is_at_the_wheel_rotation_frequency():
    """Fig. 11: wheels lifted at constant speed, the current reference oscillates once per wheel turn."""
    rim_speed = 0.3
    log, truth = simulate(PROFILE, freewheel_mission([rim_speed], hold_s=42.0), freewheel=True, seed=2)
    wheel_hz = rim_speed / PROFILE.body.wheel_radius_m / (2 * math.pi)
    hold = np.flatnonzero(np.isclose(truth.wheel_speed_radps[:, 0], rim_speed / PROFILE.body.wheel_radius_m, rtol=0.01))
    for i in range(2):
        window = _whole_revolutions(truth.wheel_angle_rad[:, i], hold[0] + 2000, hold[-1] - 2000)
        x = log.current_ref_a[window, i] - log.current_ref_a[window, i].mean()
        spectrum = np.abs(np.fft.rfft(x * np.hanning(x.size)))
        freqs = np.fft.rfftfreq(x.size, TS)
        peak = freqs[np.argmax(spectrum)]
        assert peak == pytest.approx(wheel_hz, abs=freqs[1])
        amplitude_a = PROFILE.twin.eccentricity_torque_left_nm if i == 0 else PROFILE.twin.eccentricity_torque_right_nm
        amplitude_a /= PROFILE.motor.left.gear_ratio * PROFILE.motor.left.torque_constant_nm_per_a
        assert np.sqrt(2) * x.std() == pytest.approx(amplitude_a, rel=0.25)


def test_freewheel_has_no_ground_torque():
    """Fig. 8: wheels lifted, the drive torque at constant speed is only friction (plus eccentricity)."""
    speeds = [0.2, -0.2]
    log, truth = simulate(PROFILE, freewheel_mission(speeds, hold_s=12.0), freewheel=True, seed=4)
    assert np.all(truth.rolling_torque_nm == 0.0)
    assert np.all(truth.x_m == 0.0) and np.all(truth.y_m == 0.0) and np.all(truth.yaw_rad == 0.0)
    cement = PROFILE.body.wheel_radius_m * CATALOGUE.cr[CATALOGUE.index("polished_cement")] * PROFILE.normal_load_n("left")
    for v in speeds:
        for i, wheel in enumerate(WHEELS):
            hold = np.flatnonzero(np.isclose(truth.wheel_speed_radps[:, i], v / PROFILE.body.wheel_radius_m, rtol=0.01))
            window = _whole_revolutions(np.abs(truth.wheel_angle_rad[:, i] - truth.wheel_angle_rad[hold[0], i]),
                                        hold[0] + 2000, hold[-1] - 2000)
            window = slice(window.start, window.stop)
            assert abs(_wheel_torque_from_log(log, truth, window, i, wheel)) < 0.02 * cement


def test_encoder_counts_are_the_floor_of_the_true_motor_angle():
    log, truth = simulate(PROFILE, straight_mission(0.4, 2.0), world="gravel", seed=6)
    for i, wheel in enumerate(WHEELS):
        n = getattr(PROFILE.motor, wheel).gear_ratio
        per_rad = PROFILE.encoder.pulses_per_rev * PROFILE.encoder.quadrature_factor / (2 * math.pi)
        expected = np.floor(truth.wheel_angle_rad[:, i] * n * per_rad).astype(np.int64)
        np.testing.assert_array_equal(log.encoder_counts[:, i], expected)
    travelled = log.encoder_counts[-1].mean() * PROFILE.wheel_rad_per_count("left") * PROFILE.body.wheel_radius_m
    assert travelled == pytest.approx(truth.x_m[-1], abs=0.002)


def test_current_reference_respects_the_limit():
    """A hard acceleration saturates the driver; I_ref never exceeds current_limit_a."""
    log, truth = simulate(PROFILE, straight_mission(0.6, 1.0, accel_mps2=20.0), world="sand")
    limit = PROFILE.motor.left.current_limit_a
    assert np.max(np.abs(log.current_ref_a)) == pytest.approx(limit)
    assert truth.x_m[-1] == pytest.approx(1.0, abs=0.05)


def test_yaw_follows_the_wheel_angles():
    """Eq. (18): phi = R / W (theta_r - theta_l) under pure rolling."""
    twin = Twin(PROFILE, Mission(segments=(Segment(kind="arc", radius_m=1.5, angle_deg=120.0, speed_mps=0.3),)),
                world="rubber_carpet")
    _, truth = twin.step(twin.total_samples)
    phi = PROFILE.body.wheel_radius_m / PROFILE.body.track_width_m * (
        truth.wheel_angle_rad[:, 1] - truth.wheel_angle_rad[:, 0]
    )
    np.testing.assert_allclose(truth.yaw_rad, phi, atol=1e-9)
    assert math.degrees(truth.yaw_rad[-1]) == pytest.approx(120.0, abs=1.0)
    radius = np.hypot(truth.x_m[-1], truth.y_m[-1] - 1.5)
    assert radius == pytest.approx(1.5, abs=0.02)


def test_a_twin_section_without_friction_keys_has_the_nominal_friction(tmp_path):
    """[twin] lists how the plant departs from nominal: an omitted friction key is the nominal
    [friction], not a frictionless motor. At cruise the drive torque net of the true rolling
    torque is then n tau_f(n w) with the nominal terms (with no plant friction it was ~0)."""
    path = tmp_path / "lag_only.toml"
    nominal_part = DEFAULT_PROFILE.read_text().split("\n[twin]\n")[0]
    path.write_text(nominal_part + "\n[twin]\ncurrent_lag_time_constant_s = 0.0004\n")
    profile = load_profile(path)
    log, truth = simulate(profile, straight_mission(0.2, 3.0), world="polished_cement",
                          terrains=_without_texture(CATALOGUE))
    first, last = _cruise(truth, 0.2)
    for i, wheel in enumerate(WHEELS):
        nominal = getattr(profile.friction, wheel)
        assert profile.plant_friction(wheel) == nominal
        window = _whole_revolutions(truth.wheel_angle_rad[:, i], first, last)
        motor = getattr(profile.motor, wheel)
        n = motor.gear_ratio
        net = np.mean(motor.torque_constant_nm_per_a * n * log.current_ref_a[window, i]
                      - truth.rolling_torque_nm[window, i])
        w_m = n * np.mean(truth.wheel_speed_radps[window, i])
        expected = n * (nominal.coulomb_pos_nm + nominal.viscous_nms_per_rad * w_m)
        assert net == pytest.approx(expected, rel=0.02)
