"""Latency of ``GET /v1/map/cells`` over a 64 m x 64 m region under 32 concurrent clients.

Runs the real parts on 127.0.0.1: a router, a mapper (SQLite in a temporary directory) and the
API, each its own process, plus a trivial FastAPI endpoint served by uvicorn the same way (the
baseline, measured in the same run by the same clients). The map is what a fleet leaves behind:
lawnmower lanes ``--lane-spacing`` apart across the region, split into 2 m windows of synthetic
observations over four terrain quadrants, published through a real Zenoh session and fused by
the mapper. While the clients run, the map keeps changing (``--updates-per-s`` new observations
per second), so cached replies are really invalidated and refilled as they would be live.

Each client sends its requests back to back over one keep-alive connection. The last line printed
is one JSON object: ``p50_ms``, ``p99_ms`` (target <= 25), ``trivial_p99_ms``,
``ratio_vs_trivial`` (p99 over the trivial endpoint's p99), the cells and bytes per reply, and
``stale_fraction``: the share of replies the API served from its cache while a newer map update
was already known (see ``services/api/reply_cache.py``), and ``tile_p50_ms``/``tile_p99_ms``
(target <= 25) of the raster tiles covering the region, under the same clients and updates;
``cpu_steal_pct_cells``/``_trivial``: the CPU the hypervisor took while each was timed (`cpu_steal`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

REGION_M = 64.0
WINDOW_M = 2.0
QUADRANT_TERRAINS = (("tar_road", 0.020), ("polished_cement", 0.012), ("grass", 0.070), ("gravel", 0.045))


def trivial_app():
    from fastapi import FastAPI

    app = FastAPI()

    @app.get("/trivial")
    async def trivial() -> dict[str, bool]:
        return {"ok": True}

    return app


def serve_trivial(port: int) -> None:
    import uvicorn

    uvicorn.run(trivial_app(), host="127.0.0.1", port=port, log_level="warning", access_log=False)


def lane_observations(lane_spacing_m: float, t0_s: float = 0.0):
    """Observations along lanes across the region, one robot per lane, 2 m windows."""
    from services.mapper.synthetic import synthetic_observation

    n_lanes = int(REGION_M // lane_spacing_m)
    per_lane = int(REGION_M // WINDOW_M)
    for lane in range(n_lanes):
        y = (lane + 0.5) * lane_spacing_m
        for k in range(per_lane):
            x0, x1 = k * WINDOW_M + 0.01, (k + 1) * WINDOW_M - 0.01
            quadrant = (2 if y >= REGION_M / 2 else 0) + (1 if x0 >= REGION_M / 2 else 0)
            label, cr = QUADRANT_TERRAINS[quadrant]
            yield synthetic_observation(
                f"b{lane}", "bench", k, [(x0, y), (x1, y)], label=label, cr=cr,
                probabilities={label: 0.9, "unknown": 0.1}, t_start_s=t0_s + k * 4.0, duration_s=4.0,
            )


def keep_updating(session, stop: threading.Event, per_s: float) -> None:
    """New observations on the existing lanes at ``per_s``, so the map changes during the run."""
    import zenoh

    from schemas import keys
    from services.mapper.synthetic import synthetic_observation

    seq = 10_000
    while not stop.wait(1.0 / per_s):
        x = (seq * 7.3) % (REGION_M - WINDOW_M)
        obs = synthetic_observation("bupd", "bench", seq, [(x, 1.0), (x + WINDOW_M, 1.0)],
                                    label="tar_road", cr=0.020, t_start_s=seq * 4.0, duration_s=4.0)
        session.put(keys.robot_key("bupd", "observation"), obs.to_json_bytes(),
                    congestion_control=zenoh.CongestionControl.BLOCK)
        seq += 1


async def _get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
               request: bytes) -> tuple[int, bytes, bool]:
    """One HTTP/1.1 keep-alive GET: status, body (Content-Length framed, as uvicorn sends) and
    whether the API said the reply was older than the newest map update (``X-Map-Stale: 1``)."""
    writer.write(request)
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length, stale = 0, False
    for line in head.split(b"\r\n"):
        name = line.lower()
        if name.startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
        elif name.startswith(b"x-map-stale:"):
            stale = line.split(b":", 1)[1].strip() == b"1"
    return status, await reader.readexactly(length), stale


async def load(url: str, clients: int, requests_per_client: int,
               stale_flags: list[bool] | None = None) -> list[float]:
    """Latencies (s) of ``clients`` concurrent clients each sending requests back to back.

    A minimal asyncio HTTP/1.1 client (one keep-alive connection per client, ``Accept-Encoding:
    gzip``, body read but not decoded), so the figure is the server's, not a client library's.
    """
    parts = urlsplit(url)
    target = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    request = (f"GET {target} HTTP/1.1\r\nHost: {parts.netloc}\r\nAccept-Encoding: gzip\r\n\r\n").encode()

    async def client(out: list[float]) -> None:
        reader, writer = await asyncio.open_connection(parts.hostname, parts.port)
        try:
            for _ in range(requests_per_client):
                t = time.perf_counter()
                status, body, stale = await _get(reader, writer, request)
                out.append(time.perf_counter() - t)
                stale_flags.append(stale)
                if status != 200:
                    raise RuntimeError(f"GET {url}: {status} {body[:200]!r}")
        finally:
            writer.close()

    latencies: list[float] = []
    stale_flags = [] if stale_flags is None else stale_flags
    await asyncio.gather(*(client(latencies) for _ in range(clients)))
    return latencies


def percentile_ms(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return 1000.0 * ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


def measure(url: str, clients: int, requests_per_client: int) -> dict[str, float]:
    asyncio.run(load(url, clients, 3))  # warm-up: connections, caches, JIT-free but page-cache warm
    t = time.perf_counter()
    stale: list[bool] = []
    lat = asyncio.run(load(url, clients, requests_per_client, stale))
    wall = time.perf_counter() - t
    return {"p50_ms": percentile_ms(lat, 0.50), "p99_ms": percentile_ms(lat, 0.99),
            "requests": len(lat), "requests_per_s": len(lat) / wall, "stale_fraction": sum(stale) / len(stale)}


def measure_tiles(api_url: str, clients: int, requests_per_client: int) -> dict[str, float]:
    """``GET /v1/map/tiles/4/{x}/{y}.png``: the 16 tiles of 16 m covering the region (as a viewer
    showing all of it loads them), ``clients`` spread evenly over them, while the map changes."""
    urls = [f"{api_url}/v1/map/tiles/4/{x}/{y}.png" for x in range(4) for y in range(-4, 0)]

    async def run(per_client: int) -> list[float]:
        shares = [clients // len(urls) + (i < clients % len(urls)) for i in range(len(urls))]
        parts = await asyncio.gather(*(load(u, n, per_client) for u, n in zip(urls, shares) if n))
        return [v for part in parts for v in part]

    asyncio.run(run(3))
    t = time.perf_counter()
    lat = asyncio.run(run(requests_per_client))
    wall = time.perf_counter() - t
    return {"p50_ms": percentile_ms(lat, 0.50), "p99_ms": percentile_ms(lat, 0.99),
            "requests_per_s": len(lat) / wall}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, default=32)
    parser.add_argument("--requests-per-client", type=int, default=40)
    parser.add_argument("--lane-spacing", type=float, default=4.0, help="m between mapped lanes (default 4)")
    parser.add_argument("--updates-per-s", type=float, default=2.0, help="map changes per second during the run")
    parser.add_argument("--serve-trivial", type=int, default=None, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.serve_trivial is not None:
        serve_trivial(args.serve_trivial)
        return 0

    import httpx
    import zenoh

    from cpu_steal import StealMeter  # this folder
    from rollmap.supervisor import Child, free_tcp_port, rollmap_command
    from schemas import keys
    from services.zenoh_config import client_config

    with tempfile.TemporaryDirectory(prefix="rollmap-api-bench-", ignore_cleanup_errors=True) as tmp_dir:
        tmp = Path(tmp_dir)  # its logs and map, removed however the run ends
        zport, aport, tport = free_tcp_port(), free_tcp_port(), free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{zport}"
        children = []
        try:
            router = Child("router", rollmap_command("router", "--listen", endpoint), tmp / "router.log").start()
            children.append(router)
            router.wait_tcp(zport)
            mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp / "map.sqlite")),
                           tmp / "mapper.log").start()
            children.append(mapper)
            mapper.wait_log("mapper ready")
            api = Child("api", rollmap_command("api", "--connect", endpoint, "--port", str(aport)),
                        tmp / "api.log").start()
            trivial = Child("trivial", [sys.executable, __file__, "--serve-trivial", str(tport)],
                            tmp / "trivial.log").start()
            children += [api, trivial]
            api.wait_http_ok(f"http://127.0.0.1:{aport}/readyz")
            trivial.wait_http_ok(f"http://127.0.0.1:{tport}/trivial")

            with zenoh.open(client_config(endpoint)) as session:
                observations = list(lane_observations(args.lane_spacing))
                for obs in observations:
                    session.put(keys.robot_key(obs.robot_id, "observation"), obs.to_json_bytes(),
                                congestion_control=zenoh.CongestionControl.BLOCK)
                deadline = time.monotonic() + 120
                while time.monotonic() < deadline:
                    meta = httpx.get(f"http://127.0.0.1:{aport}/v1/map").json()
                    if meta["observations_applied"] >= len(observations):
                        break
                    time.sleep(0.5)
                else:
                    raise RuntimeError(f"the mapper applied only {meta['observations_applied']} of {len(observations)}")
                cells_url = f"http://127.0.0.1:{aport}/v1/map/cells?bbox=0,0,{REGION_M:g},{REGION_M:g}"
                body = httpx.get(cells_url)
                n_cells, reply_bytes = len(body.json()["cells"]), len(body.content)

                stop = threading.Event()
                updater = threading.Thread(target=keep_updating, args=(session, stop, args.updates_per_s), daemon=True)
                updater.start()
                try:
                    steal_cells = StealMeter()
                    cells = measure(cells_url, args.clients, args.requests_per_client)
                    steal = {"cells": steal_cells.percent()}
                    tiles = measure_tiles(f"http://127.0.0.1:{aport}", args.clients, args.requests_per_client)
                finally:
                    stop.set()
                    updater.join()
                steal_trivial = StealMeter()
                baseline = measure(f"http://127.0.0.1:{tport}/trivial", args.clients, args.requests_per_client)
                steal["trivial"] = steal_trivial.percent()
        finally:
            for child in reversed(children):
                child.stop()
    result = {
        "benchmark": "api_latency",
        "endpoint": "/v1/map/cells",
        "region_m": [REGION_M, REGION_M],
        "clients": args.clients,
        "cells_per_reply": n_cells,
        "reply_bytes": reply_bytes,
        "updates_per_s": args.updates_per_s,
        "p50_ms": round(cells["p50_ms"], 3),
        "p99_ms": round(cells["p99_ms"], 3),
        "requests_per_s": round(cells["requests_per_s"], 1),
        "stale_fraction": round(cells["stale_fraction"], 4),
        "trivial_p50_ms": round(baseline["p50_ms"], 3),
        "trivial_p99_ms": round(baseline["p99_ms"], 3),
        "trivial_requests_per_s": round(baseline["requests_per_s"], 1),
        "ratio_vs_trivial": round(cells["p99_ms"] / baseline["p99_ms"], 3),
        "target_p99_ms": 25.0,
        "tile_p50_ms": round(tiles["p50_ms"], 3),
        "tile_p99_ms": round(tiles["p99_ms"], 3),
        "tile_requests_per_s": round(tiles["requests_per_s"], 1),
        "tile_ratio_vs_trivial": round(tiles["p99_ms"] / baseline["p99_ms"], 3),
        **{f"cpu_steal_pct_{phase}": pct for phase, pct in steal.items()},
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
