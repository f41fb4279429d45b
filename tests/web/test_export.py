"""Exports of the terrain grid decoded the way their consumers decode them.

Nav2 maps are read back with map_server's rules (trinary and scale modes, origin = lower-left
pixel corner, image row 0 = largest y); GeoJSON polygons are checked for RFC 7946 ring rules and
for covering exactly the mapped cells (point-in-polygon by matplotlib, not by the code under
test); tiles are sampled at known map points.
"""

from __future__ import annotations

import io
import json
import math
import zipfile

import numpy as np
import pytest
import yaml
from matplotlib.path import Path as MplPath
from PIL import Image

from services.mapper import export
from services.mapper.export import NO_DATA, TerrainRaster

NAMES = ("polished_cement", "tar_road", "grass", "sand")


def _asymmetric_raster() -> TerrainRaster:
    """12 x 20 cells of 0.25 m at origin (-3.0, 1.5): an L of grass with a sand hole, a diagonal
    pair of tar cells touching at one corner, a NO_DATA strip on top; nothing is symmetric."""
    labels = np.full((12, 20), 0, dtype=np.int64)  # polished cement
    labels[0:6, 0:4] = 2  # grass foot of the L ...
    labels[0:12, 0:2] = 2  # ... and its stem
    labels[2:4, 0:1] = 2
    labels[1, 1] = 3  # a single sand cell inside the grass: a hole
    labels[7, 10] = 1
    labels[8, 11] = 1  # tar cells touching diagonally only
    labels[10:12, 5:20] = NO_DATA
    rng = np.random.default_rng(3)
    confidence = np.where(labels == NO_DATA, np.nan, rng.uniform(0.3, 1.0, labels.shape))
    cr = np.where(labels == NO_DATA, np.nan, np.array([0.012, 0.020, 0.070, 0.120])[labels])
    return TerrainRaster(-3.0, 1.5, 0.25, NAMES, labels, confidence, cr)


def _cell_centre(raster: TerrainRaster, row: int, col: int) -> tuple[float, float]:
    res = raster.resolution_m
    return raster.origin_x_m + (col + 0.5) * res, raster.origin_y_m + (row + 0.5) * res


def _nav2_pixel_of(meta: dict, height: int, x_m: float, y_m: float) -> tuple[int, int]:
    """(image row, image col) holding map point (x, y), per map_server's origin convention."""
    col = math.floor((x_m - meta["origin"][0]) / meta["resolution"])
    row_from_bottom = math.floor((y_m - meta["origin"][1]) / meta["resolution"])
    return height - 1 - row_from_bottom, col


def _nav2_trinary(pixel: int, meta: dict) -> str:
    occ = (255 - pixel) / 255.0
    if occ > meta["occupied_thresh"]:
        return "occupied"
    if occ < meta["free_thresh"]:
        return "free"
    return "unknown"


def _nav2_scale(pixel: int, meta: dict) -> int:
    occ = (255 - pixel) / 255.0
    if occ > meta["occupied_thresh"]:
        return 100
    if occ < meta["free_thresh"]:
        return 0
    return int(np.rint((occ - meta["free_thresh"]) / (meta["occupied_thresh"] - meta["free_thresh"]) * 100))


def test_nav2_occupancy_map_has_resolution_origin_and_flip_right():
    raster = _asymmetric_raster()
    nav = export.nav2_occupancy_map(raster, lethal_terrains=["sand"])
    meta = yaml.safe_load(nav.yaml_text)
    image = np.asarray(Image.open(io.BytesIO(nav.png)))
    assert Image.open(io.BytesIO(nav.png)).mode == "L"
    assert meta["image"] == "map.png" and meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["resolution"] == pytest.approx(0.25)
    assert meta["origin"] == pytest.approx([-3.0, 1.5, 0.0])
    assert image.shape == (12, 20)
    expected = {-1: "unknown", 0: "free", 1: "free", 2: "free", 3: "occupied"}
    for row in range(12):
        for col in range(20):
            r, c = _nav2_pixel_of(meta, image.shape[0], *_cell_centre(raster, row, col))
            assert _nav2_trinary(int(image[r, c]), meta) == expected[int(raster.labels[row, col])], (row, col)
    # The flip is visible: the NO_DATA strip (largest y) is the image's top rows.
    assert _nav2_trinary(int(image[0, 19]), meta) == "unknown"
    assert _nav2_trinary(int(image[11, 19]), meta) == "free"


def test_nav2_rejects_lethal_terrain_not_in_map():
    with pytest.raises(ValueError, match="lava"):
        export.nav2_occupancy_map(_asymmetric_raster(), lethal_terrains=["lava"])


