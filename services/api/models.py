"""Response models that exist only at the HTTP edge: views of the robots registry and health.

Everything the mapper answers is served with the reply models of ``schemas/``; these compose the
robots' own wire messages (``Pose``, ``RobotStatus``) rather than copying their fields.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, Field

from schemas.robot import Pose, RobotStatus
from services.api.fleet import RobotRecord


class MapPose(BaseModel):
    """The robot's base_link in the fleet ``map`` frame (its odom pose through map->odom)."""

    frame_id: str = "map"
    x_m: float
    y_m: float
    yaw_rad: float


class RobotView(BaseModel):
    """One robot as the API sees it: online from liveliness, the rest from its last messages."""

    robot_id: str
    online: bool = Field(description="Its liveliness token is declared (debounced)")
    last_seen_s_ago: float | None = Field(description="Seconds since any message or token event")
    run_id: str | None
    distance_m: float | None = Field(description="Distance driven since its last absolute fix, m")
    current_terrain: str | None = Field(description="Label of its latest terrain observation")
    current_terrain_probability: float | None
    current_cr: float | None = Field(description="C_r of its latest observation (eq. (6))")
    observations_seen: int
    pose: Pose | None = Field(description="Latest pose, {robot}/odom -> {robot}/base_link")
    map_pose: MapPose | None = Field(description="Latest pose in the map frame, when map->odom is known")
    status: RobotStatus | None


class RobotsReply(BaseModel):
    robots: list[RobotView]
    online: int
    total: int
    router_connected: bool = Field(
        description="False from when the API's session lost its last router transport until one opened "
                    "again; meanwhile each robot's `online` is what it was when the link dropped "
                    "(`services.api.fleet`)")


def map_pose(pose: Pose | None) -> MapPose | None:
    if pose is None or pose.map_to_odom is None:
        return None
    t = pose.map_to_odom
    c, s = math.cos(t.yaw_rad), math.sin(t.yaw_rad)
    yaw = math.atan2(math.sin(pose.yaw_rad + t.yaw_rad), math.cos(pose.yaw_rad + t.yaw_rad))
    return MapPose(x_m=c * pose.x_m - s * pose.y_m + t.x_m, y_m=s * pose.x_m + c * pose.y_m + t.y_m,
                   yaw_rad=yaw)


def robot_view(rec: RobotRecord, online: bool, now_s: float) -> RobotView:
    obs = rec.observation
    run_id = next((m.run_id for m in (rec.status, rec.pose, obs) if m is not None), None)
    return RobotView(
        robot_id=rec.robot_id,
        online=online,
        last_seen_s_ago=None if rec.last_seen_s is None else max(0.0, now_s - rec.last_seen_s),
        run_id=run_id,
        distance_m=None if rec.pose is None else rec.pose.distance_since_fix_m,
        current_terrain=None if obs is None else obs.label,
        current_terrain_probability=None if obs is None else obs.probabilities[obs.label],
        current_cr=None if obs is None else obs.cr,
        observations_seen=rec.observations,
        pose=rec.pose,
        map_pose=map_pose(rec.pose),
        status=rec.status,
    )
