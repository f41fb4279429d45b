"""Exports of the map and the runs: raster tiles, GeoJSON, a Nav2 bundle, CSV, and the paper's plots.

Map exports are rendered from one dense raster (label, confidence and C_r layers of the mapper's
grid over the whole map) that is rebuilt only after the mapper published a map update (see
`RasterCache`). Rendered tiles are kept in a bounded LRU keyed by the mapper's ``update_seq``, so
a viewer panning over the map costs one dictionary lookup per tile (answered on the event loop,
no thread hop, no query), and tiles carry an ETag for conditional requests.

Plots (Fig. 12, 15, 16-17 of the paper) are drawn with matplotlib's object API on the Agg
backend (no pyplot state), as PNG or SVG.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, Response

from schemas import keys
from schemas.map import Bbox, GridReply, MapMeta, RunStats
from services.api.deps import Link, get_link
from services.api.errors import MAPPER_ERRORS, ApiError, error_responses
from services.api.mapper_client import MapperContractError, MapperFailed, MapperRejected, MapperUnavailable
from services.api.params import bbox_param, check_robot_id, check_run_id
from services.mapper import export

log = logging.getLogger(__name__)
router = APIRouter(tags=["exports"])

MIN_REBUILD_S = 1.0
HOT_TILES = 256
TILE_CACHE_ENTRIES = 4096
PLOT_KINDS = ("box", "torque_speed")
PLOT_FORMATS = {"png": "image/png", "svg": "image/svg+xml"}
PLOT_CONTENT = {200: {"content": {media: {} for media in PLOT_FORMATS.values()}}}


_EMPTY_RASTER = export.TerrainRaster(0.0, 0.0, 1.0, (), np.zeros((0, 0), np.int64), np.zeros((0, 0)), np.zeros((0, 0)))
"""What the exports see while the mapper has no cells."""


@dataclass(frozen=True)
class MapSnapshot:
    """The whole map as one raster at mapper update ``update_seq`` (``raster`` None when empty),
    built when the API had seen ``generation`` map updates (`services.api.reply_cache.MapGeneration`)."""

    update_seq: int
    raster: export.TerrainRaster | None
    generation: int
    built_s: float
    renderer: export.TileRenderer


class RasterCache:
    """The latest `MapSnapshot` plus an LRU of tiles rendered from it.

    A snapshot is current while no map update arrived since it was built. Tiles are served from an
    out-of-date snapshot (stale-while-revalidate) while one background thread rebuilds it, for at
    most the API's ``max_stale_s``; the rebuild also re-renders the tiles viewers were asking for,
    so swapping snapshots never leaves them waiting. Rebuilds start at most every
    `MIN_REBUILD_S`, so a map updating many times a second costs a bounded share of the CPU.
    Exports (GeoJSON, Nav2) always use a current snapshot.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._build_lock = threading.Lock()
        self._snapshot: MapSnapshot | None = None
        self._tiles: OrderedDict[tuple, bytes] = OrderedDict()
        self._building = False

    def _store(self, key: tuple, png: bytes) -> None:
        with self._lock:
            self._tiles[key] = png
            self._tiles.move_to_end(key)
            while len(self._tiles) > TILE_CACHE_ENTRIES:
                self._tiles.popitem(last=False)

    def _usable(self, link: Link) -> MapSnapshot | None:
        """The snapshot if current or young enough to serve while refreshing; starts the refresh."""
        snap = self._snapshot
        if snap is None:
            return None
        if snap.generation == link.replies.generation:
            return snap
        age_s = time.monotonic() - snap.built_s
        if age_s >= MIN_REBUILD_S:
            self._refresh_in_background(link)
        return snap if age_s < link.replies.max_stale_s else None

    def cached_tile(self, link: Link, layer: str, z: int, x: int, y: int) -> tuple[int, bytes] | None:
        """Fast path on the event loop: an already rendered tile of a usable snapshot, no I/O."""
        snap = self._usable(link)
        png = None if snap is None else self._tiles.get((snap.update_seq, layer, z, x, y))
        return None if png is None else (snap.update_seq, png)

    def tile(self, link: Link, layer: str, z: int, x: int, y: int) -> tuple[int, bytes]:
        """Any tile (worker thread): renders it, rebuilding the snapshot first if none is usable."""
        snap = self._usable(link) or self.current(link)
        key = (snap.update_seq, layer, z, x, y)
        png = self._tiles.get(key)
        if png is None:
            png = snap.renderer.render(z, x, y, layer=layer)
            self._store(key, png)
        return snap.update_seq, png

    def current(self, link: Link) -> MapSnapshot:
        """A snapshot built after the last map update the API has seen (blocking rebuild if needed)."""
        with self._build_lock:
            generation = link.replies.generation  # read before querying: the snapshot is at least this new
            snap = self._snapshot
            if snap is not None and snap.generation == generation:
                return snap
            meta, _ = link.mapper.query(keys.Q_META, MapMeta)
            if snap is not None and snap.update_seq == meta.update_seq:
                fresh = MapSnapshot(snap.update_seq, snap.raster, generation, time.monotonic(), snap.renderer)
            else:
                raster = _fetch_raster(link, meta)
                renderer = export.TileRenderer(raster if raster is not None else _EMPTY_RASTER)
                fresh = MapSnapshot(meta.update_seq, raster, generation, time.monotonic(), renderer)
                if snap is not None:
                    with self._lock:
                        hot = [k[1:] for k in self._tiles if k[0] == snap.update_seq][-HOT_TILES:]
                    for layer, z, x, y in hot:
                        self._store((fresh.update_seq, layer, z, x, y), fresh.renderer.render(z, x, y, layer=layer))
            self._snapshot = fresh
            return fresh

    def _refresh_in_background(self, link: Link) -> None:
        with self._lock:
            if self._building:
                return
            self._building = True
        threading.Thread(target=self._refresh, args=(link,), name="tile-snapshot", daemon=True).start()

    def _refresh(self, link: Link) -> None:
        try:
            self.current(link)
        except (MapperUnavailable, MapperRejected, MapperFailed, MapperContractError, ApiError) as exc:
            log.warning("rebuilding the tile snapshot failed: %s", exc)
        finally:
            with self._lock:
                self._building = False


