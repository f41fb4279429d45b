"""Mapper ingest speed: observations/s applied with zero loss from >= 100 robot sessions, against a
bare Zenoh subscriber receiving the same payloads in the same run; and p99 publish-to-visible latency
at a paced 10k observations/s.

Every part is its own process on 127.0.0.1: a `rollmap router`, a publisher process holding one
Zenoh session per robot (this script with ``--publish``), and either a bare subscriber (this script
with ``--raw``) or a real `rollmap mapper`. Rates are total observations divided by the time from
the publishers' start to the last one received (raw) or applied and visible in a query (mapper).

    python benchmarks/mapper_ingest.py [--robots 100] [--per-robot 200]

The bare subscriber's run is short (20,000 observations take ~0.15 s) and swung from 38k to 174k
observations/s between runs on a 2-core machine, so it runs ``--raw-repeats`` times (default 3) and
the median is the baseline; every run's figure is printed too.

The latency phase lasts ``--latency-seconds`` (default 15 s): one probe is timed at a time, each
taking a few tens of milliseconds under load, so 15 s gives ~300 probes and a p99 that is not just
the slowest one (5 s gave 70-150 probes, and p99s from 65 to 245 ms in consecutive runs).

The last line printed is one JSON object: ``ingest_obs_per_s``, ``raw_zenoh_obs_per_s`` (the median),
``ratio_vs_raw_zenoh`` (target >= 0.5), ``p99_visible_ms`` (target <= 100), ``observations_lost``
(must be 0; the exit status is 1 otherwise), ``cpu_steal_pct_raw``/``_ingest``/``_latency`` (the CPU
the hypervisor took during each phase, `cpu_steal`), ``ingest_``/``latency_mean_batch_obs`` and
``_worker_us_per_obs`` (the mapper's batches in each phase, from its metrics: a batch has a fixed
cost, so small batches cost more per observation; the time is wall time, waits for a core included)
and the settings. The wait for the mapper ends as soon
as the publishers are done and nothing moves for 5 s, so a loss is reported, not waited out.
Publisher processes keep their sessions open until the run releases them,
as robots do: closing a session drops what its transmit queue still holds, which under
back-pressure would be counted as the mapper's loss.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from cpu_steal import StealMeter  # noqa: E402  (this folder)
from rollmap.supervisor import Child, free_tcp_port, rollmap_command  # noqa: E402
from schemas import keys  # noqa: E402
from services.api.mapper_client import MapperClient  # noqa: E402
from services.mapper.client import observation_publisher, query_json  # noqa: E402
from services.mapper.synthetic import synthetic_observation  # noqa: E402
from services.metrics import parse_text  # noqa: E402
from services.zenoh_config import client_config  # noqa: E402


def payloads(robot: str, run_id: str, n: int) -> list[bytes]:
    out = []
    for seq in range(n):
        x0 = (seq % 200) * 0.2
        out.append(synthetic_observation(robot, run_id, seq, [(x0, 0.1), (x0 + 0.2, 0.1)], label="tar_road",
                                         cr=0.02, map_to_odom=(0.0, int(robot[1:]) * 0.5, 0.0)).to_json_bytes())
    return out


def publish(endpoint: str, robots: int, per_robot: int, run_id: str, rate_obs_s: float, release: Path) -> None:
    """One session per robot, each with the robots' publisher (`observation_publisher`: reliable,
    BLOCK); round-robin puts; paced when ``rate_obs_s`` > 0. The raw
    baseline receives these same publishers' samples, so the ratio measures the mapper alone."""
    names = [f"b{i}" for i in range(robots)]
    data = {r: payloads(r, run_id, per_robot) for r in names}
    sessions = [zenoh.open(client_config(endpoint)) for _ in names]
    pubs = [observation_publisher(s, r) for s, r in zip(sessions, names)]
    time.sleep(1.0)
    print(json.dumps({"start_unix_s": time.time()}), flush=True)
    t0 = time.perf_counter()
    k = 0
    for seq in range(per_robot):
        for pub, r in zip(pubs, names):
            pub.put(data[r][seq])
            k += 1
            if rate_obs_s > 0:
                while time.perf_counter() - t0 < k / rate_obs_s:
                    time.sleep(0.0005)
    print(json.dumps({"end_unix_s": time.time()}), flush=True)
    deadline = time.monotonic() + 600
    while not release.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    for s in sessions:
        s.close()


