"""Physical plausibility of a terrain observation, beyond what its schema can say.

The schema refuses malformed numbers (NaN, a C_r outside [-1, 2], oversized arrays); this refuses
observations that are well-formed but cannot come from a wheeled robot: a window whose path is
longer than the robot could drive in its duration (a 1 km jump in 50 ms), a speed no ground robot
of the fleet reaches, a C_r no terrain has. Such a window would smear a wrong C_r over cells far
from where the robot was, so the mapper counts it (reason ``implausible``) and applies nothing.
Pure: no disk or network.
"""

from __future__ import annotations

import math

from schemas.base import WireError
from schemas.robot import TerrainObservation

MAX_SPEED_MPS = 5.0
"""Faster than any robot of the fleet drives (the paper's DDR runs at 0.05-0.4 m/s)."""
PATH_SLACK_M = 0.5
"""Allowed on top of ``MAX_SPEED_MPS * duration``: odometry noise and the window's end points."""
MAX_CR = 1.0
"""Rolling resistance coefficients of real terrains stay well below this (soft sand is ~0.3)."""
MIN_CR = -0.2
"""A small negative C_r is estimation noise on hard floor; below this it is a fault."""
MAX_WINDOW_S = 600.0
"""One steady window is seconds long; ten minutes is already a stuck estimator."""


def path_length_m(points: tuple[tuple[float, float], ...]) -> float:
    """Length of the polyline (m). A plain loop: paths are a few points, checked per observation."""
    total = 0.0
    x0, y0 = points[0]
    for x1, y1 in points:
        total += math.hypot(x1 - x0, y1 - y0)
        x0, y0 = x1, y1
    return total


def check_plausible(obs: TerrainObservation) -> None:
    """Raise `WireError` (reason ``implausible``, naming the field) if ``obs`` is not physical."""
    duration_s = obs.t_end_s - obs.t_start_s
    if duration_s > MAX_WINDOW_S:
        raise WireError("implausible", f"window of {duration_s:.1f} s is longer than {MAX_WINDOW_S:g} s", "t_end_s")
    if abs(obs.speed_mps) > MAX_SPEED_MPS:
        raise WireError("implausible", f"speed {obs.speed_mps:g} m/s exceeds {MAX_SPEED_MPS:g} m/s", "speed_mps")
    reach_m = MAX_SPEED_MPS * duration_s + PATH_SLACK_M
    travelled_m = path_length_m(obs.path_odom_m)
    if travelled_m > reach_m:
        raise WireError("implausible", f"path of {travelled_m:.3g} m in {duration_s:.3g} s: more than "
                        f"{reach_m:.3g} m at {MAX_SPEED_MPS:g} m/s", "path_odom_m")
    if obs.distance_m > reach_m:
        raise WireError("implausible", f"distance {obs.distance_m:.3g} m in {duration_s:.3g} s: more than "
                        f"{reach_m:.3g} m at {MAX_SPEED_MPS:g} m/s", "distance_m")
    for name, cr in (("cr", obs.cr), ("left.cr", obs.left.cr), ("right.cr", obs.right.cr)):
        if not MIN_CR <= cr <= MAX_CR:
            raise WireError("implausible", f"{name} {cr:g} is outside [{MIN_CR:g}, {MAX_CR:g}]", name)
