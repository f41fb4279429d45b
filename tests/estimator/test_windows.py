"""Steady straight window detection on block signals built from an analytic motion, driving the
compiled detector steps the estimator's kernel calls at each block boundary."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.estimator.windows import (
    DP_BLOCK_N, DP_MIN_N, DP_RING_N, WindowConfig, detector_boundary, detector_close, detector_params, detector_state,
    whole_revolutions_end,
)

TS = 0.0005
RADIUS = 0.075
RAD_PER_COUNT = 2 * math.pi / 30400


def motion(segments):
    """(time, wheel angles (n, 2) from floor counts, yaw) from [(duration_s, speed_mps, yaw_rate_radps), ...]."""
    speed = np.concatenate([np.full(round(d / TS), v) for d, v, _ in segments])
    yaw_rate = np.concatenate([np.full(round(d / TS), r) for d, _, r in segments])
    counts = np.floor(np.cumsum(speed / RADIUS) * TS / RAD_PER_COUNT).astype(np.int64)
    angle = counts * RAD_PER_COUNT
    return np.arange(len(speed)) * TS, np.column_stack([angle, angle]), np.cumsum(yaw_rate) * TS


def detect(config, t, angle, yaw):
    """Windows ``[(start, stop), ...]`` (sample indices) of the whole motion, stream closed at the end."""
    params = detector_params(config, sample_period_s=TS, wheel_radius_m=RADIUS)
    state = detector_state(params)
    left, right = np.ascontiguousarray(angle[:, 0]), np.ascontiguousarray(angle[:, 1])
    emitted = np.empty((len(t) // int(params[DP_MIN_N]) + 2, 2), dtype=np.int64)
    n = 0
    for i in range(0, len(t), int(params[DP_BLOCK_N])):
        n = detector_boundary(state, params, i, t[i], 0.5 * (left[i] + right[i]), yaw[i], left, right, 0, emitted, n)
    n = detector_close(state, params, left, right, 0, emitted, n)
    return [tuple(w) for w in emitted[:n].tolist()]


def revolution_s(speed_mps):
    return 2 * math.pi * RADIUS / speed_mps


def test_straight_between_stops_and_turn_is_one_trimmed_window():
    t, angle, yaw = motion([(2, 0.0, 0), (10, 0.2, 0), (3, 0.0, 0.8), (6, 0.4, 0), (1, 0.0, 0)])
    windows = [(a * TS, b * TS) for a, b in detect(WindowConfig(), t, angle, yaw)]
    assert len(windows) == 2
    (s1, e1), (s2, e2) = windows
    # starts: the run is found after the 0.5 s baseline, then trimmed 0.5 s; ends: 0.5 s before the
    # turn (or the stop), pulled back to whole wheel revolutions
    assert 2.5 <= s1 <= 3.1 and 11.5 - revolution_s(0.2) <= e1 <= 11.5 + 1e-9
    assert 15.5 <= s2 <= 16.1 and 20.5 - revolution_s(0.4) <= e2 <= 20.5 + 1e-9


def test_windows_span_whole_revolutions():
    t, angle, yaw = motion([(1, 0.0, 0), (12, 0.25, 0), (1, 0.0, 0)])
    (start, stop), = detect(WindowConfig(), t, angle, yaw)
    travel = np.abs(angle[:, 0] - angle[start, 0])
    k = math.floor(travel[stop] / (2 * math.pi))  # sample stop is the first past k revolutions
    assert k >= 3 and travel[stop] >= k * 2 * math.pi > travel[stop - 1]


def test_speed_step_splits_and_short_runs_are_dropped():
    t, angle, yaw = motion([(8, 0.3, 0), (8, 0.36, 0), (1.5, 0.1, 0)])
    windows = detect(WindowConfig(), t, angle, yaw)
    assert len(windows) == 2  # the 1.5 s run is shorter than min_duration_s after trimming


def test_arc_is_not_straight():
    t, angle, yaw = motion([(10, 0.3, 0.1)])
    assert detect(WindowConfig(), t, angle, yaw) == []


def test_max_duration_cuts_contiguous_windows():
    t, angle, yaw = motion([(23, 0.3, 0)])
    windows = detect(WindowConfig(max_duration_s=5.0), t, angle, yaw)
    assert len(windows) >= 4
    assert all(5.0 - revolution_s(0.3) <= (b - a) * TS <= 5.0 for a, b in windows[:3])
    assert all(windows[i][1] == windows[i + 1][0] for i in range(len(windows) - 1))


def test_whole_revolutions_end():
    angle = np.linspace(0, 5.5 * math.pi, 1000)  # 2.75 revolutions
    m = whole_revolutions_end(angle, angle, 0, 1000)
    assert angle[m] >= 4 * math.pi > angle[m - 1]
    assert whole_revolutions_end(angle, angle, 100, 1000) == int(np.argmax(angle - angle[100] >= 4 * math.pi))
    short = np.linspace(0, 3.0, 10)
    assert whole_revolutions_end(short, short, 0, 10) == 10


@pytest.mark.parametrize("period_s, block_n, baseline_blocks", [(0.0005, 100, 10), (0.03, 2, 8), (0.1, 1, 5)])
def test_the_baseline_spans_baseline_s_in_blocks_of_whole_samples(period_s, block_n, baseline_blocks):
    """A 0.05 s block is 100 samples at 2 kHz, but 2 samples (0.06 s) at 0.03 s and 1 (0.1 s) at
    0.1 s: the 0.5 s baseline is then 8 and 5 of those blocks, not 10 (0.6 s, 1.0 s)."""
    params = detector_params(WindowConfig(block_s=0.05, baseline_s=0.5), sample_period_s=period_s,
                             wheel_radius_m=RADIUS)
    assert params[DP_BLOCK_N] == block_n
    assert params[DP_RING_N] == 1 + baseline_blocks


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="max_duration_s"):
        WindowConfig(max_duration_s=1.0)
    with pytest.raises(ValueError, match="block_s"):
        WindowConfig(block_s=0)
    with pytest.raises(ValueError, match=r"min_duration_s \(0.001\) must be >= block_s"):
        WindowConfig(min_duration_s=0.001, max_duration_s=0.001)


def test_a_window_has_at_least_a_block_and_two_samples():
    """At 10 Hz a 0.05 s block is one sample: a 0.05 s window would be one sample, with no duration."""
    params = detector_params(WindowConfig(min_duration_s=0.05, max_duration_s=0.05), sample_period_s=0.1,
                             wheel_radius_m=RADIUS)
    assert params[DP_MIN_N] == 2
