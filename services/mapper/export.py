"""Exports of the fused terrain grid: GeoJSON regions, a Nav2 map bundle, and raster tiles.

Everything here is pure: a dense grid (numpy arrays) in, bytes or JSON-ready dicts out. No Zenoh,
HTTP or disk, so the API can call it on whatever grid the mapper answered and tests can feed
synthetic grids.

Grid convention (`TerrainRaster`): cell (row j, column i) covers
``x in [origin_x_m + i*res, origin_x_m + (i+1)*res)`` and ``y in [origin_y_m + j*res, ...)`` in the
local metric frame ``frame_id`` (REP-103/105: metres, x, y right-handed, z up). Row 0 is the row with
the *smallest* y; images (Nav2, tiles) put the largest y on their top row and flip accordingly.

Tile scheme (matches Leaflet ``L.CRS.Simple`` with 1 map unit = 1 m): at zoom ``z`` a tile is
``tile_size_m = TILE_BASE_M / 2**z`` metres square and 256 px wide; tile ``(x, y)`` covers
``x_m in [x*ts, (x+1)*ts)`` and ``y_m in (-(y+1)*ts, -y*ts]``, i.e. the tile row index grows
southwards (towards -y), as Leaflet's pixel y does. Indices may be negative.
"""

from __future__ import annotations

import colorsys
import hashlib
import io
import math
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from PIL import Image

NO_DATA = -1
TILE_SIZE_PX = 256
TILE_BASE_M = 256.0
MIN_TILE_ZOOM = 0
MAX_TILE_ZOOM = 12
TILE_LAYERS = ("terrain", "cr")
CR_RANGE = (0.0, 0.15)

# Catalogue terrains get fixed, distinguishable colours (sRGB); other names get a stable hashed hue.
TERRAIN_COLOURS: dict[str, tuple[int, int, int]] = {
    "polished_cement": (144, 202, 249),
    "tar_road": (69, 71, 84),
    "rubber_carpet": (198, 40, 40),
    "gravel": (161, 124, 88),
    "grass": (76, 160, 44),
    "sand": (240, 200, 110),
    "unknown": (158, 158, 158),
}

# Default per-terrain speed limits for the Nav2 speed-filter mask, m/s: slower where rolling
# resistance is high and traction poor. Callers (the API) may pass their own table.
DEFAULT_SPEED_LIMITS_MPS: dict[str, float] = {
    "polished_cement": 1.0,
    "tar_road": 1.0,
    "rubber_carpet": 0.6,
    "gravel": 0.5,
    "grass": 0.4,
    "sand": 0.2,
}

# Nav2 trinary occupancy encoding (negate = 0): occ = (255 - pixel) / 255;
# occ > occupied_thresh -> occupied, occ < free_thresh -> free, otherwise unknown.
NAV2_FREE_PIXEL = 254
NAV2_UNKNOWN_PIXEL = 205
NAV2_OCCUPIED_PIXEL = 0
NAV2_OCCUPIED_THRESH = 0.65
NAV2_FREE_THRESH = 0.1