def raw_subscriber(endpoint: str, total: int) -> None:
    done = threading.Event()
    count = [0, 0.0]

    def on_sample(sample: zenoh.Sample) -> None:
        sample.payload.to_bytes()
        count[0] += 1
        if count[0] == total:
            count[1] = time.time()
            done.set()

    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(keys.robot_wildcard("observation"), on_sample)
        print("ready", flush=True)
        done.wait(300)
        print(json.dumps({"received": count[0], "last_unix_s": count[1]}), flush=True)
        sub.undeclare()


def _self(*args: str) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), *args]


def _json_lines(path: Path) -> dict:
    out: dict = {}
    for line in path.read_text().splitlines():
        if line.startswith("{"):
            out.update(json.loads(line))
    return out


def _published(publisher: Child) -> bool:
    return "end_unix_s" in _json_lines(publisher.log_path) or not publisher.running


def worker_totals(session: zenoh.Session) -> tuple[float, float, float]:
    """``(batches, samples, seconds)`` the mapper's worker has applied so far, from its metrics."""
    m = parse_text(MapperClient(session, timeout_s=5.0).query_raw(keys.Q_METRICS).decode())
    names = ("batch_observations_count", "batch_observations_sum", "batch_seconds_sum")
    return tuple(m.get(f"rollmap_mapper_{name}", 0.0) for name in names)  # no series before a batch


def batch_figures(before: tuple[float, float, float], after: tuple[float, float, float]) -> dict:
    """Mean samples per batch and batch wall time per sample (us) between two `worker_totals`."""
    batches, samples, seconds = (b - a for a, b in zip(before, after))
    return {"mean_batch_obs": round(samples / batches, 1) if batches else 0.0,
            "worker_us_per_obs": round(seconds / samples * 1e6, 1) if samples else 0.0}


