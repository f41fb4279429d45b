"""The streaming estimator: current references and encoder counts in, torques, poses and steady
window features out (docs/physics.md, "Estimator").

``Estimator.feed`` takes chunks of any size. Everything per sample runs in one compiled kernel
call per chunk (validation, observers, inertial torque, dead reckoning, and the window detector at
each block boundary) over explicit packed state arrays, so a chunked run equals a run in one piece
exactly. The kernel writes each sample's outputs into one column of a history slab, which is both
the chunk's returned signals (a view) and the samples a still-open window will need; feature
extraction happens in Python only when a window closes. No I/O here: services and the CLI are
shells around this.

Why it is built so: at the robot's 2 kHz fed in 50 ms chunks there are 100 samples per call, and
the per-call cost of Python (argument checks, allocation, loops over blocks) would exceed the
arithmetic; one call with a few array arguments and no per-chunk allocation keeps the estimator
thousands of times faster than real time on one core. The slab holds one signal per row: a
window's features then read its two torque rows and two angle rows as contiguous memory, and a new
slab copies only the rows windows read (``O_WINDOW_FIRST`` on), instead of whole 17-value sample
rows, which cost a tenth of the run in memory traffic. The compiled steps use numba's
``error_model="numpy"`` (no zero check on every division): each divisor is a profile value
validated > 0 or a time step the kernel has validated first.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from services.estimator import observer as ob
from services.estimator import windows as wd
from services.estimator.features import SpectrumConfig, WindowFeatures, window_features
from services.estimator.odometry import N_POSE_STATE, P_DISTANCE, P_X, P_Y, P_YAW, Odometry, body_velocity, \
    dead_reckoning_step, increment_exceeds
from services.estimator.profile import WHEELS, RobotProfile
from services.estimator.windows import WindowConfig

# Highest wheel surface speed treated as physical when checking encoder increments (m/s).
DEFAULT_MAX_WHEEL_SPEED_MPS = 5.0
CURRENT_REF_LIMIT_FACTOR = 10.0
"""A current reference beyond this many times the motor's ``current_limit_a`` is a corrupt value,
not a command: the driver delivers at most its limit, and a controller asks for more only while it
saturates (an integrator winding up), by a small factor, not by ten. Generous on purpose, a real
log is never refused for that; what it keeps out are values that are finite but not physical,
such as 1e100 A, whose squares overflow the window features' fits after the state has moved on."""
# A time step further than this fraction from the profile's period breaks the filters' discretisation.
PERIOD_TOLERANCE_FRAC = 0.5
# Samples of history allocated at a time (16 s at 2 kHz); grows when an open window needs more.
SLAB_SAMPLES = 1 << 15

# Signals of the history (one row each, one column per sample): the kernel's per-sample output.
O_DOB = 0  # 0, 1: DOB output, wheel side, N m [left, right]
O_RTOB = 2  # 2, 3: friction-compensated RTOB output, wheel side, N m
O_WHEEL_SPEED = 4  # 4, 5: wheel speed, rad/s
O_SPEED, O_YAW_RATE = 6, 7  # m/s, rad/s
# From here on, the signals a window reads (``Estimator._windows`` and the detector): a new slab
# copies only these for the samples an open window still needs.
O_ROLL = 8  # 8, 9: rolling torque (inertial torque of eq. (19) removed), N m
O_X, O_Y, O_YAW = 10, 11, 12  # dead-reckoned pose, m, m, rad (continuous)
O_DISTANCE = 13  # m (path length)
O_TIME = 14  # s, the input time
O_ANGLE = 15  # 15, 16: wheel angle from the encoder counts, rad [left, right]
N_OUT = 17
O_WINDOW_FIRST = O_ROLL