@dataclass(frozen=True)
class TerrainRaster:
    """A dense terrain grid in the local metric frame (see the module docstring for the axes).

    ``labels`` holds indices into ``terrain_names`` (``NO_DATA`` = -1 where nothing was observed),
    ``confidence`` the probability of the winning label in [0, 1] and ``cr`` the fused rolling
    resistance coefficient (dimensionless); both NaN where there is no data.
    """

    origin_x_m: float
    origin_y_m: float
    resolution_m: float
    terrain_names: tuple[str, ...]
    labels: np.ndarray
    confidence: np.ndarray
    cr: np.ndarray
    frame_id: str = "map"

    def __post_init__(self) -> None:
        if not self.resolution_m > 0:
            raise ValueError(f"resolution_m must be > 0, got {self.resolution_m}")
        labels = np.asarray(self.labels)
        if labels.ndim != 2:
            raise ValueError(f"labels must be 2-D (rows, cols), got shape {labels.shape}")
        if not np.issubdtype(labels.dtype, np.integer):
            raise ValueError(f"labels must be integers, got dtype {labels.dtype}")
        for name in ("confidence", "cr"):
            shape = np.shape(getattr(self, name))
            if shape != labels.shape:
                raise ValueError(f"{name} has shape {shape}, labels {labels.shape}")
        if labels.size and (labels.min() < NO_DATA or labels.max() >= len(self.terrain_names)):
            raise ValueError(
                f"labels must lie in [-1, {len(self.terrain_names) - 1}], "
                f"got [{labels.min()}, {labels.max()}]"
            )

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(np.shape(self.labels))  # type: ignore[return-value]

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, y_min, x_max, y_max) of the whole grid, metres."""
        rows, cols = self.shape
        return (
            self.origin_x_m,
            self.origin_y_m,
            self.origin_x_m + cols * self.resolution_m,
            self.origin_y_m + rows * self.resolution_m,
        )


def terrain_colour(name: str) -> tuple[int, int, int]:
    """sRGB colour of a terrain: fixed for the catalogue, a stable hashed hue for anything else."""
    if name in TERRAIN_COLOURS:
        return TERRAIN_COLOURS[name]
    hue = int.from_bytes(hashlib.sha1(name.encode()).digest()[:2], "big") / 65536.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.65, 0.85)
    return (round(r * 255), round(g * 255), round(b * 255))


def confidence_alpha(confidence: np.ndarray) -> np.ndarray:
    """Alpha channel (uint8) showing confidence: 64 at confidence 0 up to 255 at 1 (never invisible)."""
    conf = np.clip(np.nan_to_num(confidence, nan=0.0), 0.0, 1.0)
    return np.round(64.0 + 191.0 * conf).astype(np.uint8)


def _terrain_rgba(raster: TerrainRaster, labels: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """RGBA pixels for sampled labels/confidence; NO_DATA pixels fully transparent."""
    palette = np.zeros((len(raster.terrain_names) + 1, 4), dtype=np.uint8)
    for k, name in enumerate(raster.terrain_names):
        palette[k] = (*terrain_colour(name), 255)
    rgba = palette[labels]  # NO_DATA (-1) picks the last, all-zero row
    rgba[..., 3] = np.where(labels == NO_DATA, 0, confidence_alpha(confidence))
    return rgba


_CR_LUT: np.ndarray | None = None


def _cr_rgba(cr: np.ndarray) -> np.ndarray:
    """RGBA pixels of C_r through viridis over CR_RANGE; NaN fully transparent."""
    global _CR_LUT
    if _CR_LUT is None:
        from matplotlib import colormaps

        _CR_LUT = np.round(colormaps["viridis"](np.linspace(0.0, 1.0, 256)) * 255).astype(np.uint8)
    lo, hi = CR_RANGE
    valid = np.isfinite(cr)
    idx = np.clip(np.round((np.nan_to_num(cr, nan=lo) - lo) / (hi - lo) * 255), 0, 255).astype(np.intp)
    rgba = _CR_LUT[idx]
    rgba[..., 3] = np.where(valid, 255, 0)
    return rgba


def _png_bytes(pixels: np.ndarray, mode: str, *, compress_level: int = 6) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(pixels), mode).save(buf, "PNG", compress_level=compress_level)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# GeoJSON: same-label cells merged into polygons by tracing the label raster's region boundaries.

# Unit steps in vertex space and their order for choosing the next edge at a vertex where two
# boundary edges leave (a diagonal "saddle"): prefer the left turn so that cells touching only at a
# corner stay separate polygons (4-connectivity, the same as the component labelling).
_STEPS = ((1, 0), (0, 1), (-1, 0), (0, -1))


def _trace_rings(mask: np.ndarray) -> list[list[tuple[int, int]]]:
    """Closed rings (vertex (col, row) integer corners) around the True cells of ``mask``.

    Boundary edges are directed with the region on their left, so exterior rings come out
    counter-clockwise and holes clockwise (RFC 7946's right-hand rule in a y-up frame).
    """
    padded = np.pad(mask, 1)
    inner = padded[1:-1, 1:-1]
    rows, cols = np.nonzero(inner & ~padded[:-2, 1:-1])  # no region cell below: bottom edge
    edges = [((c, r), (1, 0)) for r, c in zip(rows.tolist(), cols.tolist())]
    rows, cols = np.nonzero(inner & ~padded[1:-1, 2:])  # none to the right: right edge, going up
    edges += [((c + 1, r), (0, 1)) for r, c in zip(rows.tolist(), cols.tolist())]
    rows, cols = np.nonzero(inner & ~padded[2:, 1:-1])  # none above: top edge, going -x
    edges += [((c + 1, r + 1), (-1, 0)) for r, c in zip(rows.tolist(), cols.tolist())]
    rows, cols = np.nonzero(inner & ~padded[1:-1, :-2])  # none to the left: left edge, going down
    edges += [((c, r + 1), (0, -1)) for r, c in zip(rows.tolist(), cols.tolist())]

    outgoing: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for start, step in edges:
        outgoing.setdefault(start, []).append(step)

    # The left-turn rule pairs every incoming edge with exactly one outgoing edge (at a saddle each
    # of the two diagonal cells keeps its own pair), so following it from any edge returns to it.
    rings = []
    used: set[tuple[tuple[int, int], tuple[int, int]]] = set()
    for first in edges:
        if first in used:
            continue
        ring = [first[0]]
        vertex, step = first
        while True:
            used.add((vertex, step))
            vertex = (vertex[0] + step[0], vertex[1] + step[1])
            steps = outgoing[vertex]
            if len(steps) == 1:
                step = steps[0]
            else:
                h = _STEPS.index(step)
                preference = (_STEPS[(h + 1) % 4], step, _STEPS[(h - 1) % 4])
                step = min(steps, key=preference.index)
            if (vertex, step) == first:
                break
            ring.append(vertex)
        ring.append(first[0])
        rings.append(_drop_collinear(ring))
    return rings


def _drop_collinear(ring: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Remove vertices in the middle of straight runs; the ring stays closed (first == last)."""
    pts = ring[:-1]
    n = len(pts)
    kept = []
    for k in range(n):
        (ax, ay), (bx, by), (cx, cy) = pts[k - 1], pts[k], pts[(k + 1) % n]
        if (bx - ax) * (cy - by) - (by - ay) * (cx - bx) != 0:
            kept.append(pts[k])
    kept.append(kept[0])
    return kept


def _signed_area(ring: Sequence[tuple[float, float]]) -> float:
    """Shoelace area, positive for counter-clockwise rings."""
    return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(ring[:-1], ring[1:]))


