"""The streaming estimator equals its plain per-sample reference, in one piece and in any chunking.

Input is synthetic and analytic: wheel angles from a speed profile with a start, a straight at
constant speed, an arc and a stop; encoder counts are the floor of the angle (as an encoder
reads it); the current references are a smooth drive plus noise. Tolerance 1e-9 (N m, m, rad).
"""

from __future__ import annotations

import numpy as np
import pytest

from estimator_reference import reference_estimate
from services.estimator.pipeline import Estimator, EstimatorInputError, estimate_log
from services.estimator.windows import WindowConfig

FIELDS = ("dob_torque_nm", "rtob_torque_nm", "rolling_torque_nm", "wheel_speed_radps",
          "x_m", "y_m", "yaw_rad", "speed_mps", "yaw_rate_radps", "distance_m")


def synthetic_log(profile, seconds=12.0, seed=3):
    """(time_s, current_ref_a, encoder_counts) of a drive: ramp, 0.3 m/s straight, arc, stop."""
    ts = profile.timing.sample_period_s
    t = np.arange(round(seconds / ts)) * ts
    speed = np.clip(np.minimum(t / 1.0, (seconds - t) / 1.0), 0.0, 1.0) * 0.3
    yaw_rate = np.where((t > 7.0) & (t < 9.0), 0.4, 0.0)
    half = 0.5 * profile.body.track_width_m
    wheel_speed = np.column_stack([speed - half * yaw_rate, speed + half * yaw_rate]) / profile.body.wheel_radius_m
    angle = np.cumsum(wheel_speed, axis=0) * ts
    counts = np.floor(angle / profile.wheel_rad_per_count("left")).astype(np.int64)
    rng = np.random.default_rng(seed)
    current = 0.4 + 0.8 * np.gradient(speed, ts)[:, None] + rng.normal(0.0, 0.01, (len(t), 2))
    return t, current, counts


def run_chunked(profile, log, sizes):
    """Per-sample signals and windows of ``log`` fed in chunks of the given sizes, cycled."""
    est = Estimator(profile)
    t, current, counts = log
    parts, windows, k, i = [], [], 0, 0
    while k < len(t):
        n = sizes[i % len(sizes)]
        chunk = est.feed(t[k:k + n], current[k:k + n], counts[k:k + n])
        parts.append(chunk)
        windows += chunk.windows
        k += n
        i += 1
    windows += est.finish()
    signals = {f: np.concatenate([getattr(c, f) for c in parts]) for f in FIELDS}
    np.testing.assert_allclose(est.odometry.pose, (signals["x_m"][-1], signals["y_m"][-1], signals["yaw_rad"][-1]))
    return signals, windows


@pytest.fixture(scope="module")
def log(profile):
    return synthetic_log(profile)


@pytest.fixture(scope="module")
def reference(profile, log):
    return reference_estimate(profile, *log)


@pytest.fixture(scope="module")
def whole(profile, log):
    return run_chunked(profile, log, [len(log[0])])


@pytest.mark.parametrize("sizes", [[1], [100], [7, 1, 250, 33], [4999, 2]])
def test_chunked_equals_whole_equals_reference(profile, log, reference, whole, sizes):
    signals, windows = run_chunked(profile, log, sizes)
    for f in FIELDS:
        np.testing.assert_allclose(signals[f], reference[f], rtol=0, atol=1e-9, err_msg=f)
        np.testing.assert_allclose(signals[f], whole[0][f], rtol=0, atol=1e-9, err_msg=f)
    assert [(w.t_start_s, w.t_end_s) for w in windows] == [(w.t_start_s, w.t_end_s) for w in whole[1]]
    for a, b in zip(windows, whole[1]):
        assert a.left.mean_torque_nm == pytest.approx(b.left.mean_torque_nm, abs=1e-9)
        assert a.cutoff_hz == pytest.approx(b.cutoff_hz, rel=1e-6, nan_ok=True)