# Layout of the packed constants vector.
K_OBS_LEFT = 0  # observer constants of each wheel (observer.observer_constants rows)
K_OBS_RIGHT = ob.N_CONSTANTS
K_INERTIA = 2 * ob.N_CONSTANTS  # M_theta R^2 of eq. (19)-(20), 2 x 2 row-major
K_RAD_PER_COUNT = K_INERTIA + 4  # wheel rad per encoder count [left, right]
K_RADIUS = K_RAD_PER_COUNT + 2  # m
K_TRACK = K_RADIUS + 1  # m
K_PERIOD = K_TRACK + 1  # s
K_MAX_COUNTS = K_PERIOD + 1  # largest plausible encoder increment per tick
K_MAX_CURRENT = K_MAX_COUNTS + 1  # largest plausible |current reference|, A
K_DETECTOR = K_MAX_CURRENT + 1  # windows.detector_params

# Layout of the packed float state vector.
F_OBS_LEFT = 0  # observer state of each wheel
F_OBS_RIGHT = ob.N_STATE
F_POSE = 2 * ob.N_STATE  # odometry state
F_LAST_TIME = F_POSE + N_POSE_STATE  # time of the last sample, s
F_START_INCREMENT = F_LAST_TIME + 1  # 2 slots: encoder counts per sample just before the first [left, right]
F_DETECTOR = F_START_INCREMENT + 2  # windows.detector_state

# Layout of the integer state vector.
I_PREV_LEFT, I_PREV_RIGHT = 0, 1  # encoder counts of the last sample
I_STARTED = 2  # 1 once the first sample has initialised the filters
I_INDEX = 3  # samples seen (absolute index of the next sample)
I_BASE = 4  # absolute sample index of history row 0
N_ISTATE = 5

# Kernel error codes (0 = fine).
_ERRORS = {
    1: ("time_s", "is not finite"),
    2: ("current_ref_a", "is not finite"),
    3: ("time_s", "does not increase"),
    4: ("time_s", "steps by {dt:.6g} s, not the profile's sample period {ts:.6g} s"),
    5: ("encoder_counts", "jumps by {jump} counts in one sample, more than the possible {limit}"),
    6: ("current_ref_a", "current reference {current!r} A is beyond the plausible magnitude of {max_current:g} A"),
}


def encoder_jump_limit(profile: RobotProfile, max_wheel_speed_mps: float = DEFAULT_MAX_WHEEL_SPEED_MPS) -> int:
    """Largest encoder increment per tick possible at a wheel surface speed of ``max_wheel_speed_mps``."""
    wheel_rad_per_tick = max_wheel_speed_mps / profile.body.wheel_radius_m * profile.timing.sample_period_s
    return math.ceil(wheel_rad_per_tick / min(profile.wheel_rad_per_count(w) for w in WHEELS))


def current_ref_limit_a(profile: RobotProfile) -> float:
    """Largest |current reference| taken as real: ``CURRENT_REF_LIMIT_FACTOR`` times the larger
    motor current limit of the profile."""
    return CURRENT_REF_LIMIT_FACTOR * max(getattr(profile.motor, w).current_limit_a for w in WHEELS)


def log_reader_limits(profile: RobotProfile) -> dict:
    """The keyword arguments that make a log reader (``logio.read_log``, ``logio.iter_log_chunks``)
    refuse what this profile's estimator would: another sample period, an encoder jump beyond
    `encoder_jump_limit`, a current beyond `current_ref_limit_a`. The reader's error names the file
    and line; the estimator's only the sample."""
    return {"sample_period_s": profile.timing.sample_period_s, "max_counts_per_sample": encoder_jump_limit(profile),
            "max_current_a": current_ref_limit_a(profile)}


class EstimatorInputError(ValueError):
    """A chunk the estimator cannot use; the message names the sample and the field."""


