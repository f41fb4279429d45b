"""The HTTP API against real processes: router, mapper and uvicorn on 127.0.0.1.

The map tests publish synthetic terrain observations (eq. (6) torques for a known C_r) from a real
Zenoh session, let the real mapper fuse them, and read them back over HTTP.
"""

from __future__ import annotations

import io
import math

import httpx
import numpy as np
import pytest
import zenoh
from PIL import Image

from rollmap.supervisor import wait_until
from schemas import keys
from schemas.map import ErrorReply
from schemas.robot import MapToOdom, Pose
from services.mapper import export
from services.mapper.synthetic import synthetic_observation
from services.zenoh_config import client_config

RUN = "api-test-run"


@pytest.fixture
def zsession(zenoh_router):
    with zenoh.open(client_config(zenoh_router)) as session:
        yield session


def test_bad_parameters_get_4xx_naming_the_parameter(api_server):
    cases = {
        "/v1/map/cells?bbox=1,2,3": ("bbox", "four numbers"),
        "/v1/map/cells?bbox=0,0,a,1": ("bbox", "numbers"),
        "/v1/map/cells?bbox=5,0,1,1": ("bbox", "x0 < x1"),
        "/v1/map/cells?bbox=0,0,nan,1": ("bbox", "finite"),
        "/v1/map/cells?bbox=0,0,2000,2000": ("bbox", "m^2"),
        "/v1/map/cells": ("bbox", "required"),
        "/v1/map/grid?bbox=0,0,1,1&layer=height": ("layer", "height"),
        "/v1/robots/Not_A_Robot": ("robot_id", "does not match"),
        "/v1/runs/bad%20run/stats": ("run_id", "does not match"),
    }
    for path, (field, words) in cases.items():
        resp = httpx.get(api_server + path)
        assert resp.status_code == 422, path
        body = resp.json()
        assert body["field"] == field and words in body["error"], (path, body)
    resp = httpx.get(api_server + "/v1/robots/r404")
    assert resp.status_code == 404 and resp.json()["field"] == "robot_id"


def test_no_mapper_is_503_and_not_ready(api_server):
    assert httpx.get(api_server + "/healthz").status_code == 200
    for path in ("/readyz", "/v1/map", "/v1/map/cells?bbox=0,0,1,1", "/v1/runs", "/v1/stats"):
        resp = httpx.get(api_server + path)
        assert resp.status_code == 503, path
        assert "mapper" in resp.json()["error"]


def test_openapi_documents_every_resource(api_server):
    spec = httpx.get(api_server + "/openapi.json").json()
    for path in ("/v1/map", "/v1/map/cells", "/v1/map/grid", "/v1/robots", "/v1/robots/{robot_id}",
                 "/v1/runs", "/v1/runs/{run_id}/stats", "/v1/stats", "/healthz", "/readyz"):
        assert path in spec["paths"], path
    assert "CellsReply" in spec["components"]["schemas"]
    assert httpx.get(api_server + "/docs").status_code == 200