def test_nav2_speed_mask_decodes_to_the_speed_table():
    raster = _asymmetric_raster()
    speeds = {"polished_cement": 1.2, "tar_road": 0.9, "grass": 0.45, "sand": 0.15}
    mask, info_text = export.nav2_speed_mask(raster, speeds)
    meta = yaml.safe_load(mask.yaml_text)
    params = yaml.safe_load(info_text)["costmap_filter_info_server"]["ros__parameters"]
    assert params["type"] == 2  # absolute speed, m/s
    assert meta["mode"] == "scale" and meta["resolution"] == pytest.approx(0.25)
    assert meta["origin"] == pytest.approx([-3.0, 1.5, 0.0])
    image = np.asarray(Image.open(io.BytesIO(mask.png)))
    for row in range(12):
        for col in range(20):
            r, c = _nav2_pixel_of(meta, image.shape[0], *_cell_centre(raster, row, col))
            value = _nav2_scale(int(image[r, c]), meta)
            label = int(raster.labels[row, col])
            if label == NO_DATA:
                assert value == 0  # Nav2: mask 0 = no speed limit
            else:
                limit = value * params["multiplier"] + params["base"]
                asked = speeds[NAMES[label]]
                assert asked - 1.000001 * params["multiplier"] < limit <= asked  # rounded down, never looser


def test_nav2_speed_mask_rejects_non_positive_speeds():
    with pytest.raises(ValueError, match="grass"):
        export.nav2_speed_mask(_asymmetric_raster(), {"grass": 0.0})


def test_nav2_speed_limits_round_down_and_unencodable_ones_are_refused():
    """Every limit Nav2 decodes is at most the one asked for, over many tables (0.335 -> 0.33, and
    fastest / 100 rounded up in floating point must not lift the fastest terrain above its limit);
    a limit below fastest / 100 is refused naming the terrain and that smallest limit instead of
    being raised to it; table entries for terrains the map does not have do not set the multiplier."""
    rng = np.random.default_rng(5)
    tables = [{"polished_cement": 1.0, "tar_road": 0.335}, {"polished_cement": 0.007, "grass": 0.007}]
    tables += [dict(zip(NAMES, rng.uniform(0.1, 3.0, 4).round(rng.integers(1, 5)))) for _ in range(300)]
    for table in tables:
        multiplier, values = export.speed_mask_encoding(NAMES, table)
        for name, asked in table.items():
            applied = values[name] * multiplier  # one mask step below the limit at most (plus rounding)
            assert 1 <= values[name] <= 100 and asked - 1.000001 * multiplier < applied <= asked, (table, name)
    with pytest.raises(export.SpeedLimitError, match=r"'tar_road'.* 0\.01 m/s") as refused:
        export.speed_mask_encoding(NAMES, {"polished_cement": 1.0, "tar_road": 0.004})
    assert refused.value.terrain == "tar_road"
    multiplier, values = export.speed_mask_encoding(NAMES, {"tar_road": 0.4, "lava": 100.0})
    assert multiplier == pytest.approx(0.004) and values["tar_road"] == 100 and values["grass"] == 0


def test_nav2_bundle_zip_holds_consistent_map_and_mask():
    raster = _asymmetric_raster()
    with zipfile.ZipFile(io.BytesIO(export.nav2_bundle_zip(raster))) as zf:
        names = set(zf.namelist())
        assert {"map.png", "map.yaml", "speed_mask.png", "speed_mask.yaml", "speed_filter_info.yaml",
                "terrain.png", "terrains.yaml"} <= names
        for yaml_name in ("map.yaml", "speed_mask.yaml"):
            meta = yaml.safe_load(zf.read(yaml_name))
            assert meta["image"] in names
            assert Image.open(io.BytesIO(zf.read(meta["image"]))).size == (20, 12)
        legend = yaml.safe_load(zf.read("terrains.yaml"))
        assert [t["name"] for t in legend["terrains"]] == list(NAMES)
        assert sum(t["cells"] for t in legend["terrains"]) == int((raster.labels != NO_DATA).sum())


def _ring_ok(ring: list[list[float]]) -> None:
    assert len(ring) >= 4 and ring[0] == ring[-1]
    assert all(len(p) == 2 and all(math.isfinite(v) for v in p) for p in ring)


def _area(ring: list[list[float]]) -> float:
    pts = np.asarray(ring)
    return 0.5 * float(np.sum(pts[:-1, 0] * pts[1:, 1] - pts[1:, 0] * pts[:-1, 1]))


def _inside(polygon: list[list[list[float]]], point: tuple[float, float]) -> bool:
    exterior, *holes = polygon
    if not MplPath(exterior).contains_point(point):
        return False
    return not any(MplPath(hole).contains_point(point) for hole in holes)


def _check_geojson_covers(raster: TerrainRaster) -> dict:
    collection = json.loads(json.dumps(export.terrain_geojson(raster)))  # JSON round trip
    assert collection["type"] == "FeatureCollection"
    assert collection["rollmap_frame"]["frame_id"] == "map" and collection["rollmap_frame"]["units"] == "m"
    assert "local-metric" in collection["crs"]["properties"]["name"]
    features = collection["features"]
    for feature in features:
        assert feature["type"] == "Feature" and feature["geometry"]["type"] == "Polygon"
        exterior, *holes = feature["geometry"]["coordinates"]
        for ring in (exterior, *holes):
            _ring_ok(ring)
        assert _area(exterior) > 0 and all(_area(h) < 0 for h in holes)  # RFC 7946 right-hand rule
        area = _area(exterior) + sum(_area(h) for h in holes)
        assert area == pytest.approx(feature["properties"]["area_m2"])
        assert feature["properties"]["area_m2"] == pytest.approx(
            feature["properties"]["cell_count"] * raster.resolution_m**2
        )
    rows, cols = raster.shape
    for row in range(rows):
        for col in range(cols):
            centre = _cell_centre(raster, row, col)
            hits = [f["properties"]["terrain"] for f in features if _inside(f["geometry"]["coordinates"], centre)]
            label = int(raster.labels[row, col])
            assert hits == ([] if label == NO_DATA else [raster.terrain_names[label]]), (row, col, hits)
    return collection


