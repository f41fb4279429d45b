"""Detection of steady straight windows (Section IV: the terrain is read only on straights at
constant speed), streaming, on the estimator's own signals.

Why blocks: per-sample encoder speed is quantised (about one count per tick at low speed), but the
wheel travel over a block of ``block_s`` is exact to one count, so speeds and yaw rates from
encoder angles and the dead-reckoned yaw are clean enough to threshold. Each block is judged by
the speed and yaw rate over the trailing ``baseline_s`` (rough ground makes the wheels wobble in
speed and the body in yaw at the texture's frequencies; a turn or a speed change persists).
Blocks are aligned to the absolute sample index, so the result does not depend on how the stream
is chunked.

A *run* is a maximal sequence of blocks that each move straight (``|yaw rate| <= max_yaw_rate``,
``|speed| >= min_speed``) at a speed within tolerance of the run's mean block speed. A run is
trimmed by ``trim_s`` at both ends (controller settling after a speed change, the start of the next
one) and becomes one window, or consecutive windows of at most ``max_duration_s``. Each window's
end is pulled back so it spans a whole number of wheel revolutions, which averages the
eccentricity sinusoid out of the mean torque.

Why compiled steps over packed arrays: the estimator's per-sample kernel meets a block boundary
every ``block_s`` and calls ``detector_boundary`` there, so detection costs no Python per chunk.
The detector's state is one float64 vector (``detector_state``; sample indices are exact in
float64 up to 2^53) and its thresholds another (``detector_params``), both owned by the caller
like ``scipy.signal.lfilter``'s ``zi``. Windows found are written as absolute sample ranges
``[start, stop)`` into the caller's ``emitted`` array.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class WindowConfig:
    """Thresholds of steady straight motion. ``max_duration_s=None`` keeps a whole straight as
    one window (the paper's analysis); the classifier uses 5 s windows."""

    block_s: float = 0.05
    baseline_s: float = 0.5
    min_speed_mps: float = 0.02
    speed_tolerance_frac: float = 0.05
    speed_tolerance_mps: float = 0.01
    max_yaw_rate_radps: float = 0.05
    trim_s: float = 0.5
    min_duration_s: float = 2.0
    max_duration_s: float | None = None

    def __post_init__(self) -> None:
        positive = ("block_s", "baseline_s", "min_speed_mps", "min_duration_s", "max_yaw_rate_radps")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"WindowConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("speed_tolerance_frac", "speed_tolerance_mps", "trim_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"WindowConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.min_duration_s >= self.block_s:
            raise ValueError(f"WindowConfig.min_duration_s ({self.min_duration_s}) must be >= block_s "
                             f"({self.block_s}): a window is cut from whole blocks")
        if self.max_duration_s is not None and not self.max_duration_s >= self.min_duration_s:
            raise ValueError(
                f"WindowConfig.max_duration_s ({self.max_duration_s}) must be >= min_duration_s "
                f"({self.min_duration_s})"
            )


# Layout of the detector's parameter vector (``detector_params``).
DP_BLOCK_N = 0  # samples per block
DP_TRIM_N = 1  # samples trimmed at both ends of a run
DP_MIN_N = 2  # shortest window, samples
DP_MAX_N = 3  # longest window, samples (-1: a whole run)
DP_RING_N = 4  # block boundaries kept: the baseline plus one
DP_RADIUS = 5  # wheel radius, m
DP_MIN_SPEED = 6  # m/s
DP_TOL_FRAC = 7
DP_TOL_MPS = 8  # m/s
DP_MAX_YAW_RATE = 9  # rad/s
N_DETECTOR_PARAMS = 10

# Layout of the detector's state vector (``detector_state``).
DS_RING_HEAD = 0  # ring slot of the oldest boundary
DS_RING_COUNT = 1  # boundaries in the ring
DS_RUN_OPEN = 2  # 1 while a run is open
DS_RUN_END = 3  # sample index where the open run ends (exclusive)
DS_SPEED_SUM = 4  # sum of the run's block speeds, m/s
DS_BLOCKS = 5  # blocks in the run
DS_WINDOW_START = 6  # first sample of the next window of the open run
DS_RING = 7  # ring of boundaries: (index, time_s, mean wheel angle rad, yaw rad) each
BOUNDARY_FIELDS = 4


def detector_params(config: WindowConfig, *, sample_period_s: float, wheel_radius_m: float) -> np.ndarray:
    """The thresholds of ``config`` in samples and SI units, as the compiled steps read them."""
    out = np.empty(N_DETECTOR_PARAMS)
    out[DP_BLOCK_N] = block_n = max(1, round(config.block_s / sample_period_s))
    out[DP_TRIM_N] = round(config.trim_s / sample_period_s)
    out[DP_MIN_N] = max(2, block_n, round(config.min_duration_s / sample_period_s))  # a duration, a block
    out[DP_MAX_N] = -1 if config.max_duration_s is None else round(config.max_duration_s / sample_period_s)
    # the baseline in blocks of the length they really have (whole samples, at least one), so that
    # it spans ``baseline_s`` also when ``block_s`` is not a whole number of sample periods
    out[DP_RING_N] = 1 + max(1, round(config.baseline_s / (block_n * sample_period_s)))
    out[DP_RADIUS] = wheel_radius_m
    out[DP_MIN_SPEED] = config.min_speed_mps
    out[DP_TOL_FRAC] = config.speed_tolerance_frac
    out[DP_TOL_MPS] = config.speed_tolerance_mps
    out[DP_MAX_YAW_RATE] = config.max_yaw_rate_radps
    return out


def detector_state(params: np.ndarray) -> np.ndarray:
    """A fresh state vector (no boundary seen, no run open) for ``params``."""
    return np.zeros(DS_RING + BOUNDARY_FIELDS * int(params[DP_RING_N]))


@njit(cache=True, error_model="numpy")
def whole_revolutions_end(angle_left_rad, angle_right_rad, start, stop):
    """End ``m`` (at most ``stop``) such that the mean wheel angle over samples ``[start, m)``
    covers exactly ``k = floor(|travel| / 2 pi)`` revolutions from sample ``start`` (``stop``
    when ``k == 0``). The angle arrays are per sample, indexed like ``start``/``stop``."""
    angle0 = 0.5 * (angle_left_rad[start] + angle_right_rad[start])
    last = abs(0.5 * (angle_left_rad[stop - 1] + angle_right_rad[stop - 1]) - angle0)
    k = math.floor(last / (2.0 * math.pi))
    if k == 0:
        return stop
    whole = k * 2.0 * math.pi
    for i in range(start, stop):
        if abs(0.5 * (angle_left_rad[i] + angle_right_rad[i]) - angle0) >= whole:
            return i
    return stop


@njit(cache=True, error_model="numpy")
def _emit(params, start, stop, angle_left_rad, angle_right_rad, base, emitted, n_emitted):
    """Record ``[start, stop')`` with ``stop'`` at whole revolutions if that keeps it long enough.
    Returns ``(n_emitted, stop')``; ``stop' = -1`` if the range is too short to be a window."""
    min_n = params[DP_MIN_N]
    if stop - start < min_n:
        return n_emitted, -1
    trimmed = base + whole_revolutions_end(angle_left_rad, angle_right_rad, start - base, stop - base)
    if trimmed - start >= min_n:
        stop = trimmed
    emitted[n_emitted, 0] = start
    emitted[n_emitted, 1] = stop
    return n_emitted + 1, stop


@njit(cache=True, error_model="numpy")
def detector_close(state, params, angle_left_rad, angle_right_rad, base, emitted, n_emitted):
    """Close the open run (at a speed change, a turn or the end of the stream); returns the new
    ``n_emitted``. ``angle_*_rad[i]`` is the wheel angle of sample ``base + i``."""
    if state[DS_RUN_OPEN] == 0.0:
        return n_emitted
    n_emitted, _ = _emit(params, int(state[DS_WINDOW_START]), int(state[DS_RUN_END] - params[DP_TRIM_N]),
                         angle_left_rad, angle_right_rad, base, emitted, n_emitted)
    state[DS_RUN_OPEN] = 0.0
    return n_emitted


@njit(cache=True, error_model="numpy")
def _cut_full_windows(state, params, angle_left_rad, angle_right_rad, base, emitted, n_emitted):
    max_n = params[DP_MAX_N]
    if max_n < 0:
        return n_emitted
    safe_end = state[DS_RUN_END] - params[DP_TRIM_N]
    while safe_end - state[DS_WINDOW_START] >= max_n:
        start = int(state[DS_WINDOW_START])
        n_emitted, stop = _emit(params, start, start + int(max_n), angle_left_rad, angle_right_rad, base,
                                emitted, n_emitted)
        state[DS_WINDOW_START] = stop
    return n_emitted


@njit(cache=True, error_model="numpy")
def detector_boundary(state, params, index, time_s, mean_angle_rad, yaw_rad,
                      angle_left_rad, angle_right_rad, base, emitted, n_emitted):
    """Sample ``index`` is a block boundary (``index % block_n == 0``) with these time, mean
    wheel angle and dead-reckoned yaw: judge the block that ends here by the motion since the
    oldest kept boundary (the baseline), extend, cut or close the run, and keep the boundary.
    Returns the new ``n_emitted``."""
    ring_n = int(params[DP_RING_N])
    count = int(state[DS_RING_COUNT])
    head = int(state[DS_RING_HEAD])
    if count > 0:
        base_slot = DS_RING + BOUNDARY_FIELDS * head
        last_slot = DS_RING + BOUNDARY_FIELDS * ((head + count - 1) % ring_n)
        block_start = int(state[last_slot])
        dt = time_s - state[base_slot + 1]
        speed = params[DP_RADIUS] * (mean_angle_rad - state[base_slot + 2]) / dt
        yaw_rate = (yaw_rad - state[base_slot + 3]) / dt
        straight = abs(speed) >= params[DP_MIN_SPEED] and abs(yaw_rate) <= params[DP_MAX_YAW_RATE]
        extended = False
        if state[DS_RUN_OPEN] != 0.0 and straight:
            ref = state[DS_SPEED_SUM] / state[DS_BLOCKS]
            tolerance = max(params[DP_TOL_MPS], params[DP_TOL_FRAC] * abs(ref))
            if abs(speed - ref) <= tolerance:
                state[DS_RUN_END] = index
                state[DS_SPEED_SUM] += speed
                state[DS_BLOCKS] += 1.0
                n_emitted = _cut_full_windows(state, params, angle_left_rad, angle_right_rad, base, emitted,
                                              n_emitted)
                extended = True
        if not extended:
            n_emitted = detector_close(state, params, angle_left_rad, angle_right_rad, base, emitted, n_emitted)
            if straight:
                state[DS_RUN_OPEN] = 1.0
                state[DS_RUN_END] = index
                state[DS_SPEED_SUM] = speed
                state[DS_BLOCKS] = 1.0
                state[DS_WINDOW_START] = block_start + params[DP_TRIM_N]
    if count < ring_n:
        slot = DS_RING + BOUNDARY_FIELDS * ((head + count) % ring_n)
        state[DS_RING_COUNT] = count + 1
    else:
        slot = DS_RING + BOUNDARY_FIELDS * head
        state[DS_RING_HEAD] = (head + 1) % ring_n
    state[slot] = index
    state[slot + 1] = time_s
    state[slot + 2] = mean_angle_rad
    state[slot + 3] = yaw_rad
    return n_emitted


@njit(cache=True, error_model="numpy")
def detector_keep_from(state, params):
    """First sample index a future window can still contain (older samples may be dropped)."""
    if state[DS_RUN_OPEN] != 0.0:
        return int(state[DS_WINDOW_START])
    count = int(state[DS_RING_COUNT])
    if count == 0:
        return 0
    ring_n = int(params[DP_RING_N])
    return int(state[DS_RING + BOUNDARY_FIELDS * ((int(state[DS_RING_HEAD]) + count - 1) % ring_n)])