def test_map_cells_grid_runs_and_stats_from_the_mapper(mapper_service, api_server, zsession):
    assert wait_until(lambda: httpx.get(api_server + "/readyz").status_code == 200), "mapper never ready"
    # Robot "r1" started at map (2, 3, 0) drives 4 m along odom x over tar road (C_r 0.020),
    # then 4 m further over sand (C_r 0.120), in 1 m windows.
    pub = zsession.declare_publisher(keys.robot_key("r1", "observation"),
                                     congestion_control=zenoh.CongestionControl.BLOCK)
    for seq in range(8):
        label, cr = ("tar_road", 0.020) if seq < 4 else ("sand", 0.120)
        obs = synthetic_observation(
            "r1", RUN, seq, [(seq + 0.05, 0.0), (seq + 0.95, 0.0)], label=label, cr=cr,
            map_to_odom=(2.0, 3.0, 0.0), t_start_s=float(seq), duration_s=1.0,
        )
        pub.put(obs.to_json_bytes())

    def cells():
        resp = httpx.get(api_server + "/v1/map/cells", params={"bbox": "0,0,12,6"})
        assert resp.status_code == 200, resp.text
        body = resp.json()
        return body if len(body["cells"]) >= 30 else None

    body = wait_until(cells)
    assert body, "the observations never reached the map"
    res = body["resolution_m"]
    by_label = {}
    for cell in body["cells"]:
        x_center = (cell["ix"] + 0.5) * res
        assert 3.0 <= (cell["iy"] + 0.5) * res <= 3.0 + res, cell  # the path runs along map y = 3
        truth = "tar_road" if x_center < 6.0 else "sand"
        by_label.setdefault(truth, []).append(cell)
    tar = [c for c in by_label["tar_road"] if c["ix"] * res >= 2.1 and (c["ix"] + 1) * res <= 5.9]
    sand = [c for c in by_label["sand"] if c["ix"] * res >= 6.1 and (c["ix"] + 1) * res <= 9.9]
    assert tar and sand
    assert all(c["label"] == "tar_road" and math.isclose(c["cr_mean"], 0.020, rel_tol=1e-6) for c in tar)
    assert all(c["label"] == "sand" and math.isclose(c["cr_mean"], 0.120, rel_tol=1e-6) for c in sand)

    meta = httpx.get(api_server + "/v1/map").json()
    assert meta["frame_id"] == "map" and meta["cell_count"] >= len(body["cells"])
    assert meta["bbox"]["x0_m"] <= 2.0 and meta["bbox"]["x1_m"] >= 10.0

    grid = httpx.get(api_server + "/v1/map/grid", params={"bbox": "0,0,12,6", "layer": "cr_mean"}).json()
    assert len(grid["values"]) == grid["width"] * grid["height"]
    known = [v for v in grid["values"] if v is not None]
    assert len(known) == len(body["cells"])
    assert min(known) == pytest.approx(0.020) and max(known) == pytest.approx(0.120)

    runs = wait_until(lambda: [r for r in httpx.get(api_server + "/v1/runs").json()["runs"] if r["run_id"] == RUN])
    assert runs and runs[0]["observations"] == 8
    stats = httpx.get(api_server + f"/v1/runs/{RUN}/stats").json()
    groups = {g["label"]: g for g in stats["groups"]}
    assert set(groups) == {"tar_road", "sand"}
    # eq. (6): tau = C_r R N_w with R = 0.075 m, N_w = 52.97 N.
    assert groups["sand"]["left"]["mean_torque_nm"] == pytest.approx(0.120 * 0.075 * 52.97, rel=1e-6)
    assert groups["tar_road"]["count"] == 4

    missing = httpx.get(api_server + "/v1/runs/no-such-run/stats")
    assert missing.status_code == 404 and missing.json()["error"]

    fleet = httpx.get(api_server + "/v1/stats").json()
    assert fleet["observations_applied"] == 8


def test_robots_online_from_liveliness_with_their_last_pose(api_server, zsession):
    token = zsession.liveliness().declare_token(keys.alive_key("r7"))
    pose = Pose(
        robot_id="r7", run_id=RUN, seq=1, time_s=2.0, frame_id="r7/odom", child_frame_id="r7/base_link",
        x_m=1.0, y_m=0.0, yaw_rad=0.0, speed_mps=0.3, yaw_rate_radps=0.0, distance_since_fix_m=4.0,
        map_to_odom=MapToOdom(child_frame_id="r7/odom", x_m=-3.0, y_m=2.0, yaw_rad=math.pi),
    )
    zsession.put(keys.robot_key("r7", "pose"), b"{not json")  # a bad payload is counted, not fatal
    zsession.put(keys.robot_key("r7", "pose"), pose.to_json_bytes())

    def seen():
        body = httpx.get(api_server + "/v1/robots").json()
        return body if body["online"] == 1 and body["robots"][0]["pose"] else None

    body = wait_until(seen)
    assert body, "r7 never appeared online with a pose"
    robot = httpx.get(api_server + "/v1/robots/r7").json()
    assert robot["online"] and robot["distance_m"] == 4.0 and robot["run_id"] == RUN
    # map->odom (-3, 2, 180 deg): odom (1, 0) is map (-4, 2).
    assert robot["map_pose"]["x_m"] == pytest.approx(-4.0) and robot["map_pose"]["y_m"] == pytest.approx(2.0)

    token.undeclare()
    gone = wait_until(lambda: not httpx.get(api_server + "/v1/robots/r7").json()["online"], timeout_s=10.0)
    assert gone, "r7 still online after its token was undeclared"


def test_tile_indices_and_speed_limits_out_of_range_are_422(api_server):
    """A tile index past any map coordinate and a speed limit that would make the Nav2 multiplier 0
    are the client's errors, named, never a 500."""
    huge = 10**309
    for path, field in ((f"/v1/map/tiles/0/{huge}/0.png", "x"), (f"/v1/map/tiles/0/0/{-huge}.png", "y"),
                        (f"/v1/map/tiles/5/{2**31}/0.png", "x"), ("/v1/map/export/nav2.zip?speeds=tar_road:5e-324", "speeds")):
        resp = httpx.get(api_server + path)
        assert resp.status_code == 422 and resp.json()["field"] == field, (path, resp.text)