def terrain_geojson(raster: TerrainRaster) -> dict:
    """GeoJSON FeatureCollection: one Polygon per 4-connected region of same-label cells.

    Coordinates are metres in the local metric frame ``raster.frame_id``, *not* WGS-84 as RFC 7946
    assumes; the collection says so in a (2008-style) ``crs`` member and in ``rollmap_frame``.
    Exterior rings are counter-clockwise, holes clockwise. Each feature's properties give the
    terrain, its cell count and area, and the mean confidence and C_r over its cells.
    """
    from scipy import ndimage

    labels = np.asarray(raster.labels)
    confidence = np.asarray(raster.confidence, dtype=float)
    cr = np.asarray(raster.cr, dtype=float)
    res = raster.resolution_m
    features = []
    for k, name in enumerate(raster.terrain_names):
        components, count = ndimage.label(labels == k)
        for comp_id, slc in enumerate(ndimage.find_objects(components), start=1):
            if slc is None:
                continue
            mask = components[slc] == comp_id
            row0, col0 = slc[0].start, slc[1].start
            rings = [
                [
                    (raster.origin_x_m + (col0 + c) * res, raster.origin_y_m + (row0 + r) * res)
                    for c, r in ring
                ]
                for ring in _trace_rings(mask)
            ]
            rings.sort(key=_signed_area, reverse=True)  # the one exterior (area > 0) first
            n_cells = int(mask.sum())
            conf = confidence[slc][mask]
            crs = cr[slc][mask]
            features.append(
                {
                    "type": "Feature",
                    "id": f"{name}-{comp_id}",
                    "geometry": {"type": "Polygon", "coordinates": [[list(p) for p in g] for g in rings]},
                    "properties": {
                        "terrain": name,
                        "cell_count": n_cells,
                        "area_m2": n_cells * res * res,
                        "mean_confidence": _finite_mean(conf),
                        "mean_cr": _finite_mean(crs),
                        "colour": "#%02x%02x%02x" % terrain_colour(name),
                    },
                }
            )
    x0, y0, x1, y1 = raster.bounds_m
    return {
        "type": "FeatureCollection",
        "crs": {"type": "name", "properties": {"name": f"rollmap:local-metric:{raster.frame_id}"}},
        "rollmap_frame": {
            "frame_id": raster.frame_id,
            "units": "m",
            "axes": "x, y of the local metric frame (REP-103/105), y up; not longitude/latitude",
            "resolution_m": res,
        },
        "bbox": [x0, y0, x1, y1],
        "features": features,
    }