RASTER_LAYERS = ("label", "confidence", "cr_mean")
RASTER_BLOCK_CELLS = 512
"""Edge of the square blocks, in cells, that the raster is fetched in: each grid query holds at most
262,144 values whatever the map's size (one query over the whole map stopped at the mapper's
`MAX_GRID_CELLS`, a map only 256 m across at 0.25 m)."""
MAX_RASTER_CELLS = 2048 * 2048
"""Most cells the raster holds: 512 m x 512 m at 0.25 m, its three float64 layers ~100 MB of the
API's memory. A larger map gets a 409 that says so from the raster exports and tiles."""


def _block(link: Link, layer: str, r: float, ix0: int, iy0: int, width: int, height: int) -> GridReply:
    """``layer`` over cells ``ix0 .. ix0 + width - 1`` x ``iy0 .. iy0 + height - 1``; the box runs
    between cell centres, so the mapper's floor to cell indices cannot land on a neighbour."""
    box = Bbox(x0_m=(ix0 + 0.5) * r, y0_m=(iy0 + 0.5) * r, x1_m=(ix0 + width - 0.5) * r, y1_m=(iy0 + height - 0.5) * r)
    reply, _ = link.mapper.query(keys.Q_GRID, GridReply, {"bbox": bbox_param(box), "layer": layer})
    if (reply.width, reply.height, reply.resolution_m) != (width, height, r):
        raise MapperContractError(f"the mapper's {layer} grid over cells ({ix0}, {iy0}) + {width}x{height} at "
                                  f"{r} m is {reply.width}x{reply.height} at {reply.resolution_m} m")
    return reply