def test_the_mappers_internal_errors_are_502_not_the_clients(api_server, zsession):
    """A mapper that fails on a valid query (``ErrorReply.internal``) is a 502 that says so; only its
    rejections of a query are the client's 4xx. The faulty mapper here is a Zenoh queryable that
    answers the way the mapper's query handler does when an answer raises."""
    failing = ErrorReply(error="internal error: WheelAggregate std_torque_nm is inf", internal=True).to_json_bytes()
    rejecting = ErrorReply(error="no run 'gone'", field="run_id").to_json_bytes()

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply_err(rejecting if str(query.key_expr).endswith("/gone") else failing)

    queryables = [zsession.declare_queryable(key, answer) for key in (keys.Q_META, keys.Q_RUN_WILDCARD)]
    try:
        for path in ("/v1/map", "/v1/runs/run-big/stats", "/v1/runs/run-big/stats.csv"):
            resp = httpx.get(api_server + path)
            assert resp.status_code == 502 and "failed" in resp.json()["error"] and "inf" in resp.json()["error"], path
        assert httpx.get(api_server + "/readyz").status_code == 503
        gone = httpx.get(api_server + "/v1/runs/gone/stats")
        assert gone.status_code == 404 and gone.json() == {"error": "no run 'gone'", "field": "run_id"}
    finally:
        for queryable in queryables:
            queryable.undeclare()


def test_exports_of_a_map_wider_than_one_grid_query(mapper_service, api_server, zsession):
    """Two robots 300 m apart on both axes make a 1201 x 1201-cell map at 0.25 m: more cells than one
    grid query holds (MAX_GRID_CELLS = 1024^2), so the raster is fetched in blocks; every cell is in
    the GeoJSON, in the tiles and in the Nav2 bundle."""
    assert wait_until(lambda: httpx.get(api_server + "/readyz").status_code == 200), "mapper never ready"
    for robot, label, origin in (("r1", "tar_road", (0.0, 0.0, 0.0)), ("r2", "sand", (300.0, 300.0, 0.0))):
        obs = synthetic_observation(robot, RUN, 0, [(0.1, 0.1)], label=label, cr=0.02, map_to_odom=origin)
        zsession.put(keys.robot_key(robot, "observation"), obs.to_json_bytes())
    assert wait_until(lambda: httpx.get(api_server + "/v1/map").json()["cell_count"] == 2), "cells never mapped"
    meta = httpx.get(api_server + "/v1/map").json()
    res = meta["resolution_m"]
    assert (meta["bbox"]["x1_m"] - meta["bbox"]["x0_m"]) / res == pytest.approx(1201)
    geojson = httpx.get(api_server + "/v1/map/export.geojson", timeout=120.0)
    assert geojson.status_code == 200, geojson.text
    features = {f["properties"]["terrain"]: f for f in geojson.json()["features"]}
    assert set(features) == {"tar_road", "sand"} and all(f["properties"]["cell_count"] == 1 for f in features.values())
    for label, (x_m, y_m) in (("tar_road", (0.1, 0.1)), ("sand", (300.1, 300.1))):
        (ring,) = features[label]["geometry"]["coordinates"]
        xs, ys = [p[0] for p in ring], [p[1] for p in ring]
        assert min(xs) < x_m < max(xs) and min(ys) < y_m < max(ys) and max(xs) - min(xs) == pytest.approx(res)
        # zoom 8: 1 m tiles, 256 px of 4 mm over the 0.25 m cell; tile (x, y) covers x in [x ts, (x + 1) ts)
        # and y in (-(y + 1) ts, -y ts]
        ts = export.tile_size_m(8)
        tile = httpx.get(api_server + f"/v1/map/tiles/8/{math.floor(x_m / ts)}/{math.floor(-y_m / ts)}.png", timeout=60.0)
        alpha = np.asarray(Image.open(io.BytesIO(tile.content)))[..., 3]
        assert tile.status_code == 200 and alpha.max() > 0, label
    nav2 = httpx.get(api_server + "/v1/map/export/nav2.zip", timeout=60.0)
    assert nav2.status_code == 200, nav2.text