def _finite_mean(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


# ---------------------------------------------------------------------------------------------
# Nav2: occupancy map (PNG + YAML) and a speed-filter mask (PNG + YAML + filter info).


@dataclass(frozen=True)
class Nav2Image:
    """A Nav2 map_server map: an 8-bit grayscale PNG and the YAML that describes it."""

    png: bytes
    yaml_text: str


def _nav2_map_fields(raster: TerrainRaster, image_name: str, mode: str, occupied: float, free: float) -> dict:
    """map_server's YAML keys: ``origin`` is the map-frame pose of the image's lower-left corner."""
    return {
        "image": image_name,
        "mode": mode,
        "resolution": float(raster.resolution_m),
        "origin": [float(raster.origin_x_m), float(raster.origin_y_m), 0.0],
        "negate": 0,
        "occupied_thresh": occupied,
        "free_thresh": free,
    }


def _yaml_text(fields: Mapping[str, object], comment: str) -> str:
    import yaml

    head = "".join(f"# {line}\n" for line in comment.splitlines())
    return head + yaml.safe_dump(dict(fields), sort_keys=False, default_flow_style=None)


def nav2_occupancy_map(
    raster: TerrainRaster, *, image_name: str = "map.png", lethal_terrains: Sequence[str] = ()
) -> Nav2Image:
    """The terrain map as a Nav2 trinary map: mapped cells free, unmapped unknown.

    Terrains listed in ``lethal_terrains`` become occupied. ``origin`` is the map-frame pose of the
    image's lower-left pixel corner; image row 0 (top) is the grid's largest-y row.
    """
    unknown = sorted(set(lethal_terrains) - set(raster.terrain_names))
    if unknown:
        raise ValueError(f"lethal_terrains not in the map's terrains: {unknown}")
    labels = np.asarray(raster.labels)
    pixels = np.where(labels == NO_DATA, NAV2_UNKNOWN_PIXEL, NAV2_FREE_PIXEL).astype(np.uint8)
    for name in lethal_terrains:
        pixels[labels == raster.terrain_names.index(name)] = NAV2_OCCUPIED_PIXEL
    fields = _nav2_map_fields(raster, image_name, "trinary", NAV2_OCCUPIED_THRESH, NAV2_FREE_THRESH)
    comment = (
        f"rollmap terrain map, frame '{raster.frame_id}'. Free = mapped terrain, unknown = unmapped"
        + (f", occupied = {', '.join(lethal_terrains)}." if lethal_terrains else ".")
    )
    return Nav2Image(_png_bytes(pixels[::-1], "L"), _yaml_text(fields, comment))


MIN_SPEED_LIMIT_MPS = 1e-3
"""Slowest speed limit a Nav2 speed filter is given, m/s (1 mm/s, standing still for a robot)."""
NAV2_MASK_MAX = 100
"""Nav2 speed-filter mask values run 1..100 (0: no limit); the fastest limited terrain gets 100."""


class SpeedLimitError(ValueError):
    """A speed limit the Nav2 mask cannot encode without loosening it; ``terrain`` names the entry."""

    def __init__(self, message: str, terrain: str):
        super().__init__(message)
        self.terrain = terrain


def _largest_mask_within(limit_mps: float, multiplier: float) -> int:
    """The largest mask m <= NAV2_MASK_MAX with m * multiplier <= limit_mps in floating point (as
    Nav2 computes it): a limit is rounded down, never up."""
    mask = min(NAV2_MASK_MAX, math.floor(limit_mps / multiplier))
    while mask < NAV2_MASK_MAX and (mask + 1) * multiplier <= limit_mps:
        mask += 1
    while mask > 0 and mask * multiplier > limit_mps:
        mask -= 1
    return mask


def speed_mask_encoding(terrain_names: Sequence[str], speed_limits_mps: Mapping[str, float]
                        ) -> tuple[float, dict[str, int]]:
    """The Nav2 speed-filter multiplier (m/s per mask unit) and the mask value of every terrain.

    The multiplier puts the fastest limit among ``terrain_names`` at mask 100; table entries for
    terrains the map does not have do not count (a fast one would only coarsen every real limit).
    Each limited terrain gets the largest mask whose ``mask * multiplier`` is at most its limit, so
    the limit Nav2 applies is never above the one asked for. A limit below the multiplier would need
    mask 0, which Nav2 reads as no limit at all: `SpeedLimitError`, rather than raising it to the
    multiplier. Terrains not in the table get 0 (no limit).
    """
    bad = {k: v for k, v in speed_limits_mps.items() if not (math.isfinite(v) and v >= MIN_SPEED_LIMIT_MPS)}
    if bad:
        raise ValueError(f"speed limits must be finite and at least {MIN_SPEED_LIMIT_MPS:g} m/s: {bad}")
    limited = {name: speed_limits_mps[name] for name in terrain_names if name in speed_limits_mps}
    fastest = max(limited.values(), default=1.0)  # nothing limited: any positive multiplier will do
    multiplier = fastest / NAV2_MASK_MAX
    while NAV2_MASK_MAX * multiplier > fastest:  # fastest / 100 rounded up: step down to one ulp below
        multiplier = math.nextafter(multiplier, 0.0)
    values = dict.fromkeys(terrain_names, 0)
    for name, limit in limited.items():
        values[name] = _largest_mask_within(limit, multiplier)
        if values[name] == 0:
            raise SpeedLimitError(
                f"speed limit {limit:g} m/s for '{name}' is below {multiplier:.6g} m/s, the smallest the Nav2 "
                f"mask can hold while the fastest limit is {fastest:g} m/s (mask 1..{NAV2_MASK_MAX} x fastest / "
                f"{NAV2_MASK_MAX}; 0 would mean no limit)", name)
    return multiplier, values


def nav2_speed_mask(
    raster: TerrainRaster, speed_limits_mps: Mapping[str, float], *, image_name: str = "speed_mask.png"
) -> tuple[Nav2Image, str]:
    """A Nav2 speed-filter mask from a per-terrain speed table, plus its CostmapFilterInfo YAML.

    Nav2's speed filter (type 2, absolute) computes ``limit_mps = mask * multiplier + base`` for
    mask values 1..100 and applies no limit where the mask is 0 or unknown. Here ``base = 0`` and
    ``multiplier`` about the fastest of the map's limits / 100, and terrain t gets the largest mask with
    ``mask * multiplier <= speed_t`` (`speed_mask_encoding`); unmapped cells and terrains missing
    from the table get 0 (no limit). The mask is a ``scale``
    mode map (free_thresh 0, occupied_thresh 1): pixel ``p = round(255 * (1 - mask / 100))``.
    """
    multiplier, values = speed_mask_encoding(raster.terrain_names, speed_limits_mps)
    mask = np.array([values[name] for name in raster.terrain_names] + [0], dtype=np.int64)[np.asarray(raster.labels)]
    pixels = np.round(255.0 * (1.0 - mask / 100.0)).astype(np.uint8)
    fields = _nav2_map_fields(raster, image_name, "scale", 1.0, 0.0)
    table = ", ".join(f"{k} {v:g} m/s" for k, v in sorted(speed_limits_mps.items()))
    comment = f"rollmap speed-filter mask: limit_mps = mask * {multiplier:g} + 0 ({table})"
    info = {
        "costmap_filter_info_server": {
            "ros__parameters": {
                "type": 2,
                "filter_info_topic": "/costmap_filter_info",
                "mask_topic": "/speed_filter_mask",
                "base": 0.0,
                "multiplier": multiplier,
            }
        }
    }
    info_text = _yaml_text(info, "Nav2 CostmapFilterInfo for the speed mask (type 2 = absolute m/s)")
    return Nav2Image(_png_bytes(pixels[::-1], "L"), _yaml_text(fields, comment)), info_text


def nav2_bundle_zip(
    raster: TerrainRaster,
    speed_limits_mps: Mapping[str, float] = DEFAULT_SPEED_LIMITS_MPS,
    *,
    lethal_terrains: Sequence[str] = (),
) -> bytes:
    """A zip with ``map.png``/``map.yaml``, ``speed_mask.png``/``speed_mask.yaml``,
    ``speed_filter_info.yaml``, a colour ``terrain.png`` (same geometry) and ``terrains.yaml``."""
    occupancy = nav2_occupancy_map(raster, lethal_terrains=lethal_terrains)
    mask, info = nav2_speed_mask(raster, speed_limits_mps)
    labels = np.asarray(raster.labels)
    colour = _terrain_rgba(raster, labels, np.asarray(raster.confidence, dtype=float))[::-1]
    _, mask_values = speed_mask_encoding(raster.terrain_names, speed_limits_mps)
    legend = {
        "frame_id": raster.frame_id,
        "terrains": [
            {
                "name": name,
                "colour": "#%02x%02x%02x" % terrain_colour(name),
                "cells": int((labels == k).sum()),
                "speed_limit_mps": speed_limits_mps.get(name),
                "speed_mask_value": mask_values[name],
            }
            for k, name in enumerate(raster.terrain_names)
        ],
    }
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("map.png", occupancy.png)
        zf.writestr("map.yaml", occupancy.yaml_text)
        zf.writestr("speed_mask.png", mask.png)
        zf.writestr("speed_mask.yaml", mask.yaml_text)
        zf.writestr("speed_filter_info.yaml", info)
        zf.writestr("terrain.png", _png_bytes(colour, "RGBA"))
        zf.writestr("terrains.yaml", _yaml_text(legend, "Terrain legend of terrain.png and the mask"))
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# Raster tiles.


TILE_INDEX_LIMIT = 2**31
"""Tile indices lie in [-2^31, 2^31): at every zoom that reaches past any map coordinate (a path point
and its map-to-odom offset are each within 1e7 m), and the tile's bounds stay exact floats."""


def tile_size_m(z: int) -> float:
    """Edge length of a tile at zoom ``z``, metres (``TILE_BASE_M / 2**z``)."""
    return TILE_BASE_M / (2.0**z)


def tile_bounds_m(z: int, x: int, y: int) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) in metres covered by tile (z, x, y) of the module's scheme."""
    ts = tile_size_m(z)
    return (x * ts, -(y + 1) * ts, (x + 1) * ts, -y * ts)


