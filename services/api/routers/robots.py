"""``/v1/robots``: online from liveliness, last pose, distance and current terrain per robot."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends

from services.api.deps import Link, get_link
from services.api.errors import ApiError, error_responses
from services.api.models import RobotsReply, RobotView, robot_view
from services.api.params import check_robot_id

router = APIRouter(prefix="/v1/robots", tags=["robots"])


@router.get("", response_model=RobotsReply, summary="Every robot seen since the API started")
def list_robots(link: Link = Depends(get_link)) -> RobotsReply:
    now = time.monotonic()
    views = [robot_view(rec, online, now) for rec, online in link.registry.snapshot(now)]
    return RobotsReply(robots=views, online=sum(v.online for v in views), total=len(views),
                       router_connected=link.registry.router_connected)


@router.get("/{robot_id}", response_model=RobotView, summary="One robot", responses=error_responses(404, 422))
def get_robot(robot_id: str, link: Link = Depends(get_link)) -> RobotView:
    check_robot_id(robot_id)
    now = time.monotonic()
    found = link.registry.get(robot_id, now)
    if found is None:
        raise ApiError(404, f"robot '{robot_id}' has not been seen", "robot_id")
    return robot_view(found[0], found[1], now)