def test_bbox_edges_limits_and_the_mappers_refusals(mapper_service, api_server, zsession):
    """Cells are half-open, so a bbox of exactly one 0.25 m cell gets that cell and not the one that
    touches its far corner; the mapper's refusals (coordinates past its bound, a grid past its cell
    limit, a ``p:`` layer of no label) are 422s that name the parameter and say which limit."""
    assert wait_until(lambda: httpx.get(api_server + "/readyz").status_code == 200), "mapper never ready"
    # cell (-71, -74) is x in [-17.75, -17.5), y in [-18.5, -18.25); (-70, -73) touches its far corner
    for seq, point in enumerate([(-17.6, -18.4), (-17.4, -18.2)]):
        obs = synthetic_observation("r1", RUN, seq, [point], label="tar_road", cr=0.02)
        zsession.put(keys.robot_key("r1", "observation"), obs.to_json_bytes())
    assert wait_until(lambda: httpx.get(api_server + "/v1/map").json()["cell_count"] == 2), "cells never mapped"
    one_cell = {"bbox": "-17.75,-18.5,-17.5,-18.25"}
    cells = httpx.get(api_server + "/v1/map/cells", params=one_cell).json()["cells"]
    assert [(c["ix"], c["iy"]) for c in cells] == [(-71, -74)]
    grid = httpx.get(api_server + "/v1/map/grid", params={**one_cell, "layer": "count"}).json()
    assert (grid["width"], grid["height"], grid["origin_x_m"], grid["origin_y_m"]) == (1, 1, -17.75, -18.5)
    assert grid["values"] == [1.0]
    both = httpx.get(api_server + "/v1/map/cells", params={"bbox": "-17.75,-18.5,-17.4999,-18.2499"}).json()
    assert len(both["cells"]) == 2
    square = httpx.get(api_server + "/v1/map/grid", params={"bbox": "0,0,4,4", "layer": "count"}).json()
    assert (square["width"], square["height"]) == (16, 16)
    cases = {
        "/v1/map/cells?bbox=1e9,1e9,1.00000001e9,1.00000001e9": ("bbox", "beyond 1e+09 m"),
        "/v1/map/grid?bbox=0,0,256,256.25": ("bbox", "1024x1025 = 1049600 cells, more than the grid limit 1048576"),
        "/v1/map/grid?bbox=0,0,1,1&layer=p:lava": ("layer", "lava"),
    }
    for path, (field, words) in cases.items():
        resp = httpx.get(api_server + path)
        assert resp.status_code == 422 and resp.json()["field"] == field and words in resp.json()["error"], resp.text


def test_every_error_has_the_documented_shape_and_the_openapi_says_so(api_server):
    """Starlette's own 404 and 405 carry {"error", "field"} too (405 keeps Allow); the probes answer
    HEAD; the OpenAPI document declares ErrorBody, not FastAPI's HTTPValidationError, for every error."""
    missing = httpx.get(api_server + "/v1/nothing-here")
    assert missing.status_code == 404 and missing.json() == {"error": "Not Found: GET /v1/nothing-here", "field": None}
    wrong = httpx.post(api_server + "/v1/map")
    assert wrong.status_code == 405 and wrong.json()["field"] is None and "POST /v1/map" in wrong.json()["error"]
    assert "GET" in wrong.headers["allow"]
    assert httpx.head(api_server + "/healthz").status_code == 200
    assert httpx.head(api_server + "/readyz").status_code == 503  # no mapper in this test
    spec = httpx.get(api_server + "/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    assert set(spec["components"]["schemas"]["ErrorBody"]["properties"]) == {"error", "field"}
    cells = spec["paths"]["/v1/map/cells"]["get"]["responses"]
    assert set(cells) == {"200", "422", "502", "503"}
    assert cells["422"]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    assert set(spec["paths"]["/v1/runs/{run_id}/stats"]["get"]["responses"]) == {"200", "404", "422", "502", "503"}


def test_gzip_only_for_clients_that_accept_it(mapper_service, api_server):
    """Accept-Encoding is parsed with its q-values: gzip;q=0 refuses gzip (a substring test sent it)."""
    assert wait_until(lambda: httpx.get(api_server + "/readyz").status_code == 200), "mapper never ready"
    url = api_server + "/v1/map/grid?bbox=0,0,20,20&layer=count"  # 6400 nulls: large enough to gzip
    for accept, gzipped in (("gzip", True), ("gzip;q=0, identity", False), ("identity", False), ("br, *", True)):
        resp = httpx.get(url, headers={"Accept-Encoding": accept})
        assert resp.status_code == 200 and (resp.headers.get("content-encoding") == "gzip") is gzipped, accept
        assert len(resp.json()["values"]) == 6400