@njit(cache=True, error_model="numpy")
def _check_chunk(time_s, current_ref_a, counts, istate, last_time, period_s, max_counts, max_current):
    """Validate before touching any state. Returns (code, row, wheel)."""
    prev_t = last_time
    started = istate[I_STARTED] == 1
    prev_l = istate[I_PREV_LEFT]
    prev_r = istate[I_PREV_RIGHT]
    for i in range(time_s.shape[0]):
        t = time_s[i]
        if not math.isfinite(t):
            return 1, i, -1
        for w in range(2):
            if not math.isfinite(current_ref_a[i, w]):
                return 2, i, w
            if abs(current_ref_a[i, w]) > max_current:
                return 6, i, w
        if started:
            dt = t - prev_t
            if not dt > 0.0:
                return 3, i, -1
            if abs(dt - period_s) > PERIOD_TOLERANCE_FRAC * period_s:
                return 4, i, -1
            if increment_exceeds(counts[i, 0], prev_l, max_counts):
                return 5, i, 0
            if increment_exceeds(counts[i, 1], prev_r, max_counts):
                return 5, i, 1
        started = True
        prev_t = t
        prev_l = counts[i, 0]
        prev_r = counts[i, 1]
    return 0, -1, -1


@njit(cache=True, error_model="numpy")
def _run_chunk(time_s, current_ref_a, counts, history, const, fstate, istate, emitted):
    """Validate the chunk, then run the per-sample recursion over it, updating every state array
    in place and writing sample ``istate[I_INDEX] + i`` to ``history`` column ``index - base``.
    Windows that close are written to ``emitted`` (absolute ``[start, stop)`` sample indices).

    Returns ``(code, row, wheel, n_emitted)`` with ``_check_chunk``'s error triple; on an error
    no state has changed."""
    code, row, wheel = _check_chunk(time_s, current_ref_a, counts, istate, fstate[F_LAST_TIME],
                                    const[K_PERIOD], const[K_MAX_COUNTS], const[K_MAX_CURRENT])
    if code != 0:
        return code, row, wheel, 0
    n = time_s.shape[0]
    const_l = const[K_OBS_LEFT:K_OBS_LEFT + ob.N_CONSTANTS]
    const_r = const[K_OBS_RIGHT:K_OBS_RIGHT + ob.N_CONSTANTS]
    inertia = const[K_INERTIA:K_INERTIA + 4]
    params = const[K_DETECTOR:]
    state_l = fstate[F_OBS_LEFT:F_OBS_LEFT + ob.N_STATE]
    state_r = fstate[F_OBS_RIGHT:F_OBS_RIGHT + ob.N_STATE]
    pose = fstate[F_POSE:F_POSE + N_POSE_STATE]
    detector = fstate[F_DETECTOR:]
    angle_l = history[O_ANGLE]
    angle_r = history[O_ANGLE + 1]
    k_l = const[K_RAD_PER_COUNT]
    k_r = const[K_RAD_PER_COUNT + 1]
    radius = const[K_RADIUS]
    track = const[K_TRACK]
    gear_l = const_l[ob.C_GEAR]
    gear_r = const_r[ob.C_GEAR]
    block_n = int(params[wd.DP_BLOCK_N])
    index0 = istate[I_INDEX]
    base = istate[I_BASE]
    n_emitted = 0
    for i in range(n):
        if istate[I_STARTED] == 0:
            # steady at the start increment (0 from rest), which is also the first sample's
            increment_l = fstate[F_START_INCREMENT]
            increment_r = fstate[F_START_INCREMENT + 1]
            ob.init_wheel_state(state_l, const_l, current_ref_a[i, 0],
                                increment_l * const_l[ob.C_MOTOR_RAD_PER_COUNT] / const_l[ob.C_PERIOD])
            ob.init_wheel_state(state_r, const_r, current_ref_a[i, 1],
                                increment_r * const_r[ob.C_MOTOR_RAD_PER_COUNT] / const_r[ob.C_PERIOD])
            istate[I_PREV_LEFT] = counts[i, 0] - round(increment_l)
            istate[I_PREV_RIGHT] = counts[i, 1] - round(increment_r)
            istate[I_STARTED] = 1
        c_l = counts[i, 0]
        c_r = counts[i, 1]
        delta_l = c_l - istate[I_PREV_LEFT]
        delta_r = c_r - istate[I_PREV_RIGHT]
        istate[I_PREV_LEFT] = c_l
        istate[I_PREV_RIGHT] = c_r
        dob_l, rtob_l, acc_l = ob.wheel_observer_step(state_l, const_l, current_ref_a[i, 0], delta_l)
        dob_r, rtob_r, acc_r = ob.wheel_observer_step(state_r, const_r, current_ref_a[i, 1], delta_r)
        roll_l, roll_r = ob.rolling_torque_step(state_l, state_r, const_l, const_r, inertia, rtob_l, rtob_r,
                                                acc_l, acc_r)
        speed_l = state_l[ob.S_SPEED_MOTOR] / gear_l
        speed_r = state_r[ob.S_SPEED_MOTOR] / gear_r
        dead_reckoning_step(pose, radius * delta_l * k_l, radius * delta_r * k_r, track)
        speed, yaw_rate = body_velocity(speed_l, speed_r, radius, track)
        j = index0 + i - base
        history[O_DOB, j] = dob_l
        history[O_DOB + 1, j] = dob_r
        history[O_RTOB, j] = rtob_l
        history[O_RTOB + 1, j] = rtob_r
        history[O_ROLL, j] = roll_l
        history[O_ROLL + 1, j] = roll_r
        history[O_WHEEL_SPEED, j] = speed_l
        history[O_WHEEL_SPEED + 1, j] = speed_r
        history[O_X, j] = pose[P_X]
        history[O_Y, j] = pose[P_Y]
        history[O_YAW, j] = pose[P_YAW]
        history[O_SPEED, j] = speed
        history[O_YAW_RATE, j] = yaw_rate
        history[O_DISTANCE, j] = pose[P_DISTANCE]
        history[O_TIME, j] = time_s[i]
        a_l = c_l * k_l
        a_r = c_r * k_r
        history[O_ANGLE, j] = a_l
        history[O_ANGLE + 1, j] = a_r
        if (index0 + i) % block_n == 0:
            n_emitted = wd.detector_boundary(detector, params, index0 + i, time_s[i], 0.5 * (a_l + a_r),
                                             pose[P_YAW], angle_l, angle_r, base, emitted, n_emitted)
    istate[I_INDEX] = index0 + n
    if n > 0:
        fstate[F_LAST_TIME] = time_s[n - 1]
    return 0, -1, -1, n_emitted


