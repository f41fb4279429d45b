"""The robots registry's online rule, driven with an explicit clock (no Zenoh needed)."""

from __future__ import annotations

import math

from schemas.robot import MapToOdom, Pose
from services.api.fleet import FleetRegistry
from services.api.models import robot_view


def _pose(robot_id: str, x_m: float, y_m: float, yaw_rad: float, start=(10.0, 5.0, math.pi / 2)) -> Pose:
    return Pose(
        robot_id=robot_id, run_id="run-1", seq=3, time_s=1.0, frame_id=f"{robot_id}/odom",
        child_frame_id=f"{robot_id}/base_link", x_m=x_m, y_m=y_m, yaw_rad=yaw_rad, speed_mps=0.2,
        yaw_rate_radps=0.0, distance_since_fix_m=12.5,
        map_to_odom=MapToOdom(child_frame_id=f"{robot_id}/odom", x_m=start[0], y_m=start[1], yaw_rad=start[2]),
    )


def test_token_gone_is_offline_only_after_the_debounce():
    reg = FleetRegistry(offline_debounce_s=1.5)
    reg.token_put("r1", now_s=0.0)
    reg.token_delete("r1", now_s=10.0)
    assert reg.get("r1", now_s=11.0)[1] is True  # 1 s gone < 1.5 s
    assert reg.get("r1", now_s=11.6)[1] is False


def test_token_back_within_the_debounce_never_flickers():
    reg = FleetRegistry(offline_debounce_s=1.5)
    reg.token_put("r1", now_s=0.0)
    reg.token_delete("r1", now_s=5.0)
    reg.token_put("r1", now_s=5.5)
    assert reg.get("r1", now_s=100.0)[1] is True


def test_a_robot_heard_without_a_token_is_listed_offline():
    reg = FleetRegistry(offline_debounce_s=1.5)
    reg.pose(_pose("r2", 0.0, 0.0, 0.0), now_s=1.0)
    [(rec, online)] = reg.snapshot(now_s=2.0)
    assert rec.robot_id == "r2" and online is False


def test_view_places_the_odom_pose_in_the_map_frame():
    reg = FleetRegistry(offline_debounce_s=1.5)
    reg.token_put("r3", now_s=0.0)
    # map->odom = (10, 5, +90 deg): odom (2, 0) heading 0 is map (10, 7) heading +90 deg.
    reg.pose(_pose("r3", 2.0, 0.0, 0.0), now_s=1.0)
    rec, online = reg.get("r3", now_s=1.25)
    view = robot_view(rec, online, now_s=1.25)
    assert view.online and view.run_id == "run-1" and view.distance_m == 12.5
    assert math.isclose(view.map_pose.x_m, 10.0, abs_tol=1e-12)
    assert math.isclose(view.map_pose.y_m, 7.0, abs_tol=1e-12)
    assert math.isclose(view.map_pose.yaw_rad, math.pi / 2, abs_tol=1e-12)
    assert math.isclose(view.last_seen_s_ago, 0.25)


def _fleet_with_link(debounce_s: float = 1.5) -> FleetRegistry:
    reg = FleetRegistry(offline_debounce_s=debounce_s)
    reg.router_transport("router-a", opened=True, now_s=0.0)
    return reg


def test_tokens_that_went_with_the_apis_link_hold_through_the_outage_and_count_from_its_end():
    """A router restart: the API loses its link at 10 s (Zenoh deletes every token, here just before it
    reports the transport closed), the router is back at 14 s. r1 reconnects 0.4 s after the API, r2
    never does: it is offline 1.5 s after the link's return, not 1.5 s after its token went."""
    reg = _fleet_with_link()
    for robot in ("r1", "r2"):
        reg.token_put(robot, now_s=1.0)
    reg.token_delete("r1", now_s=9.99)
    reg.token_delete("r2", now_s=9.99)
    reg.router_transport("router-a", opened=False, now_s=10.0)
    assert not reg.router_connected
    assert [online for _, online in reg.snapshot(now_s=13.9)] == [True, True]  # what they were
    reg.router_transport("router-a", opened=True, now_s=14.0)
    assert reg.router_connected
    reg.token_put("r1", now_s=14.4)
    assert [online for _, online in reg.snapshot(now_s=15.4)] == [True, True]
    assert [online for _, online in reg.snapshot(now_s=15.6)] == [True, False]


def test_a_robot_offline_before_the_outage_stays_offline_through_it():
    reg = _fleet_with_link()
    reg.token_put("r1", now_s=1.0)
    reg.token_delete("r1", now_s=2.0)
    reg.router_transport("router-a", opened=False, now_s=10.0)
    assert reg.get("r1", now_s=11.0)[1] is False
    reg.router_transport("router-a", opened=True, now_s=14.0)
    assert reg.get("r1", now_s=14.1)[1] is False


def test_the_link_is_down_only_without_any_router():
    reg = _fleet_with_link()
    reg.router_transport("router-b", opened=True, now_s=1.0)
    reg.token_put("r1", now_s=1.0)
    reg.router_transport("router-a", opened=False, now_s=5.0)
    reg.token_delete("r1", now_s=5.0)  # the robot's own router was router-a
    assert reg.router_connected
    assert reg.get("r1", now_s=6.6)[1] is False


def test_a_second_outage_before_the_tokens_are_back_holds_them_again():
    """A router crash-looping: down at 10 s, back at 14 s, down again at 14.2 s before any robot is
    back, back for good at 20 s. r1 reconnects at 20.3 s; r2 died meanwhile and is offline 1.5 s
    after the last return."""
    reg = _fleet_with_link()
    for robot in ("r1", "r2"):
        reg.token_put(robot, now_s=1.0)
        reg.token_delete(robot, now_s=9.99)
    reg.router_transport("router-a", opened=False, now_s=10.0)
    reg.router_transport("router-a", opened=True, now_s=14.0)
    reg.router_transport("router-a", opened=False, now_s=14.2)
    assert [online for _, online in reg.snapshot(now_s=19.0)] == [True, True]
    reg.router_transport("router-a", opened=True, now_s=20.0)
    reg.token_put("r1", now_s=20.3)
    assert [online for _, online in reg.snapshot(now_s=21.4)] == [True, True]
    assert [online for _, online in reg.snapshot(now_s=21.6)] == [True, False]