def tiles_covering(raster: TerrainRaster, z: int) -> list[tuple[int, int]]:
    """(x, y) indices of the zoom-``z`` tiles that overlap the raster's extent."""
    ts = tile_size_m(z)
    x0, y0, x1, y1 = raster.bounds_m
    return [
        (tx, ty)
        for ty in range(math.floor(-y1 / ts), math.ceil(-y0 / ts))
        for tx in range(math.floor(x0 / ts), math.ceil(x1 / ts))
    ]


class TileRenderer:
    """Renders tiles of one raster: each layer is coloured once for the whole grid (RGBA per cell),
    so a tile is one nearest-cell gather from that image plus the PNG encoding."""

    def __init__(self, raster: TerrainRaster):
        self.raster = raster
        self._layers: dict[str, np.ndarray] = {}

    def _layer_rgba(self, layer: str) -> np.ndarray:
        rgba = self._layers.get(layer)
        if rgba is None:
            r = self.raster
            if layer == "terrain":
                rgba = _terrain_rgba(r, np.asarray(r.labels), np.asarray(r.confidence, dtype=float))
            else:
                rgba = _cr_rgba(np.where(np.asarray(r.labels) == NO_DATA, np.nan, np.asarray(r.cr, dtype=float)))
            self._layers[layer] = rgba
        return rgba

    def render(self, z: int, x: int, y: int, *, layer: str = "terrain") -> bytes:
        """A 256 px RGBA PNG of one tile: terrain colours with confidence as alpha, or C_r (viridis
        over ``CR_RANGE``); unmapped pixels are transparent. Nearest-cell sampling at pixel centres."""
        if layer not in TILE_LAYERS:
            raise ValueError(f"layer must be one of {TILE_LAYERS}, got {layer!r}")
        if not MIN_TILE_ZOOM <= z <= MAX_TILE_ZOOM:
            raise ValueError(f"zoom must lie in [{MIN_TILE_ZOOM}, {MAX_TILE_ZOOM}], got {z}")
        r = self.raster
        x_min, _, _, y_max = tile_bounds_m(z, x, y)
        px_m = tile_size_m(z) / TILE_SIZE_PX
        centres = (np.arange(TILE_SIZE_PX) + 0.5) * px_m
        cols = np.floor((x_min + centres - r.origin_x_m) / r.resolution_m).astype(np.int64)
        rows = np.floor((y_max - centres - r.origin_y_m) / r.resolution_m).astype(np.int64)
        n_rows, n_cols = r.shape
        col_ok = (cols >= 0) & (cols < n_cols)
        row_ok = (rows >= 0) & (rows < n_rows)
        if not (col_ok.any() and row_ok.any()):
            return _transparent_tile()
        rgba = self._layer_rgba(layer)[np.clip(rows, 0, n_rows - 1)[:, None], np.clip(cols, 0, n_cols - 1)[None, :]]
        rgba[~(row_ok[:, None] & col_ok[None, :])] = 0
        return _png_bytes(rgba, "RGBA", compress_level=1)


_TRANSPARENT_TILE: bytes | None = None


def _transparent_tile() -> bytes:
    global _TRANSPARENT_TILE
    if _TRANSPARENT_TILE is None:
        _TRANSPARENT_TILE = _png_bytes(np.zeros((TILE_SIZE_PX, TILE_SIZE_PX, 4), dtype=np.uint8), "RGBA")
    return _TRANSPARENT_TILE


def render_tile(raster: TerrainRaster, z: int, x: int, y: int, *, layer: str = "terrain") -> bytes:
    """One tile of ``raster`` (see `TileRenderer.render`); reuse a TileRenderer for many tiles."""
    return TileRenderer(raster).render(z, x, y, layer=layer)
