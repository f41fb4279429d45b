"""``GET /metrics``: Prometheus text for the API and, through it, the mapper and the fleet.

What one scrape of the API shows:
- the API process's own `services.metrics.REGISTRY`: request latency per route
  (``rollmap_api_request_seconds``, recorded by `RequestMetrics`), WebSocket viewers;
- the fleet as the API sees it: robots known/online (liveliness), messages it refused;
- the mapper's own registry, passed through from ``rollmap/map/q/metrics`` (rejects by reason,
  observations applied, queue depth, batch latency: the ``rollmap_mapper_*`` it counts itself);
- figures derived from the mapper's ``rollmap/map/q/stats`` reply that its registry does not
  hold: ``rollmap_mapper_up``, the map's cells, tiles, update sequence and persisted observation
  total, observations/s, and per robot the seconds since its last applied observation (the
  ingest lag as seen from outside; robots' clocks are not comparable to the mapper's).

Services without HTTP (robots, router) serve their registry with
`services.metrics.start_metrics_server` on a ``--metrics-port`` of their own.
"""

from __future__ import annotations

import collections
import threading
import time

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse

from schemas import keys
from schemas.map import FleetStats
from services.api.deps import Link, get_link
from services.api.mapper_client import MapperContractError, MapperFailed, MapperRejected, MapperUnavailable
from services.metrics import PROMETHEUS_CONTENT_TYPE, REGISTRY

router = APIRouter(tags=["metrics"])

RATE_WINDOW_S = 60.0

REQUEST_SECONDS = REGISTRY.histogram("rollmap_api_request_seconds", "HTTP request latency by route, seconds")


class RequestMetrics:
    """Pure ASGI middleware timing every HTTP request by route template, method and status class.

    Route templates (``/v1/map/tiles/{z}/{x}/{y}.png``), not raw paths, keep the label set bounded.
    """

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def send_and_record(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            route = scope.get("route")
            REQUEST_SECONDS.observe(
                time.perf_counter() - start,
                route=getattr(route, "path", "unmatched"),
                method=scope.get("method", ""),
                status=f"{status['code'] // 100}xx",
            )


class _RateWindow:
    """Observations/s from the mapper's cumulative count, over the scrapes of the last minute."""

    def __init__(self) -> None:
        self._points: collections.deque[tuple[float, int]] = collections.deque()
        self._lock = threading.Lock()

    def rate(self, now_s: float, applied: int) -> float:
        with self._lock:
            points = self._points
            if points and applied < points[-1][1]:
                points.clear()  # the mapper restarted with a smaller count
            points.append((now_s, applied))
            while len(points) > 2 and now_s - points[1][0] >= RATE_WINDOW_S:
                points.popleft()
            t0, n0 = points[0]
            return (applied - n0) / (now_s - t0) if now_s > t0 else 0.0


_RATES = _RateWindow()


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _gauge(lines: list[str], name: str, help_text: str, samples: list[tuple[dict[str, str], float]],
           kind: str = "gauge") -> None:
    lines += [f"# HELP {name} {help_text}", f"# TYPE {name} {kind}"]
    for labels, value in samples:
        body = ",".join(f'{k}="{_escape(v)}"' for k, v in sorted(labels.items()))
        lines.append(f"{name}{{{body}}} {value!r}" if body else f"{name} {value!r}")


def fleet_lines(link: Link, viewers: int) -> tuple[list[str], bool]:
    """Gauges computed at scrape time from the API's fleet registry and the mapper's stats, and
    whether the mapper answered."""
    now_mono = time.monotonic()
    snapshot = link.registry.snapshot(now_mono)
    lines: list[str] = []
    _gauge(lines, "rollmap_api_robots_known", "Robots seen since the API started", [({}, float(len(snapshot)))])
    _gauge(lines, "rollmap_api_robots_online", "Robots whose liveliness token is declared (debounced)",
           [({}, float(sum(online for _, online in snapshot)))])
    _gauge(lines, "rollmap_api_fleet_messages_rejected_total", "Robot messages the API could not decode",
           [({}, float(link.registry.rejected))], kind="counter")
    _gauge(lines, "rollmap_api_stream_viewers", "Connected /v1/stream WebSockets", [({}, float(viewers))])
    try:
        stats, _ = link.mapper.query(keys.Q_STATS, FleetStats)
    except (MapperUnavailable, MapperRejected, MapperFailed, MapperContractError):
        _gauge(lines, "rollmap_mapper_up", "1 when the mapper answered its stats query", [({}, 0.0)])
        return lines, False
    now_unix = time.time()
    _gauge(lines, "rollmap_mapper_up", "1 when the mapper answered its stats query", [({}, 1.0)])
    _gauge(lines, "rollmap_mapper_uptime_seconds", "Seconds since the mapper started", [({}, stats.uptime_s)])
    _gauge(lines, "rollmap_map_observations_total", "Observations fused into the map (persisted)",
           [({}, float(stats.observations_applied))], kind="counter")
    _gauge(lines, "rollmap_map_observations_per_second",
           f"Observations applied per second over the last {RATE_WINDOW_S:g} s of scrapes",
           [({}, _RATES.rate(now_mono, stats.observations_applied))])
    _gauge(lines, "rollmap_map_cells", "Cells in the map", [({}, float(stats.cell_count))])
    _gauge(lines, "rollmap_map_tiles", "Storage tiles in the map", [({}, float(stats.tile_count))])
    _gauge(lines, "rollmap_map_update_seq", "Sequence number of the last map update", [({}, float(stats.update_seq))])
    _gauge(lines, "rollmap_map_robot_seconds_since_applied",
           "Per robot: seconds since the mapper last applied one of its observations",
           [({"robot_id": r.robot_id}, max(0.0, now_unix - r.last_applied_unix_s))
            for r in stats.robots if r.last_applied_unix_s is not None])
    return lines, True


def mapper_registry_text(link: Link) -> str:
    """The mapper's own registry rendering, or "" when it does not answer ``rollmap/map/q/metrics``."""
    try:
        return link.mapper.query_raw(keys.Q_METRICS).decode("utf-8", "replace")
    except (MapperUnavailable, MapperRejected, MapperFailed):
        return ""


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus text exposition 0.0.4")
def metrics(request: Request, link: Link = Depends(get_link)) -> PlainTextResponse:
    hub = getattr(request.app.state, "stream_hub", None)
    viewers = 0 if hub is None else hub.viewers
    lines, mapper_up = fleet_lines(link, viewers)
    parts = [REGISTRY.render(), "\n".join(lines) + "\n", mapper_registry_text(link) if mapper_up else ""]
    return PlainTextResponse("".join(p for p in parts if p), media_type=PROMETHEUS_CONTENT_TYPE)
