"""The export, stream and metrics endpoints over real HTTP against the real mapper.

The map holds `TRUTH` (tar road, grass, sand in 4 m bands along map x); every export is decoded
the way its consumer would decode it and compared with the cells the mapper serves.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import zipfile

import httpx
import numpy as np
import pytest
import yaml
from matplotlib.path import Path as MplPath
from PIL import Image

from schemas import keys
from schemas.robot import MapToOdom, Pose
from services.mapper import export
from services.mapper.synthetic import synthetic_observation
from services.metrics import Registry
from services.metrics import start_metrics_server
from rollmap.supervisor import free_tcp_port, wait_until

from webstack import ROBOT, RUN, START, TRUTH


def _truth_label(x_m: float) -> str:
    return next(label for label, _, x0, x1 in TRUTH if x0 <= x_m < x1)


@pytest.fixture(scope="module")
def cells(web_stack):
    meta = httpx.get(web_stack.url + "/v1/map").json()
    b = meta["bbox"]
    bbox = f"{b['x0_m'] - 1},{b['y0_m'] - 1},{b['x1_m'] + 1},{b['y1_m'] + 1}"
    reply = httpx.get(web_stack.url + "/v1/map/cells", params={"bbox": bbox}).json()
    assert reply["cells"] and not reply["truncated"]
    return meta, reply["cells"]


def _centre(cell: dict, res: float) -> tuple[float, float]:
    return (cell["ix"] + 0.5) * res, (cell["iy"] + 0.5) * res


def test_tiles_show_each_cells_terrain_and_cr(web_stack, cells):
    meta, cell_list = cells
    res = meta["resolution_m"]
    legend = httpx.get(web_stack.url + "/v1/map/legend").json()["terrains"]
    assert set(legend) >= {"tar_road", "grass", "sand"}
    z = 4  # 16 m tiles, 6.25 cm pixels
    px = export.tile_size_m(z) / export.TILE_SIZE_PX
    tiles: dict[tuple[str, int, int], np.ndarray] = {}
    for cell in cell_list:
        cx, cy = _centre(cell, res)
        tx, ty = math.floor(cx / export.tile_size_m(z)), math.floor(-cy / export.tile_size_m(z))
        row = int((-ty * export.tile_size_m(z) - cy) // px)
        col = int((cx - tx * export.tile_size_m(z)) // px)
        for layer in ("terrain", "cr"):
            key = (layer, tx, ty)
            if key not in tiles:
                resp = httpx.get(f"{web_stack.url}/v1/map/tiles/{z}/{tx}/{ty}.png", params={"layer": layer})
                assert resp.status_code == 200 and resp.headers["content-type"] == "image/png"
                tiles[key] = np.asarray(Image.open(io.BytesIO(resp.content)).convert("RGBA"))
        rgba = tiles[("terrain", tx, ty)][row, col]
        assert "#%02x%02x%02x" % tuple(rgba[:3]) == legend[cell["label"]]
        assert cell["label"] == _truth_label(cx)
        assert rgba[3] == export.confidence_alpha(np.array(cell["probabilities"][cell["label"]]))
        # C_r layer: brighter for larger C_r (viridis), opaque where mapped.
        assert tiles[("cr", tx, ty)][row, col, 3] == 255
    lum = {label: [] for label, *_ in TRUTH}
    for cell in cell_list:
        cx, cy = _centre(cell, res)
        tx, ty = math.floor(cx / 16.0), math.floor(-cy / 16.0)
        row, col = int((-ty * 16.0 - cy) // px), int((cx - tx * 16.0) // px)
        lum[cell["label"]].append(float(np.dot(tiles[("cr", tx, ty)][row, col, :3], [0.2126, 0.7152, 0.0722])))
    assert np.mean(lum["tar_road"]) < np.mean(lum["grass"]) < np.mean(lum["sand"])


def test_tile_etag_and_bad_requests(web_stack, cells):
    first = httpx.get(f"{web_stack.url}/v1/map/tiles/3/0/-1.png")
    assert first.status_code == 200 and first.headers["etag"]
    again = httpx.get(f"{web_stack.url}/v1/map/tiles/3/0/-1.png", headers={"If-None-Match": first.headers["etag"]})
    assert again.status_code == 304
    empty = httpx.get(f"{web_stack.url}/v1/map/tiles/3/50/50.png")
    assert np.asarray(Image.open(io.BytesIO(empty.content)))[..., 3].max() == 0
    for path, field in (("/v1/map/tiles/3/0/0.png?layer=height", "layer"), ("/v1/map/tiles/40/0/0.png", "z"),
                        ("/v1/map/tiles/a/0/0.png", "z")):
        resp = httpx.get(web_stack.url + path)
        assert resp.status_code == 422 and resp.json()["field"] == field, (path, resp.text)


def test_geojson_polygons_cover_the_mapped_cells(web_stack, cells):
    meta, cell_list = cells
    res = meta["resolution_m"]
    resp = httpx.get(web_stack.url + "/v1/map/export.geojson")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("application/geo+json")
    collection = resp.json()
    assert collection["rollmap_frame"]["frame_id"] == "map" and collection["rollmap_frame"]["units"] == "m"
    polygons = [(f["properties"]["terrain"], [MplPath(ring) for ring in f["geometry"]["coordinates"]])
                for f in collection["features"]]
    assert {t for t, _ in polygons} >= {"tar_road", "grass", "sand"}
    for cell in cell_list:
        centre = _centre(cell, res)
        hits = [t for t, (outer, *holes) in polygons
                if outer.contains_point(centre) and not any(h.contains_point(centre) for h in holes)]
        assert hits == [cell["label"]], (cell["ix"], cell["iy"], hits)
    total = sum(f["properties"]["cell_count"] for f in collection["features"])
    assert total == len(cell_list) == meta["cell_count"]


def _nav2_value(pixel: int, meta: dict) -> float:
    return (255 - pixel) / 255.0


def test_nav2_zip_has_map_resolution_origin_and_speed_mask(web_stack, cells):
    meta, cell_list = cells
    res = meta["resolution_m"]
    resp = httpx.get(web_stack.url + "/v1/map/export/nav2.zip", params={"speeds": "tar_road:1.0,grass:0.5,sand:0.2"})
    assert resp.status_code == 200 and resp.headers["content-type"] == "application/zip"
    with zipfile.ZipFile(io.BytesIO(resp.content)) as zf:
        occ_meta = yaml.safe_load(zf.read("map.yaml"))
        occ = np.asarray(Image.open(io.BytesIO(zf.read(occ_meta["image"]))))
        mask_meta = yaml.safe_load(zf.read("speed_mask.yaml"))
        mask = np.asarray(Image.open(io.BytesIO(zf.read(mask_meta["image"]))))
        info = yaml.safe_load(zf.read("speed_filter_info.yaml"))["costmap_filter_info_server"]["ros__parameters"]
    assert occ_meta["resolution"] == pytest.approx(res) and mask_meta["resolution"] == pytest.approx(res)
    ox, oy = occ_meta["origin"][:2]
    # The origin is the lower-left corner of the lowest, leftmost cell: on the cell grid, at or
    # below every mapped cell.
    assert ox == pytest.approx(round(ox / res) * res) and oy == pytest.approx(round(oy / res) * res)
    assert ox <= min(c["ix"] for c in cell_list) * res and oy <= min(c["iy"] for c in cell_list) * res
    height = occ.shape[0]
    speeds = {"tar_road": 1.0, "grass": 0.5, "sand": 0.2}
    mapped = set()
    for cell in cell_list:
        cx, cy = _centre(cell, res)
        col, row = math.floor((cx - ox) / res), height - 1 - math.floor((cy - oy) / res)
        mapped.add((row, col))
        assert _nav2_value(int(occ[row, col]), occ_meta) < occ_meta["free_thresh"]  # free
        value = round(_nav2_value(int(mask[row, col]), mask_meta) * 100)
        assert value * info["multiplier"] + info["base"] == pytest.approx(speeds[cell["label"]], abs=info["multiplier"] / 2 + 1e-9)
    unmapped = [(r, c) for r in range(height) for c in range(occ.shape[1]) if (r, c) not in mapped]
    for r, c in unmapped:
        value = _nav2_value(int(occ[r, c]), occ_meta)
        assert occ_meta["free_thresh"] <= value <= occ_meta["occupied_thresh"]  # unknown
        assert round(_nav2_value(int(mask[r, c]), mask_meta) * 100) == 0  # no speed limit
    bad = httpx.get(web_stack.url + "/v1/map/export/nav2.zip", params={"speeds": "grass:fast"})
    assert bad.status_code == 422 and bad.json()["field"] == "speeds"
    bad = httpx.get(web_stack.url + "/v1/map/export/nav2.zip", params={"lethal": "lava"})
    assert bad.status_code == 422 and bad.json()["field"] == "lethal"


def test_nav2_speed_limits_are_never_loosened(web_stack, cells):
    """Over real HTTP: a limit is rounded down (0.335 m/s -> mask 33 x 0.01), one the mask cannot hold
    is a 422 naming the terrain and the smallest limit, and a speeds entry for a terrain the map
    does not have is a 422 naming it (it used to be dropped, and still to set the multiplier)."""
    resp = httpx.get(web_stack.url + "/v1/map/export/nav2.zip", params={"speeds": "tar_road:0.335,grass:1.0"})
    assert resp.status_code == 200, resp.text
    with zipfile.ZipFile(io.BytesIO(resp.content)) as zf:
        info = yaml.safe_load(zf.read("speed_filter_info.yaml"))["costmap_filter_info_server"]["ros__parameters"]
        legend = {t["name"]: t for t in yaml.safe_load(zf.read("terrains.yaml"))["terrains"]}
    assert legend["tar_road"]["speed_mask_value"] == 33 and legend["grass"]["speed_mask_value"] == 100
    assert 33 * info["multiplier"] <= 0.335 and 100 * info["multiplier"] <= 1.0
    for speeds, words in (("grass:1.0,tar_road:0.004", ("'tar_road'", "0.01 m/s")),
                          ("tar_road:0.4,foo:100", ("foo", "not in the map"))):
        bad = httpx.get(web_stack.url + "/v1/map/export/nav2.zip", params={"speeds": speeds})
        assert bad.status_code == 422 and bad.json()["field"] == "speeds", bad.text
        assert all(w in bad.json()["error"] for w in words), bad.json()


def test_stats_csv_matches_run_stats_and_plots_render(web_stack, cells):
    stats = httpx.get(f"{web_stack.url}/v1/runs/{RUN}/stats").json()
    resp = httpx.get(f"{web_stack.url}/v1/runs/{RUN}/stats.csv")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(resp.text)))
    assert len(rows) == len(stats["groups"])
    for row, group in zip(rows, stats["groups"]):
        assert row["label"] == group["label"] and int(row["windows"]) == group["count"]
        assert float(row["left_mean_torque_nm"]) == pytest.approx(group["left"]["mean_torque_nm"])
    sand = [r for r in rows if r["label"] == "sand"]
    # eq. (6): tau = C_r R N_w = 0.120 * 0.075 m * 52.97 N per wheel.
    assert float(sand[0]["right_mean_torque_nm"]) == pytest.approx(0.120 * 0.075 * 52.97, rel=1e-6)
    for kind in ("box", "torque_speed"):
        png = httpx.get(f"{web_stack.url}/v1/runs/{RUN}/plots/{kind}.png")
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert Image.open(io.BytesIO(png.content)).size == (640, 400)
        svg = httpx.get(f"{web_stack.url}/v1/runs/{RUN}/plots/{kind}.svg")
        assert svg.headers["content-type"] == "image/svg+xml" and b"<svg" in svg.content[:500]
    assert httpx.get(f"{web_stack.url}/v1/runs/{RUN}/plots/pie.png").json()["field"] == "kind"
    assert httpx.get(f"{web_stack.url}/v1/runs/{RUN}/plots/box.gif").json()["field"] == "fmt"
    assert httpx.get(f"{web_stack.url}/v1/runs/no-such-run/stats.csv").status_code == 404


def test_stream_pushes_map_updates_and_map_frame_poses(web_stack, cells):
    from websockets.sync.client import connect

    ws_url = web_stack.url.replace("http://", "ws://") + "/v1/stream"
    with connect(ws_url, open_timeout=10) as ws:
        hello = json.loads(ws.recv(timeout=10))
        # The module's first viewer: the hub has seen no update yet, and says the mapper's seq anyway.
        mapper_seq = httpx.get(web_stack.url + "/v1/stats").json()["update_seq"]
        assert hello["type"] == "hello" and hello["update_seq"] == mapper_seq
        # A new window of sand at map x 20.05..20.95, y 2.1, and a pose 1 m along odom x.
        seq = 10_000
        obs = synthetic_observation(ROBOT, RUN, seq, [(19.05, 0.1), (19.95, 0.1)], label="sand", cr=0.12,
                                    map_to_odom=START, t_start_s=float(seq))
        web_stack.session.put(keys.robot_key(ROBOT, "observation"), obs.to_json_bytes())
        yaw = 0.5
        pose = Pose(robot_id=ROBOT, run_id=RUN, seq=1, time_s=1.0, frame_id=f"{ROBOT}/odom",
                    child_frame_id=f"{ROBOT}/base_link", x_m=1.0, y_m=0.0, yaw_rad=0.1, speed_mps=0.2,
                    yaw_rate_radps=0.0, distance_since_fix_m=1.0,
                    map_to_odom=MapToOdom(child_frame_id=f"{ROBOT}/odom", x_m=START[0], y_m=START[1], yaw_rad=yaw))
        got_update = got_pose = None
        for _ in range(200):
            if got_update and got_pose:
                break
            web_stack.session.put(keys.robot_key(ROBOT, "pose"), pose.to_json_bytes())
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "map_update" and any(r["seq"] == seq for r in msg["update"]["applied"]):
                got_update = msg["update"]
            elif msg["type"] == "poses":
                got_pose = next((p for p in msg["poses"] if p["robot_id"] == ROBOT), None)
    assert got_update and got_pose
    res = got_update["resolution_m"]
    assert {c["label"] for c in got_update["cells"]} == {"sand"}
    assert all(20.0 - res <= (c["ix"] + 0.5) * res <= 21.0 + res for c in got_update["cells"])
    # map = R(yaw) * odom + t: odom (1, 0) -> (1 + cos 0.5, 2 + sin 0.5).
    assert got_pose["x_m"] == pytest.approx(START[0] + math.cos(yaw))
    assert got_pose["y_m"] == pytest.approx(START[1] + math.sin(yaw))
    assert got_pose["yaw_rad"] == pytest.approx(0.6)

    # The tiles follow: the new sand cell shows up once the snapshot is rebuilt in the background.
    legend = httpx.get(web_stack.url + "/v1/map/legend").json()["terrains"]
    cell = got_update["cells"][0]
    cx, cy = (cell["ix"] + 0.5) * res, (cell["iy"] + 0.5) * res
    z = 4
    ts = export.tile_size_m(z)
    tx, ty = math.floor(cx / ts), math.floor(-cy / ts)
    row, col = int((-ty * ts - cy) // (ts / 256)), int((cx - tx * ts) // (ts / 256))

    def sand_on_tile():
        png = httpx.get(f"{web_stack.url}/v1/map/tiles/{z}/{tx}/{ty}.png").content
        rgba = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))[row, col]
        return rgba[3] > 0 and "#%02x%02x%02x" % tuple(rgba[:3]) == legend["sand"]

    assert wait_until(sand_on_tile, timeout_s=15), "the tile never showed the new cell"


_LABELS = r'\{(?:[a-zA-Z_][a-zA-Z0-9_]*="(?:[^"\\]|\\.)*",?)*\}'
_SAMPLE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(' + _LABELS + r')? (-?[0-9.e+-]+|\+Inf|-Inf|NaN)$')


def _prometheus(text: str) -> dict[str, list[tuple[str, float]]]:
    samples: dict[str, list[tuple[str, float]]] = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            assert not line or line.startswith(("# HELP ", "# TYPE ")), line
            continue
        match = _SAMPLE.match(line)
        assert match, f"not Prometheus text: {line!r}"
        samples.setdefault(match.group(1), []).append((match.group(2) or "", float(match.group(3))))
    return samples


def test_metrics_cover_api_mapper_and_fleet(web_stack, cells):
    meta, _ = cells
    httpx.get(f"{web_stack.url}/v1/map/tiles/2/0/-1.png")
    resp = httpx.get(web_stack.url + "/metrics")
    assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/plain; version=0.0.4")
    samples = _prometheus(resp.text)
    tile_counts = [v for labels, v in samples["rollmap_api_request_seconds_count"]
                   if 'route="/v1/map/tiles/{z}/{x}/{y}.png"' in labels]
    assert tile_counts and tile_counts[0] >= 1
    assert samples["rollmap_mapper_up"] == [("", 1.0)]
    assert samples["rollmap_map_cells"][0][1] >= meta["cell_count"]
    assert samples["rollmap_map_observations_total"][0][1] >= web_stack.observations
    assert samples["rollmap_mapper_applied_total"][0][1] >= web_stack.observations  # the mapper's own registry
    assert any(f'robot_id="{ROBOT}"' in labels for labels, _ in samples["rollmap_map_robot_seconds_since_applied"])
    assert "rollmap_api_robots_online" in samples


def test_metrics_server_for_services_without_http():
    registry = Registry()
    registry.counter("rollmap_test_events_total", "Events").inc(3, kind="a")
    port = free_tcp_port()
    server = start_metrics_server(port, registry=registry)
    try:
        resp = httpx.get(f"http://127.0.0.1:{port}/metrics")
        assert resp.status_code == 200
        assert _prometheus(resp.text)["rollmap_test_events_total"] == [('{kind="a"}', 3.0)]
        assert httpx.get(f"http://127.0.0.1:{port}/other").status_code == 404
    finally:
        server.shutdown()
        server.server_close()