def test_geojson_polygons_cover_exactly_the_mapped_cells():
    collection = _check_geojson_covers(_asymmetric_raster())
    by_terrain: dict[str, list] = {}
    for f in collection["features"]:
        by_terrain.setdefault(f["properties"]["terrain"], []).append(f)
    assert len(by_terrain["tar_road"]) == 2  # corner-touching cells stay separate polygons
    (grass,) = by_terrain["grass"]
    assert len(grass["geometry"]["coordinates"]) == 2  # the sand cell is a hole in the grass
    assert grass["properties"]["mean_cr"] == pytest.approx(0.070)


def test_geojson_covers_a_random_raster():
    rng = np.random.default_rng(11)
    labels = rng.integers(-1, 3, (24, 31))
    raster = TerrainRaster(0.5, -4.0, 0.5, NAMES[:3], labels, rng.random(labels.shape), rng.random(labels.shape))
    _check_geojson_covers(raster)


def _tile_pixel(z: int, x: int, y: int, x_m: float, y_m: float) -> tuple[int, int]:
    x0, _, _, y1 = export.tile_bounds_m(z, x, y)
    px = export.tile_size_m(z) / 256
    return int((y1 - y_m) // px), int((x_m - x0) // px)


def test_tiles_show_terrain_colours_at_their_map_points():
    raster = _asymmetric_raster()
    z = 5  # 8 m tiles, 3.125 cm per pixel
    tiles = export.tiles_covering(raster, z)
    x0, y0, x1, y1 = raster.bounds_m
    assert tiles  # every cell centre lies in exactly one of them
    decoded = {t: np.asarray(Image.open(io.BytesIO(export.render_tile(raster, z, *t)))) for t in tiles}
    for image in decoded.values():
        assert image.shape == (256, 256, 4)
    rows, cols = raster.shape
    for row in range(rows):
        for col in range(cols):
            cx, cy = _cell_centre(raster, row, col)
            (tile,) = [t for t in tiles if _in_tile(z, t, cx, cy)]
            r, c = _tile_pixel(z, *tile, cx, cy)
            rgba = decoded[tile][r, c]
            label = int(raster.labels[row, col])
            if label == NO_DATA:
                assert rgba[3] == 0
            else:
                assert tuple(rgba[:3]) == export.terrain_colour(NAMES[label])
                assert rgba[3] == export.confidence_alpha(np.array(raster.confidence[row, col]))
    # Outside the grid everything is transparent.
    far = export.render_tile(raster, z, 100, 100)
    assert np.asarray(Image.open(io.BytesIO(far)))[..., 3].max() == 0


def _in_tile(z: int, tile: tuple[int, int], x_m: float, y_m: float) -> bool:
    x0, y0, x1, y1 = export.tile_bounds_m(z, *tile)
    return x0 <= x_m < x1 and y0 < y_m <= y1


def test_cr_tile_is_monotonic_in_cr_and_rejects_bad_requests():
    labels = np.zeros((1, 4), dtype=np.int64)
    cr = np.array([[0.01, 0.04, 0.08, 0.12]])
    raster = TerrainRaster(0.0, -1.0, 1.0, ("grass",), labels, np.ones((1, 4)), cr)
    image = np.asarray(Image.open(io.BytesIO(export.render_tile(raster, 0, 0, 0, layer="cr"))))
    # z = 0: 1 px = 1 m, the row of cells lies at y in [-1, 0) = image row 0.
    from matplotlib import colormaps

    lum = [float(np.dot(image[0, col, :3], [0.2126, 0.7152, 0.0722])) for col in range(4)]
    assert lum == sorted(lum)  # viridis gets brighter with C_r
    expected = np.round(np.asarray(colormaps["viridis"](0.04 / export.CR_RANGE[1]))[:3] * 255)
    assert np.abs(image[0, 1, :3].astype(float) - expected).max() <= 3
    assert image[0, 4, 3] == 0 and image[1, 0, 3] == 0
    with pytest.raises(ValueError, match="layer"):
        export.render_tile(raster, 0, 0, 0, layer="elevation")
    with pytest.raises(ValueError, match="zoom"):
        export.render_tile(raster, 40, 0, 0)


def test_raster_rejects_inconsistent_layers():
    with pytest.raises(ValueError, match="confidence"):
        TerrainRaster(0, 0, 1.0, ("a",), np.zeros((2, 2), dtype=int), np.zeros((2, 3)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="labels must lie"):
        TerrainRaster(0, 0, 1.0, ("a",), np.full((2, 2), 3), np.zeros((2, 2)), np.zeros((2, 2)))