def _fetch_raster(link: Link, meta: MapMeta) -> export.TerrainRaster | None:
    """Label, confidence and C_r layers over the map's cells as one TerrainRaster, fetched in blocks
    of `RASTER_BLOCK_CELLS`."""
    if meta.bbox is None or meta.cell_count == 0:
        return None
    r = meta.resolution_m
    ix0, iy0 = round(meta.bbox.x0_m / r), round(meta.bbox.y0_m / r)
    width, height = round(meta.bbox.x1_m / r) - ix0, round(meta.bbox.y1_m / r) - iy0
    if width * height > MAX_RASTER_CELLS:
        raise ApiError(409, f"the map covers {width}x{height} cells, more than the {MAX_RASTER_CELLS} that "
                       "tiles and raster exports hold; ask /v1/map/grid or /v1/map/cells for a bbox", None)
    layers = {layer: np.full((height, width), np.nan) for layer in RASTER_LAYERS}
    names: tuple[str, ...] = ()
    for by in range(0, height, RASTER_BLOCK_CELLS):
        for bx in range(0, width, RASTER_BLOCK_CELLS):
            w, h = min(RASTER_BLOCK_CELLS, width - bx), min(RASTER_BLOCK_CELLS, height - by)
            for layer, values in layers.items():
                reply = _block(link, layer, r, ix0 + bx, iy0 + by, w, h)
                values[by:by + h, bx:bx + w] = np.array(reply.values, dtype=float).reshape(h, w)
                if reply.labels[:len(names)] != names[:len(reply.labels)]:
                    raise MapperContractError(f"the mapper's label lists differ: {reply.labels} and {names}")
                names = max(names, tuple(reply.labels), key=len)  # the list only grows, at its end
    labels = layers["label"]
    if np.nanmax(labels, initial=-1) >= len(names):
        raise MapperContractError("the mapper's label grid indexes past its labels list")
    return export.TerrainRaster(
        origin_x_m=ix0 * r,
        origin_y_m=iy0 * r,
        resolution_m=r,
        terrain_names=names,
        labels=np.where(np.isnan(labels), export.NO_DATA, labels).astype(np.int64),
        confidence=layers["confidence"],
        cr=layers["cr_mean"],
        frame_id=meta.frame_id,
    )


_CACHE_CREATION = threading.Lock()


def _cache(request: Request) -> RasterCache:
    """The app's one RasterCache (created on first use, from whichever thread asks first)."""
    state = request.app.state
    with _CACHE_CREATION:
        if getattr(state, "raster_cache", None) is None:
            state.raster_cache = RasterCache()
    return state.raster_cache


def _tile_response(request: Request, update_seq: int, layer: str, png: bytes) -> Response:
    etag = f'"{update_seq}-{layer}"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers=headers)
    return Response(content=png, media_type="image/png", headers=headers)


@router.get(
    "/v1/map/tiles/{z}/{x}/{y}.png",
    summary="256 px raster tile of the terrain (colour, confidence as alpha) or C_r layer",
    description="Tile scheme over the local metric map frame, as Leaflet L.CRS.Simple with 1 unit = 1 m: "
    f"tile_size_m = {export.TILE_BASE_M:g} / 2^z; tile (x, y) covers x_m in [x ts, (x+1) ts) and "
    "y_m in (-(y+1) ts, -y ts]. Unmapped pixels are transparent.",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}}, **error_responses(409, 422, *MAPPER_ERRORS)},
)
async def get_tile(
    request: Request,
    z: int,
    x: int,
    y: int,
    layer: str = Query(default="terrain", description="terrain or cr"),
) -> Response:
    if layer not in export.TILE_LAYERS:
        raise ApiError(422, f"layer '{layer}' is not one of {', '.join(export.TILE_LAYERS)}", "layer")
    if not export.MIN_TILE_ZOOM <= z <= export.MAX_TILE_ZOOM:
        raise ApiError(422, f"zoom {z} is outside [{export.MIN_TILE_ZOOM}, {export.MAX_TILE_ZOOM}]", "z")
    for name, index in (("x", x), ("y", y)):
        if not -export.TILE_INDEX_LIMIT <= index < export.TILE_INDEX_LIMIT:
            raise ApiError(422, f"tile {name} {index} is outside [-2^31, 2^31)", name)
    cache = _cache(request)
    link: Link = request.app.state.link
    hit = cache.cached_tile(link, layer, z, x, y)
    if hit is None:
        hit = await run_in_threadpool(cache.tile, link, layer, z, x, y)
    return _tile_response(request, hit[0], layer, hit[1])


@router.get("/v1/map/legend", summary="Colour of every terrain label, as used by the tiles, exports and page",
            responses=error_responses(*MAPPER_ERRORS))
def get_legend(request: Request, link: Link = Depends(get_link)) -> dict:
    meta, _ = link.mapper.query(keys.Q_META, MapMeta)
    return {
        "frame_id": meta.frame_id,
        "resolution_m": meta.resolution_m,
        "tile_base_m": export.TILE_BASE_M,
        "cr_range": list(export.CR_RANGE),
        "terrains": {name: "#%02x%02x%02x" % export.terrain_colour(name) for name in meta.labels},
        "max_bbox_area_m2": link.settings.max_bbox_area_m2,  # the page fetches cells in boxes this large
    }