@njit(cache=True, error_model="numpy")
def _finish(history, const, fstate, istate, emitted):
    """End of stream: close the detector's open run. Returns the number of windows emitted."""
    return wd.detector_close(fstate[F_DETECTOR:], const[K_DETECTOR:], history[O_ANGLE],
                             history[O_ANGLE + 1], istate[I_BASE], emitted, 0)


@njit(cache=True, error_model="numpy")
def _keep_from(const, fstate):
    return wd.detector_keep_from(fstate[F_DETECTOR:], const[K_DETECTOR:])


class EstimatorChunk:
    """Per-sample outputs of one fed chunk (views into one array) and the windows completed in it.

    Torques are wheel side, N m, columns [left, right]: ``dob_torque_nm`` (eq. (7)),
    ``rtob_torque_nm`` (Fig. 4, friction compensated), ``rolling_torque_nm`` (inertial torque of
    eq. (19)-(20) removed). ``wheel_speed_radps`` (n, 2); pose ``x_m``, ``y_m``, ``yaw_rad``
    (odom frame, yaw continuous), ``speed_mps``, ``yaw_rate_radps``, ``distance_m`` (cumulative
    path length). ``values`` holds them all, one row per signal (``O_*``), one column per sample,
    so the (n, 2) pairs are transposed views; the estimator never writes to samples it has
    returned.
    """

    __slots__ = ("time_s", "values", "windows")

    def __init__(self, time_s: np.ndarray, values: np.ndarray, windows: list[WindowFeatures]) -> None:
        self.time_s = time_s
        self.values = values
        self.windows = windows

    def __len__(self) -> int:
        return len(self.time_s)

    dob_torque_nm = property(lambda self: self.values[O_DOB : O_DOB + 2].T)
    rtob_torque_nm = property(lambda self: self.values[O_RTOB : O_RTOB + 2].T)
    rolling_torque_nm = property(lambda self: self.values[O_ROLL : O_ROLL + 2].T)
    wheel_speed_radps = property(lambda self: self.values[O_WHEEL_SPEED : O_WHEEL_SPEED + 2].T)
    x_m = property(lambda self: self.values[O_X])
    y_m = property(lambda self: self.values[O_Y])
    yaw_rad = property(lambda self: self.values[O_YAW])
    speed_mps = property(lambda self: self.values[O_SPEED])
    yaw_rate_radps = property(lambda self: self.values[O_YAW_RATE])
    distance_m = property(lambda self: self.values[O_DISTANCE])



