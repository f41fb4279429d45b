"""Differential-drive kinematics (eq. (10)-(15)) and dead reckoning (eq. (16)-(18)).

The pose is integrated from encoder increments, not from filtered speeds, so it carries no filter
lag: per tick ``ds = (dl + dr)/2`` and ``dphi = (dr - dl)/W`` (eq. (18) in differential form),
then the exact arc when ``|dphi| > EXACT_ARC_MIN_DYAW_RAD`` and the paper's midpoint form
(16)-(17) otherwise, as ros2_controllers' diff_drive odometry does. Yaw is kept continuous
(not wrapped) so that differences of it are yaw changes.

``Odometry`` holds the explicit state; the fused per-sample kernel in ``pipeline.py`` advances it
with ``dead_reckoning_step``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Below this heading change per tick the arc radius is ill-conditioned: use the midpoint form.
EXACT_ARC_MIN_DYAW_RAD = 1e-6
# Below this heading change per tick, cos and sin of it are their Taylor polynomials to degree
# 4 and 5 within rounding (the next terms are below 1e-20), so the yaw after the tick is rotated
# from the one before instead of calling libm; after TRIG_RESYNC_TICKS such rotations (rounding
# then adds up to about 1e-14 at most) sin/cos come from libm again.
SMALL_ROTATION_RAD = 1e-3
TRIG_RESYNC_TICKS = 256

# Layout of the odometry state vector.
P_X = 0  # m, odom frame
P_Y = 1  # m
P_YAW = 2  # rad, continuous
P_DISTANCE = 3  # m, path length travelled (sum of |ds|)
P_SIN_YAW = 4  # sin(yaw) of the current P_YAW, valid when P_TRIG_VALID is 1
P_COS_YAW = 5  # cos(yaw) likewise
P_TRIG_VALID = 6
P_TRIG_AGE = 7  # rotations applied to the trig cache since libm computed it
N_POSE_STATE = 8


@njit(cache=True, error_model="numpy")
def increment_exceeds(later_counts, earlier_counts, limit_counts):
    """Whether the encoder increment ``later - earlier`` is larger in magnitude than
    ``limit_counts``, exact for any two int64 counts (scalars in the kernel, arrays elementwise in
    the log readers, which share this check).

    Why not ``abs(later - earlier) > limit``: int64 differences wrap around, so a count going from
    0 to -2**63 gives a difference of -2**63, whose abs() wraps to -2**63 as well, and an impossible
    jump would pass every limit. A difference has wrapped exactly when the operands' signs differ
    and the result's sign differs from ``later``'s; that, or an in-range difference beyond the
    limit on either side (no abs()), is an excess.
    """
    step = later_counts - earlier_counts
    wrapped = ((later_counts ^ earlier_counts) & (later_counts ^ step)) < 0
    return wrapped | (step > limit_counts) | (step < -limit_counts)


@njit(cache=True, error_model="numpy")
def body_velocity(wheel_speed_left_radps, wheel_speed_right_radps, wheel_radius_m, track_width_m):
    """Direct kinematics, eq. (10)-(11): wheel speeds -> (speed_mps, yaw_rate_radps)."""
    speed = 0.5 * wheel_radius_m * (wheel_speed_right_radps + wheel_speed_left_radps)
    yaw_rate = wheel_radius_m * (wheel_speed_right_radps - wheel_speed_left_radps) / track_width_m
    return speed, yaw_rate


@njit(cache=True, error_model="numpy")
def _yaw_trig(pose):
    """(sin, cos) of the current yaw, computed once per yaw value (the same libm values)."""
    if pose[P_TRIG_VALID] == 0.0:
        pose[P_SIN_YAW] = math.sin(pose[P_YAW])
        pose[P_COS_YAW] = math.cos(pose[P_YAW])
        pose[P_TRIG_VALID] = 1.0
        pose[P_TRIG_AGE] = 0.0
    return pose[P_SIN_YAW], pose[P_COS_YAW]


@njit(cache=True, error_model="numpy")
def dead_reckoning_step(pose, delta_left_m, delta_right_m, track_width_m):
    """Advance ``pose`` (x, y, yaw, distance, yaw trig cache) in place by one tick of wheel
    travel, eq. (16)-(18).

    The exact arc needs sin/cos of the yaw before and after the tick; the one before is the one
    after of the previous tick, so it is kept. The one after is the one before rotated by the
    tick's heading change (``SMALL_ROTATION_RAD``, ``TRIG_RESYNC_TICKS``): encoder quantisation
    makes the two wheels' increments differ on about half the ticks of a straight, and two libm
    calls there were a third of the estimator's per-sample cost. With no heading change the
    midpoint form reuses the cache too.
    """
    ds = 0.5 * (delta_left_m + delta_right_m)
    dyaw = (delta_right_m - delta_left_m) / track_width_m
    yaw0 = pose[P_YAW]
    if abs(dyaw) > EXACT_ARC_MIN_DYAW_RAD:
        radius = ds / dyaw
        yaw1 = yaw0 + dyaw
        sin0, cos0 = _yaw_trig(pose)
        if abs(dyaw) < SMALL_ROTATION_RAD and pose[P_TRIG_AGE] < TRIG_RESYNC_TICKS:
            d2 = dyaw * dyaw
            cos_d = 1.0 - d2 * (0.5 - d2 / 24.0)
            sin_d = dyaw * (1.0 - d2 * (1.0 / 6.0 - d2 / 120.0))
            sin1 = sin0 * cos_d + cos0 * sin_d
            cos1 = cos0 * cos_d - sin0 * sin_d
            pose[P_TRIG_AGE] += 1.0
        else:
            sin1 = math.sin(yaw1)
            cos1 = math.cos(yaw1)
            pose[P_TRIG_AGE] = 0.0
        pose[P_X] += radius * (sin1 - sin0)
        pose[P_Y] -= radius * (cos1 - cos0)
        pose[P_YAW] = yaw1
        pose[P_SIN_YAW] = sin1
        pose[P_COS_YAW] = cos1
    elif dyaw == 0.0:
        sin0, cos0 = _yaw_trig(pose)
        pose[P_X] += ds * cos0
        pose[P_Y] += ds * sin0
        pose[P_YAW] = yaw0 + dyaw
    else:
        mid = yaw0 + 0.5 * dyaw
        pose[P_X] += ds * math.cos(mid)
        pose[P_Y] += ds * math.sin(mid)
        pose[P_YAW] = yaw0 + dyaw
        pose[P_TRIG_VALID] = 0.0
    pose[P_DISTANCE] += abs(ds)


class Odometry:
    """Dead-reckoned pose in the odom frame; ``state`` is shared with the compiled kernel (pass a
    view of a packed state array to have it live there)."""

    def __init__(self, start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 state: np.ndarray | None = None, start_distance_m: float = 0.0) -> None:
        self.state = np.zeros(N_POSE_STATE) if state is None else state
        self.state[:] = 0.0
        self.state[[P_X, P_Y, P_YAW]] = start_pose
        self.state[P_DISTANCE] = start_distance_m

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x_m, y_m, yaw_rad) after the last sample."""
        return float(self.state[P_X]), float(self.state[P_Y]), float(self.state[P_YAW])