@router.get(
    "/v1/map/export.geojson",
    summary="Terrain regions as GeoJSON polygons in the local metric map frame (metres, not WGS-84)",
    response_class=JSONResponse,
    responses=error_responses(409, *MAPPER_ERRORS),
)
def export_geojson(request: Request, link: Link = Depends(get_link)) -> JSONResponse:
    snap = _cache(request).current(link)
    raster = snap.raster if snap.raster is not None else _EMPTY_RASTER
    body = export.terrain_geojson(raster)
    body["rollmap_frame"]["update_seq"] = snap.update_seq
    return JSONResponse(body, media_type="application/geo+json")


def parse_speed_table(text: str | None) -> dict[str, float]:
    """``name:mps,name:mps`` -> dict; None -> the default table. Errors name the bad entry."""
    if text is None:
        return dict(export.DEFAULT_SPEED_LIMITS_MPS)
    table = {}
    for entry in filter(None, (e.strip() for e in text.split(","))):
        name, sep, value = entry.partition(":")
        try:
            speed = float(value)
        except ValueError:
            speed = math.nan
        if not sep or not name or not (math.isfinite(speed) and speed >= export.MIN_SPEED_LIMIT_MPS):
            raise ApiError(422, f"speeds entry '{entry}' is not name:metres_per_second with a speed of at least "
                           f"{export.MIN_SPEED_LIMIT_MPS:g} m/s", "speeds")
        table[name] = speed
    if not table:
        raise ApiError(422, "speeds is empty", "speeds")
    return table


def _require_map_terrains(names: Iterable[str], raster: export.TerrainRaster, field: str) -> None:
    """A 422 naming ``field`` when it names terrains the map does not have: a speed limit or a
    lethal marking for a misspelt terrain would otherwise be dropped without a word."""
    missing = sorted(set(names) - set(raster.terrain_names))
    if missing:
        raise ApiError(422, f"{field} names terrains not in the map: {', '.join(missing)} "
                       f"(the map has {', '.join(raster.terrain_names)})", field)


@router.get(
    "/v1/map/export/nav2.zip",
    summary="Nav2 map bundle: map.png/yaml (trinary), speed-filter mask png/yaml and filter info",
    description="limit_mps = mask * multiplier + base (Nav2 speed filter, type 2); see speed_filter_info.yaml.",
    response_class=Response,
    responses={200: {"content": {"application/zip": {}}}, **error_responses(409, 422, *MAPPER_ERRORS)},
)
def export_nav2(
    request: Request,
    speeds: str | None = Query(default=None, description="per-terrain speed limits 'grass:0.4,sand:0.2' (m/s)"),
    lethal: str | None = Query(default=None, description="comma-separated terrains to mark occupied"),
    link: Link = Depends(get_link),
) -> Response:
    table = parse_speed_table(speeds)
    snap = _cache(request).current(link)
    if snap.raster is None:
        raise ApiError(409, "the map has no cells yet", None)
    lethal_terrains = [t for t in (lethal or "").split(",") if t]
    _require_map_terrains(lethal_terrains, snap.raster, "lethal")
    if speeds is not None:  # the default table names the whole catalogue, whatever the map holds
        _require_map_terrains(table, snap.raster, "speeds")
    try:
        body = export.nav2_bundle_zip(snap.raster, table, lethal_terrains=lethal_terrains)
    except export.SpeedLimitError as exc:
        raise ApiError(422, f"speeds: {exc}", "speeds") from exc
    return Response(
        content=body,
        media_type="application/zip",
        headers={"Content-Disposition": f'attachment; filename="rollmap-nav2-{snap.update_seq}.zip"'},
    )


def _run_stats(link: Link, run_id: str) -> RunStats:
    check_run_id(run_id)
    try:
        stats, _ = link.mapper.query(keys.run_query_key(run_id), RunStats)
    except MapperRejected as exc:
        raise ApiError(404, exc.error, exc.field or "run_id") from exc
    return stats


STATS_CSV_COLUMNS = (
    "run_id", "label", "speed_low_mps", "speed_high_mps", "windows", "distance_m", "duration_s",
    "cr_mean", "cr_std", "cutoff_hz_mean",
    *(f"{wheel}_{field}" for wheel in ("left", "right") for field in (
        "mean_torque_nm", "std_torque_nm", "cr_mean", "eccentricity_nm_mean", "q1_nm", "median_nm",
        "q3_nm", "whisker_low_nm", "whisker_high_nm", "outlier_count", "box_samples")),
)