class Estimator:
    """Streaming estimator for one robot; feed it chunks in time order, then ``finish()``.

    ``on_window(features)`` is called for every completed window, also returned in the chunk.
    ``max_counts_per_sample`` bounds the encoder increment per tick (default: a wheel surface
    speed of ``DEFAULT_MAX_WHEEL_SPEED_MPS``), ``max_current_a`` the magnitude of a current reference
    (default: ``current_ref_limit_a``). ``start_pose`` (x_m, y_m, yaw_rad, odom frame) and
    ``start_distance_m`` let a new estimator continue the path of an earlier one (a live stream
    that lost samples restarts the observers but not the pose); ``start_increment_counts`` is the
    encoder increment per sample (left, right; may be fractional, a mean) just before the first
    sample: the observers start in steady state at that speed instead of at rest, and the first
    sample counts the rounded increment as its own (in the pose too).
    """

    def __init__(
        self,
        profile: RobotProfile,
        *,
        on_window: Callable[[WindowFeatures], None] | None = None,
        window_config: WindowConfig = WindowConfig(),
        spectrum_config: SpectrumConfig = SpectrumConfig(),
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        start_distance_m: float = 0.0,
        start_increment_counts: tuple[float, float] = (0.0, 0.0),
        max_counts_per_sample: int | None = None,
        max_current_a: float | None = None,
    ) -> None:
        self.profile = profile
        self.on_window = on_window
        self.spectrum_config = spectrum_config
        body = profile.body
        self._period = profile.timing.sample_period_s
        self._radius = body.wheel_radius_m
        self._normal_load = tuple(profile.normal_load_n(w) for w in WHEELS)
        obs = profile.observer
        self._torque_bandwidths = (obs.rtob_bandwidth_radps, obs.acceleration_bandwidth_radps)
        if max_counts_per_sample is None:
            max_counts_per_sample = encoder_jump_limit(profile)
        self.max_counts_per_sample = int(max_counts_per_sample)
        self.max_current_a = current_ref_limit_a(profile) if max_current_a is None else float(max_current_a)
        params = wd.detector_params(window_config, sample_period_s=self._period, wheel_radius_m=self._radius)
        self._min_window_n = int(params[wd.DP_MIN_N])
        self._const = np.concatenate([
            ob.observer_constants(profile).ravel(),
            ob.inertia_matrix_kgm2(profile).ravel(),
            [profile.wheel_rad_per_count(w) for w in WHEELS],
            [self._radius, body.track_width_m, self._period, self.max_counts_per_sample, self.max_current_a],
            params,
        ])
        self._fstate = np.concatenate([np.zeros(F_DETECTOR), wd.detector_state(params)])
        self._fstate[F_START_INCREMENT:F_START_INCREMENT + 2] = start_increment_counts
        self._istate = np.zeros(N_ISTATE, dtype=np.int64)
        self.odometry = Odometry(start_pose, state=self._fstate[F_POSE:F_POSE + N_POSE_STATE],
                                 start_distance_m=start_distance_m)
        self._index = 0  # mirrors istate[I_INDEX]
        self._base = 0  # mirrors istate[I_BASE]
        self._history = np.empty((N_OUT, 0))
        self._spare: np.ndarray | None = None  # the previous history slab
        self._emitted = np.empty((0, 2), dtype=np.int64)

    @property
    def samples_seen(self) -> int:
        return self._index

    def feed(self, time_s, current_ref_a, encoder_counts) -> EstimatorChunk:
        """Run one chunk: ``time_s`` (n,), ``current_ref_a`` (n, 2) A, ``encoder_counts`` (n, 2) int.

        Raises ``EstimatorInputError`` (the state is then unchanged) for non-finite values, a
        current reference beyond ``max_current_a``, time that does not advance by the sample
        period, or an impossible encoder jump.
        """
        time_s = np.ascontiguousarray(time_s, dtype=np.float64)
        current_ref_a = np.ascontiguousarray(current_ref_a, dtype=np.float64)
        encoder_counts = np.ascontiguousarray(encoder_counts, dtype=np.int64)
        n = time_s.shape[0]
        if time_s.ndim != 1 or current_ref_a.shape != (n, 2) or encoder_counts.shape != (n, 2):
            raise EstimatorInputError(
                f"chunk shapes: time_s {time_s.shape}, current_ref_a {current_ref_a.shape}, "
                f"encoder_counts {encoder_counts.shape}; expected (n,), (n, 2), (n, 2)"
            )
        row = self._index - self._base
        if row + n > self._history.shape[1]:
            self._make_room(n)
            row = self._index - self._base
        code, bad_row, wheel, n_windows = _run_chunk(time_s, current_ref_a, encoder_counts, self._history,
                                                     self._const, self._fstate, self._istate, self._emitted)
        if code:
            self._raise(code, bad_row, wheel, time_s, current_ref_a, encoder_counts)
        self._index += n
        windows = self._windows(n_windows) if n_windows else []
        return EstimatorChunk(time_s, self._history[:, row:row + n], windows)

    def finish(self) -> list[WindowFeatures]:
        """End of stream: close the open window, if long enough, and return it."""
        if not self._history.shape[1]:
            return []
        return self._windows(_finish(self._history, self._const, self._fstate, self._istate, self._emitted))

    def _make_room(self, n: int) -> None:
        """A fresh history slab for the next ``n`` samples holding the samples a future window
        may still need, of the signals windows read. Samples already returned in chunks stay in
        the old slab, untouched."""
        keep = min(max(_keep_from(self._const, self._fstate), self._base), self._index) - self._base
        kept = self._index - self._base - keep
        samples = max(SLAB_SAMPLES, 2 * kept + n)
        spare = self._spare
        # the previous slab is free again once no returned chunk (a view of it) is alive: then its
        # memory is reused instead of faulting in fresh pages (3: the attribute, ``spare``, the argument)
        if spare is not None and spare.shape[1] >= samples and sys.getrefcount(spare) <= 3:
            history = spare
        else:
            history = np.empty((N_OUT, samples))
        history[O_WINDOW_FIRST:, :kept] = self._history[O_WINDOW_FIRST:, keep:keep + kept]
        self._spare = self._history
        self._history = history
        self._base += keep
        self._istate[I_BASE] = self._base
        # every window lies in the slab, is disjoint from the others and has >= min_window_n samples
        self._emitted = np.empty((samples // self._min_window_n + 2, 2), dtype=np.int64)

    def _raise(self, code, row, wheel, time_s, current_ref_a, counts) -> None:
        column, what = _ERRORS[code]
        if wheel >= 0:
            column = f"{column}[{WHEELS[wheel]}]"
        prev_counts = self._istate[wheel] if row == 0 else counts[row - 1, wheel]
        prev_time = self._fstate[F_LAST_TIME] if row == 0 else time_s[row - 1]
        detail = what.format(dt=time_s[row] - prev_time, ts=self._period,
                             jump=int(counts[row, wheel]) - int(prev_counts), limit=self.max_counts_per_sample,
                             current=float(current_ref_a[row, wheel]), max_current=self.max_current_a)
        raise EstimatorInputError(f"sample {self._index + row} (row {row} of this chunk), {column}: {detail}")

    def _windows(self, n_windows: int) -> list[WindowFeatures]:
        out = []
        for start, stop in self._emitted[:n_windows].tolist():
            span = self._history[:, start - self._base:stop - self._base]
            first, last = span[:, 0], span[:, -1]
            features = window_features(
                time_s=span[O_TIME],
                rolling_torque_nm=span[O_ROLL:O_ROLL + 2].T,
                wheel_angle_rad=span[O_ANGLE:O_ANGLE + 2].T,
                start_pose=tuple(first[O_X:O_YAW + 1]),
                end_pose=tuple(last[O_X:O_YAW + 1]),
                distance_m=last[O_DISTANCE] - first[O_DISTANCE],
                sample_period_s=self._period,
                wheel_radius_m=self._radius,
                normal_load_n=self._normal_load,
                observer_bandwidths_radps=self._torque_bandwidths,
                config=self.spectrum_config,
            )
            if self.on_window is not None:
                self.on_window(features)
            out.append(features)
        return out


@dataclass(frozen=True)
class DeadReckonedPath:
    """The odom-frame path per sample: time (s), x, y (m), yaw (rad, continuous), speed (m/s),
    yaw rate (rad/s), cumulative path length (m)."""

    time_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    yaw_rad: np.ndarray
    speed_mps: np.ndarray
    yaw_rate_radps: np.ndarray
    distance_m: np.ndarray

    def decimated(self, rate_hz: float) -> DeadReckonedPath:
        """Every k-th sample so that the rate is at most ``rate_hz``, keeping the last sample."""
        if len(self.time_s) < 2:
            return self
        period = float(np.median(np.diff(self.time_s[:1000])))
        # the smallest step whose rate is at most ``rate_hz``; the median of float time steps is a
        # hair off the period (0.05 s / 0.0005000000001 s floors to 99, a rate of 20.2 Hz for 20)
        step = max(1, math.ceil(1.0 / (rate_hz * period) * (1.0 - 1e-9)))
        idx = np.arange(0, len(self.time_s), step)
        if idx[-1] != len(self.time_s) - 1:
            idx = np.append(idx, len(self.time_s) - 1)
        return DeadReckonedPath(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


@dataclass(frozen=True)
class EstimateResult:
    """A whole log's estimate: its steady windows, its path, and every per-sample signal."""

    profile_name: str
    windows: list[WindowFeatures]
    path: DeadReckonedPath
    signals: EstimatorChunk = field(repr=False)


def estimate_log(
    profile: RobotProfile,
    log,
    *,
    window_config: WindowConfig = WindowConfig(),
    spectrum_config: SpectrumConfig = SpectrumConfig(),
) -> EstimateResult:
    """Run the estimator over a whole ``RobotLog`` in one piece."""
    est = Estimator(profile, window_config=window_config, spectrum_config=spectrum_config)
    chunk = est.feed(log.time_s, log.current_ref_a, log.encoder_counts)
    windows = chunk.windows + est.finish()
    path = DeadReckonedPath(chunk.time_s, chunk.x_m, chunk.y_m, chunk.yaw_rad, chunk.speed_mps,
                            chunk.yaw_rate_radps, chunk.distance_m)
    return EstimateResult(profile.name, windows, path, chunk)