def test_synthetic_drive_physics(profile, log, whole):
    """The straight is found, the arc is not in it, and the numbers follow from the input."""
    signals, windows = whole
    t, current, counts = log
    assert len(windows) == 1
    w = windows[0]
    # steady between the ramp (ends at 1 s) and the arc (starts at 7 s): judged over a trailing
    # 0.5 s baseline, trimmed by 0.5 s, cut to whole wheel revolutions (1.57 s at 0.3 m/s)
    assert 1.5 <= w.t_start_s <= 2.0
    assert 6.0 <= w.t_end_s <= 6.55
    revolutions = w.distance_m / (2 * np.pi * profile.body.wheel_radius_m)
    assert revolutions == pytest.approx(round(revolutions), abs=0.01) and round(revolutions) >= 2
    assert w.speed_mps == pytest.approx(0.3, rel=1e-3)
    # at constant speed the rolling torque is n (K_tn I - friction): here I = 0.4 A + noise
    m = profile.motor.left
    f = profile.friction.left
    expected = m.gear_ratio * (m.torque_constant_nm_per_a * 0.4 - f.coulomb_pos_nm
                               - f.viscous_nms_per_rad * m.gear_ratio * 0.3 / profile.body.wheel_radius_m)
    assert w.left.mean_torque_nm == pytest.approx(expected, rel=2e-3)
    # the dead-reckoned path: straight along x, then the arc turns left by 0.4 rad/s * 2 s
    assert signals["yaw_rad"][-1] == pytest.approx(0.8, abs=2e-3)
    travelled = np.sum(np.abs(np.diff(counts, axis=0)).mean(axis=1)) * profile.wheel_rad_per_count("left") \
        * profile.body.wheel_radius_m
    assert signals["distance_m"][-1] == pytest.approx(travelled, rel=1e-6)


def test_bad_chunk_is_refused_and_leaves_state_unchanged(profile, log):
    t, current, counts = log
    est = Estimator(profile)
    est.feed(t[:100], current[:100], counts[:100])
    bad_current = current[100:200].copy()
    bad_current[5, 1] = np.nan
    with pytest.raises(EstimatorInputError, match=r"sample 105 .*current_ref_a\[right\].*not finite"):
        est.feed(t[100:200], bad_current, counts[100:200])
    with pytest.raises(EstimatorInputError, match=r"time_s: does not increase"):
        est.feed(t[50:150], current[100:200], counts[100:200])
    with pytest.raises(EstimatorInputError, match=r"time_s: steps by"):
        est.feed(t[110:210], current[100:200], counts[100:200])
    jump = counts[100:200].copy()
    jump[3:, 0] += 10_000
    with pytest.raises(EstimatorInputError, match=r"sample 103 .*encoder_counts\[left\]: jumps by 10000"):
        est.feed(t[100:200], current[100:200], jump)
    with pytest.raises(EstimatorInputError, match="shapes"):
        est.feed(t[100:200], current[100:200, 0], counts[100:200])
    # after the refusals the stream continues exactly as if they never happened
    rest = est.feed(t[100:], current[100:], counts[100:])
    ref = estimate_log_signals(profile, log)
    np.testing.assert_allclose(rest.rolling_torque_nm, ref.rolling_torque_nm[100:], atol=1e-12)


def test_an_implausible_current_or_a_wrapping_count_is_refused_before_any_state_changes(profile, log):
    """Finite but not physical: 1e100 A (its squares overflow the window features) and a count
    going to -2**63 (the int64 difference wraps). Both refused with the state unchanged, and the
    stream then runs on exactly as if they never came."""
    t, current, counts = log
    est = Estimator(profile)
    assert est.max_current_a == 40.0  # ten times the 4 A motor current limit
    est.feed(t[:100], current[:100], counts[:100])
    huge = current[100:200].copy()
    huge[7, 0] = 1e100
    with pytest.raises(EstimatorInputError, match=r"sample 107 .*current_ref_a\[left\]: current reference 1e\+100 A "
                       r"is beyond the plausible magnitude of 40 A"):
        est.feed(t[100:200], huge, counts[100:200])
    wrapped = counts[100:200].copy()
    wrapped[4, 1] = np.iinfo(np.int64).min
    with pytest.raises(EstimatorInputError, match=r"sample 104 .*encoder_counts\[right\]: jumps by "
                       rf"{-2**63 - int(counts[103, 1])} counts"):
        est.feed(t[100:200], current[100:200], wrapped)
    assert est.samples_seen == 100
    rest = est.feed(t[100:], current[100:], counts[100:])
    ref = estimate_log_signals(profile, log)
    np.testing.assert_allclose(rest.rolling_torque_nm, ref.rolling_torque_nm[100:], atol=1e-12)
    np.testing.assert_allclose(rest.distance_m, ref.distance_m[100:], atol=1e-12)