def stats_csv(stats: RunStats) -> str:
    """One CSV row per (terrain label, speed bin) group of a run; torques wheel side, N*m."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(STATS_CSV_COLUMNS)
    for g in stats.groups:
        row = [stats.run.run_id, g.label, g.speed_low_mps, g.speed_high_mps, g.count, g.distance_m,
               g.duration_s, g.cr_mean, g.cr_std, "" if g.cutoff_hz_mean is None else g.cutoff_hz_mean]
        for wheel in (g.left, g.right):
            b = wheel.box
            row += [wheel.mean_torque_nm, wheel.std_torque_nm, wheel.cr_mean, wheel.eccentricity_nm_mean,
                    b.q1_nm, b.median_nm, b.q3_nm, b.whisker_low_nm, b.whisker_high_nm, b.outlier_count,
                    b.sample_count]
        writer.writerow(row)
    return out.getvalue()


@router.get("/v1/runs/{run_id}/stats.csv", summary="The run's statistics per terrain and speed bin as CSV",
            response_class=Response,
            responses={200: {"content": {"text/csv": {}}}, **error_responses(404, 422, *MAPPER_ERRORS)})
def export_stats_csv(run_id: str, link: Link = Depends(get_link)) -> Response:
    body = stats_csv(_run_stats(link, run_id))
    return Response(content=body, media_type="text/csv; charset=utf-8",
                    headers={"Content-Disposition": f'attachment; filename="{run_id}-stats.csv"'})


_PLOT_LOCK = threading.Lock()


def _figure():
    from matplotlib.figure import Figure

    return Figure(figsize=(6.4, 4.0), dpi=100, layout="constrained")


def _figure_bytes(fig, fmt: str) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt)
    return buf.getvalue()


def _colour(name: str) -> str:
    return "#%02x%02x%02x" % export.terrain_colour(name)


def box_plot(stats: RunStats, fmt: str) -> bytes:
    """Fig. 15: box and whisker per terrain and speed bin, left and right wheel side by side."""
    fig = _figure()
    ax = fig.add_subplot()
    groups = sorted(stats.groups, key=lambda g: (g.label, g.speed_low_mps))
    boxes, positions, colours, ticks = [], [], [], []
    for k, g in enumerate(groups):
        for offset, wheel in ((-0.18, g.left), (0.18, g.right)):
            b = wheel.box
            boxes.append({"med": b.median_nm, "q1": b.q1_nm, "q3": b.q3_nm, "whislo": b.whisker_low_nm,
                          "whishi": b.whisker_high_nm, "fliers": []})
            positions.append(k + offset)
            colours.append(_colour(g.label))
        ticks.append(f"{g.label}\n{0.5 * (g.speed_low_mps + g.speed_high_mps):.2f} m/s")
    if boxes:
        artists = ax.bxp(boxes, positions=positions, widths=0.3, patch_artist=True, showfliers=False)
        for patch, colour in zip(artists["boxes"], colours):
            patch.set_facecolor(colour)
        ax.set_xticks(range(len(groups)), ticks, fontsize=7, rotation=30, ha="right")
    ax.set_ylabel("rolling torque (N·m, wheel side)")
    ax.set_title(f"Run {stats.run.run_id}: rolling torque per terrain (left | right wheel)", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    return _figure_bytes(fig, fmt)


def torque_speed_plot(stats: RunStats, fmt: str) -> bytes:
    """Fig. 12/14: mean rolling torque (both wheels) against speed per terrain, with a line fit."""
    fig = _figure()
    ax = fig.add_subplot()
    for label in sorted({g.label for g in stats.groups}):
        groups = sorted((g for g in stats.groups if g.label == label), key=lambda g: g.speed_low_mps)
        speed = np.array([0.5 * (g.speed_low_mps + g.speed_high_mps) for g in groups])
        torque = np.array([0.5 * (g.left.mean_torque_nm + g.right.mean_torque_nm) for g in groups])
        spread = np.array([0.5 * (g.left.std_torque_nm + g.right.std_torque_nm) for g in groups])
        ax.errorbar(speed, torque, yerr=spread, fmt="o", color=_colour(label), capsize=3, label=label)
        if len(groups) >= 2 and np.ptp(speed) > 0:
            slope, intercept = np.polyfit(speed, torque, 1, w=np.sqrt([g.count for g in groups]))
            line = np.linspace(speed.min(), speed.max(), 2)
            ax.plot(line, slope * line + intercept, color=_colour(label), lw=1,
                    label=f"{label} fit: {intercept:.3f} {slope:+.3f}·v N·m (v in m/s)")
    ax.set_xlabel("speed (m/s)")
    ax.set_ylabel("mean rolling torque (N·m, wheel side)")
    ax.set_title(f"Run {stats.run.run_id}: rolling torque vs speed", fontsize=9)
    ax.grid(alpha=0.3)
    if stats.groups:
        ax.legend(fontsize=7)
    return _figure_bytes(fig, fmt)


def spectrum_plot(robot_id: str, freq_hz: np.ndarray, psd: np.ndarray, cutoff_hz: float | None,
                  label: str, fmt: str) -> bytes:
    """Fig. 16-17: the torque's power spectrum (log-log) with the 3 dB cutoff marked."""
    fig = _figure()
    ax = fig.add_subplot()
    keep = (freq_hz > 0) & (psd > 0)
    ax.loglog(freq_hz[keep], psd[keep], color=_colour(label), lw=1.2, label=f"PSD ({label})")
    if cutoff_hz is not None and cutoff_hz > 0:
        ax.axvline(cutoff_hz, color="k", ls="--", lw=1, label=f"3 dB cutoff {cutoff_hz:.2f} Hz")
        low = psd[keep][freq_hz[keep] <= cutoff_hz]
        if low.size:
            ax.axhline(float(np.median(low)) / 2.0, color="0.5", ls=":", lw=1, label="-3 dB level")
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("torque PSD (N²·m²/Hz)")
    ax.set_title(f"Robot {robot_id}: spectrum of its latest steady window", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _figure_bytes(fig, fmt)


def _check_format(fmt: str) -> str:
    if fmt not in PLOT_FORMATS:
        raise ApiError(422, f"format '{fmt}' is not one of {', '.join(PLOT_FORMATS)}", "fmt")
    return fmt


@router.get("/v1/runs/{run_id}/plots/{kind}.{fmt}", summary="The paper's plots of a run (box, torque_speed)",
            response_class=Response, responses={**PLOT_CONTENT, **error_responses(404, 422, *MAPPER_ERRORS)})
def run_plot(run_id: str, kind: str, fmt: str, link: Link = Depends(get_link)) -> Response:
    if kind not in PLOT_KINDS:
        raise ApiError(422, f"plot '{kind}' is not one of {', '.join(PLOT_KINDS)}", "kind")
    _check_format(fmt)
    stats = _run_stats(link, run_id)
    with _PLOT_LOCK:
        body = (box_plot if kind == "box" else torque_speed_plot)(stats, fmt)
    return Response(content=body, media_type=PLOT_FORMATS[fmt])


def _latest_observation(link: Link, robot_id: str):
    check_robot_id(robot_id)
    found = link.registry.get(robot_id, time.monotonic())
    if found is None:
        raise ApiError(404, f"robot '{robot_id}' has not been seen", "robot_id")
    return found[0].observation


@router.get("/v1/robots/{robot_id}/spectrum", summary="Torque spectrum of the robot's latest observation "
            "(empty arrays until it sent one)", responses=error_responses(404, 422))
def robot_spectrum(robot_id: str, link: Link = Depends(get_link)) -> dict:
    obs = _latest_observation(link, robot_id)
    return {
        "robot_id": robot_id,
        "run_id": None if obs is None else obs.run_id,
        "label": None if obs is None else obs.label,
        "cutoff_hz": None if obs is None else obs.cutoff_hz,
        "freq_hz": [] if obs is None else list(obs.spectrum_freq_hz),
        "psd": [] if obs is None else list(obs.spectrum_psd),
    }


@router.get("/v1/robots/{robot_id}/plots/spectrum.{fmt}",
            summary="Torque spectrum of the robot's latest observation with its 3 dB cutoff",
            response_class=Response, responses={**PLOT_CONTENT, **error_responses(404, 422)})
def robot_spectrum_plot(robot_id: str, fmt: str, link: Link = Depends(get_link)) -> Response:
    _check_format(fmt)
    obs = _latest_observation(link, robot_id)
    if obs is None or not obs.spectrum_freq_hz:
        raise ApiError(404, f"robot '{robot_id}' has sent no observation with a spectrum yet", "robot_id")
    with _PLOT_LOCK:
        body = spectrum_plot(robot_id, np.asarray(obs.spectrum_freq_hz), np.asarray(obs.spectrum_psd),
                             obs.cutoff_hz, obs.label, fmt)
    return Response(content=body, media_type=PLOT_FORMATS[fmt])
