"""Missions generated over a world's bounds for simulated fleet robots.

Both kinds are straights joined by turns in place, so nearly all driving time is steady straight
motion, where the terrain can be read (Section IV of the paper), and the turns leave no partial
arcs in the windows.

- ``lawnmower_mission``: back-and-forth lanes across a strip of the world, stepping
  ``lane_spacing_m`` between lanes, sweeping the strip up and down until ``duration_s`` is filled.
- ``random_mission``: random headings and straight lengths, each straight clipped to stay inside
  the bounds (seeded, so a run can be repeated).

The robot's start pose (its map->odom) is returned with the mission: missions are relative motion.
"""

from __future__ import annotations

import math

import numpy as np

from services.estimator.twin.mission import Mission, Segment

Bounds = tuple[float, float, float, float]
"""x0_m, y0_m, x1_m, y1_m in the map frame."""


def _turn(angle_deg: float, yaw_rate_radps: float) -> Segment:
    return Segment(kind="turn", angle_deg=angle_deg, yaw_rate_radps=yaw_rate_radps)


def _straight(distance_m: float, speed_mps: float, accel_mps2: float) -> Segment:
    return Segment(kind="straight", distance_m=distance_m, speed_mps=speed_mps, accel_mps2=accel_mps2)


def _straight_time_s(distance_m: float, speed_mps: float, accel_mps2: float) -> float:
    return distance_m / speed_mps + speed_mps / accel_mps2


def _require_positive(**values: float) -> None:
    """Missions are filled straight by straight until ``duration_s``: a speed, rate or spacing that
    is not a finite positive number would give no time per straight (or negative time), so the
    mission would grow without end; refuse it here, naming the parameter."""
    for name, value in values.items():
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value}")


def lawnmower_mission(
    strip: Bounds,
    *,
    speed_mps: float = 0.5,
    lane_spacing_m: float = 4.0,
    margin_m: float = 1.5,
    duration_s: float = 600.0,
    accel_mps2: float = 0.5,
    yaw_rate_radps: float = 1.0,
) -> tuple[Mission, tuple[float, float, float]]:
    """Lanes along x across ``strip``, starting at its south-west corner heading east."""
    _require_positive(speed_mps=speed_mps, lane_spacing_m=lane_spacing_m, duration_s=duration_s,
                      accel_mps2=accel_mps2, yaw_rate_radps=yaw_rate_radps)
    x0, y0, x1, y1 = strip
    lane_m = (x1 - x0) - 2 * margin_m
    height_m = (y1 - y0) - 2 * margin_m
    if lane_m <= 0 or height_m < 0:
        raise ValueError(f"strip {strip} is too small for a {margin_m} m margin")
    n_steps = max(0, int(math.floor(height_m / lane_spacing_m + 1e-9)))
    step_m = height_m / n_steps if n_steps else 0.0
    turn_s = 2 * (math.pi / 2) / yaw_rate_radps
    segments: list[Segment] = [_straight(lane_m, speed_mps, accel_mps2)]
    elapsed = _straight_time_s(lane_m, speed_mps, accel_mps2)
    heading_east, going_north, lane = True, True, 0
    while elapsed < duration_s:
        if n_steps == 0:
            segments += [_turn(180.0, yaw_rate_radps)]
            elapsed += 2 * turn_s
        else:
            if (going_north and lane == n_steps) or (not going_north and lane == 0):
                going_north = not going_north
            left = heading_east == going_north  # east->north and west->south are left turns
            angle = 90.0 if left else -90.0
            segments += [_turn(angle, yaw_rate_radps), _straight(step_m, speed_mps, accel_mps2),
                         _turn(angle, yaw_rate_radps)]
            elapsed += 2 * turn_s + _straight_time_s(step_m, speed_mps, accel_mps2)
            lane += 1 if going_north else -1
        heading_east = not heading_east
        segments.append(_straight(lane_m, speed_mps, accel_mps2))
        elapsed += _straight_time_s(lane_m, speed_mps, accel_mps2)
    mission = Mission(segments=tuple(segments), settle_s=1.0,
                      source=f"lawnmower over {strip} at {speed_mps} m/s, lanes {lane_spacing_m} m apart")
    return mission, (x0 + margin_m, y0 + margin_m, 0.0)


def random_mission(
    bounds: Bounds,
    start_pose: tuple[float, float, float],
    *,
    seed: int,
    speed_mps: float = 0.5,
    min_straight_m: float = 4.0,
    max_straight_m: float = 15.0,
    margin_m: float = 1.5,
    duration_s: float = 600.0,
    accel_mps2: float = 0.5,
    yaw_rate_radps: float = 1.0,
) -> Mission:
    """Random turns in place and straights that stay ``margin_m`` inside ``bounds``."""
    _require_positive(speed_mps=speed_mps, min_straight_m=min_straight_m, duration_s=duration_s,
                      accel_mps2=accel_mps2, yaw_rate_radps=yaw_rate_radps)
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = bounds[0] + margin_m, bounds[1] + margin_m, bounds[2] - margin_m, bounds[3] - margin_m
    x, y, yaw = start_pose
    segments: list[Segment] = []
    elapsed = 0.0
    while elapsed < duration_s:
        for _ in range(50):
            heading = rng.uniform(-math.pi, math.pi)
            room = _room_along(x, y, heading, (x0, y0, x1, y1))
            if room >= min_straight_m:
                break
        else:
            raise ValueError(f"no room for a {min_straight_m} m straight from ({x:.1f}, {y:.1f}) in {bounds}")
        length = float(rng.uniform(min_straight_m, min(max_straight_m, room)))
        turn = math.degrees(math.atan2(math.sin(heading - yaw), math.cos(heading - yaw)))
        if abs(turn) > 1.0:
            segments.append(_turn(turn, yaw_rate_radps))
            elapsed += abs(math.radians(turn)) / yaw_rate_radps + 1.0
        segments.append(_straight(length, speed_mps, accel_mps2))
        elapsed += _straight_time_s(length, speed_mps, accel_mps2)
        x, y, yaw = x + length * math.cos(heading), y + length * math.sin(heading), heading
    return Mission(segments=tuple(segments), settle_s=1.0,
                   source=f"random straights in {bounds} at {speed_mps} m/s, seed {seed}")


def _room_along(x: float, y: float, heading: float, box: Bounds) -> float:
    """Distance from (x, y) along ``heading`` to the edge of ``box`` (0 when outside)."""
    x0, y0, x1, y1 = box
    if not (x0 <= x <= x1 and y0 <= y <= y1):
        return 0.0
    c, s = math.cos(heading), math.sin(heading)
    limits = []
    if c > 1e-12:
        limits.append((x1 - x) / c)
    elif c < -1e-12:
        limits.append((x0 - x) / c)
    if s > 1e-12:
        limits.append((y1 - y) / s)
    elif s < -1e-12:
        limits.append((y0 - y) / s)
    return min(limits) if limits else math.inf


def world_bounds(world) -> Bounds:
    """The box around a world's regions (its default terrain extends without bound)."""
    if not world.regions:
        raise ValueError(f"{world.source or 'world'}: field 'region': the world has no regions, so it has no bounds")
    pts = np.concatenate([poly for _, poly in world.regions])
    return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())


def fleet_strips(bounds: Bounds, n_robots: int) -> list[Bounds]:
    """Split ``bounds`` into ``n_robots`` strips stacked along y, one per robot."""
    x0, y0, x1, y1 = bounds
    edges = np.linspace(y0, y1, n_robots + 1)
    return [(x0, float(edges[k]), x1, float(edges[k + 1])) for k in range(n_robots)]