def estimate_log_signals(profile, log):
    from services.estimator.logio import RobotLog

    t, current, counts = log
    return estimate_log(profile, RobotLog(time_s=t, current_ref_a=current, encoder_counts=counts,
                                          source="synthetic")).signals


def feed_in_chunks(profile, log, window_config, keep_chunks):
    """(rolling torque, windows) of ``log`` in 50 ms chunks; the chunks are kept alive, or copied
    and dropped at once (which lets the estimator reuse their history slab)."""
    est = Estimator(profile, window_config=window_config)
    t, current, counts = log
    chunks, torque, windows = [], [], []
    for k in range(0, len(t), 100):
        chunk = est.feed(t[k:k + 100], current[k:k + 100], counts[k:k + 100])
        (chunks if keep_chunks else torque).append(chunk if keep_chunks else chunk.rolling_torque_nm.copy())
        windows += chunk.windows
    windows += est.finish()
    if keep_chunks:
        torque = [c.rolling_torque_nm for c in chunks]
    return np.concatenate(torque), windows


@pytest.mark.parametrize("window_s", [None, 5.0])
def test_long_stream_across_history_slabs(profile, window_s):
    """40 s (80 000 samples) in 50 ms chunks, past several history slabs: whole straights (a 30 s
    window outgrows a slab) and 5 s windows (slabs are recycled once their chunks are gone).
    Kept chunks are never overwritten; kept or dropped, the signals equal the reference and the
    windows are the same."""
    log = synthetic_log(profile, seconds=40.0, seed=5)
    ref = reference_estimate(profile, *log)
    config = WindowConfig(max_duration_s=window_s)
    kept, kept_windows = feed_in_chunks(profile, log, config, keep_chunks=True)
    dropped, dropped_windows = feed_in_chunks(profile, log, config, keep_chunks=False)
    for torque in (kept, dropped):
        np.testing.assert_allclose(torque, ref["rolling_torque_nm"], rtol=0, atol=1e-9)
    longest = max(w.t_end_s - w.t_start_s for w in kept_windows)
    assert longest > 25.0 if window_s is None else longest <= window_s
    assert [w.to_dict() for w in kept_windows] == [w.to_dict() for w in dropped_windows]


def test_a_start_at_speed_is_steady_from_the_first_sample(profile):
    """Started with the increment it is driving at, the estimator reads constant speed and, at
    constant current, the rolling torque n (K_tn I - friction) from the first sample on: no
    start-up transient (a live stream restarting it after lost samples mid-drive). Started at rest
    on the same input, it takes a spike of several N m while its speed estimate catches up."""
    n, increment, current_a = 2000, 16, 0.4
    ts = profile.timing.sample_period_s
    time_s = 100.0 + ts * np.arange(n)
    counts = np.column_stack([increment * np.arange(1, n + 1)] * 2).astype(np.int64)
    current = np.full((n, 2), current_a)
    wheel_radps = np.array([increment * profile.wheel_rad_per_count(w) / ts for w in ("left", "right")])
    expected_nm = np.array([
        m.gear_ratio * (m.torque_constant_nm_per_a * current_a - f.coulomb_pos_nm
                        - f.viscous_nms_per_rad * m.gear_ratio * w)
        for m, f, w in ((profile.motor.left, profile.friction.left, wheel_radps[0]),
                        (profile.motor.right, profile.friction.right, wheel_radps[1]))
    ])
    steady = Estimator(profile, start_increment_counts=(increment, increment)).feed(time_s, current, counts)
    assert np.allclose(steady.wheel_speed_radps, wheel_radps, rtol=1e-12)
    assert np.allclose(steady.rolling_torque_nm, expected_nm, rtol=1e-9)
    assert steady.distance_m[0] == pytest.approx(increment * profile.wheel_rad_per_count("left")
                                                 * profile.body.wheel_radius_m, rel=1e-12)
    at_rest = Estimator(profile).feed(time_s, current, counts)
    assert np.abs(at_rest.rolling_torque_nm[:400] - expected_nm).max() > 1.0