def wait_applied(session: zenoh.Session, n: int, publisher: Child, stall_s: float = 5.0) -> tuple[int, float]:
    """``(applied, unix time it was seen)`` once ``n`` are applied, or as soon as the publisher has
    published everything and nothing moved (applied count, batch in hand) for ``stall_s``: a loss
    ends the wait at once."""
    applied, moved = -1, time.monotonic()
    while True:
        ok, body = query_json(session, keys.Q_STATS)
        if not ok:
            raise RuntimeError(f"mapper stats query failed: {body}")
        if body["observations_applied"] >= n:
            return body["observations_applied"], time.time()
        if body["observations_applied"] != applied or body["queue_depth"] > 0 or not _published(publisher):
            applied, moved = body["observations_applied"], time.monotonic()
        elif time.monotonic() - moved > stall_s:
            return applied, time.time() - stall_s
        time.sleep(0.02)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=100)
    parser.add_argument("--per-robot", type=int, default=200)
    parser.add_argument("--latency-rate", type=float, default=10_000.0, help="obs/s during the latency phase")
    parser.add_argument("--latency-seconds", type=float, default=15.0,
                        help="length of the paced phase; ~20 probes per second are timed")
    parser.add_argument("--raw-repeats", type=int, default=3,
                        help="bare-subscriber runs; their median is the baseline (one ~0.15 s run swings 3x)")
    parser.add_argument("--publish", nargs=5, metavar=("ENDPOINT", "ROBOTS", "PER_ROBOT", "RUN", "RELEASE"),
                        help=argparse.SUPPRESS)
    parser.add_argument("--rate", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument("--raw", nargs=2, metavar=("ENDPOINT", "TOTAL"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish or args.raw:  # a helper of this benchmark: it ends when the benchmark does
        from rollmap.supervised import die_with_supervisor

        die_with_supervisor()
    if args.publish:
        endpoint, robots, per_robot, run, release = args.publish
        publish(endpoint, int(robots), int(per_robot), run, args.rate, Path(release))
        return 0
    if args.raw:
        raw_subscriber(args.raw[0], int(args.raw[1]))
        return 0

    total = args.robots * args.per_robot
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        children: list[Child] = []
        try:
            router = Child("router", rollmap_command("router", "--listen", endpoint), tmp / "router.log").start()
            children.append(router)
            router.wait_tcp(port)

            raw_rates = []
            raw_steal = StealMeter()
            for rep in range(args.raw_repeats):
                raw = Child(f"raw{rep}", _self("--raw", endpoint, str(total)), tmp / f"raw{rep}.log").start()
                children.append(raw)
                raw.wait_log("ready")
                pub = Child(f"pub-raw{rep}", _self("--publish", endpoint, str(args.robots), str(args.per_robot),
                                                   f"raw{rep}", str(tmp / f"release-raw{rep}")),
                            tmp / f"pub-raw{rep}.log").start()
                children.append(pub)
                raw.proc.wait(600)
                (tmp / f"release-raw{rep}").touch()
                pub.proc.wait(60)
                raw_result, pub_result = _json_lines(raw.log_path), _json_lines(pub.log_path)
                raw_rates.append(raw_result["received"] / (raw_result["last_unix_s"] - pub_result["start_unix_s"]))
            raw_rate = float(np.median(raw_rates))
            steal = {"raw": raw_steal.percent()}

            mapper = Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp / "m.sqlite")),
                           tmp / "mapper.log").start()
            children.append(mapper)
            mapper.wait_log("mapper ready")
            with zenoh.open(client_config(endpoint)) as session:
                ingest_steal, totals_before = StealMeter(), worker_totals(session)
                pub = Child("pub-map", _self("--publish", endpoint, str(args.robots), str(args.per_robot), "ingest",
                                             str(tmp / "release-map")), tmp / "pub-map.log").start()
                children.append(pub)
                applied, done_unix_s = wait_applied(session, total, pub)
                (tmp / "release-map").touch()
                pub.proc.wait(60)
                ingest_rate = applied / (done_unix_s - _json_lines(pub.log_path)["start_unix_s"])
                steal["ingest"] = ingest_steal.percent()
                batches = {"ingest": batch_figures(totals_before, worker_totals(session))}

                # latency: paced background load + a probe robot whose windows we time until visible
                per_robot = int(args.latency_rate * args.latency_seconds / args.robots)
                load = Child("pub-load", _self("--publish", endpoint, str(args.robots), str(per_robot), "load",
                                               str(tmp / "release-load"), "--rate", str(args.latency_rate)),
                             tmp / "pub-load.log").start()
                children.append(load)
                while "start_unix_s" not in _json_lines(load.log_path):
                    time.sleep(0.05)
                probe = observation_publisher(session, "probe")
                latency_steal, totals_before = StealMeter(), worker_totals(session)
                latencies = []
                seq = 0
                while not _published(load) and seq < 400:
                    body = synthetic_observation("probe", "probe", seq, [(0.0, -5.0), (0.2, -5.0)], label="sand",
                                                 cr=0.12).to_json_bytes()
                    t0 = time.perf_counter()
                    probe.put(body)
                    while True:
                        ok, run = query_json(session, keys.run_query_key("probe"))
                        if ok and run["run"]["observations"] > seq:
                            break
                        if time.perf_counter() - t0 > 10.0:
                            raise RuntimeError(f"probe observation {seq} not visible after 10 s")
                    latencies.append((time.perf_counter() - t0) * 1000.0)
                    seq += 1
                    time.sleep(0.01)
                steal["latency"] = latency_steal.percent()
                batches["latency"] = batch_figures(totals_before, worker_totals(session))
                (tmp / "release-load").touch()
                load.proc.wait(120)
                load_info = _json_lines(load.log_path)
                load_rate = per_robot * args.robots / (load_info["end_unix_s"] - load_info["start_unix_s"])
                lost = total - applied
                probe.undeclare()
        finally:
            for child in reversed(children):
                child.stop()
    result = {
        "ingest_obs_per_s": round(ingest_rate, 1),
        "raw_zenoh_obs_per_s": round(raw_rate, 1),
        "raw_zenoh_obs_per_s_runs": [round(r, 1) for r in raw_rates],
        "ratio_vs_raw_zenoh": round(ingest_rate / raw_rate, 3),
        "observations_lost": lost,
        "p99_visible_ms": round(float(np.percentile(latencies, 99)), 2),
        "median_visible_ms": round(float(np.median(latencies)), 2),
        "latency_probes": len(latencies),
        "latency_load_obs_per_s": round(load_rate, 1),
        **{f"cpu_steal_pct_{phase}": pct for phase, pct in steal.items()},
        **{f"{phase}_{name}": value for phase, figures in batches.items() for name, value in figures.items()},
        "robots": args.robots,
        "observations": total,
    }
    print(json.dumps(result))
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
