"""Soak: N simulated robot sessions for a long run against a real router, mapper and API.

Every service is its own process on 127.0.0.1 (`rollmap router`, `rollmap mapper`, `rollmap api`),
secured as in production unless ``--insecure``: `write_fleet_secrets` makes one credential per robot,
the router enforces authentication and the access-control rules, the API's write token is set.
A publisher process (this script with ``--publish``) holds one Zenoh session per robot, each with
its liveliness token, its observation publisher (`observation_publisher`) and a pose
publisher, and sends ``--rate`` observations and poses per second per robot. Robots drive a bounded
10 m loop each, so after the first lap the map stops growing: memory that still grows is a leak,
not data. Meanwhile this process reads the API (stats, cells, robots) about 5 times a second.

RSS (``VmRSS`` of ``/proc/PID/status``) of each service is sampled every 5 s; growth is the last
sample against the first one after ``--warmup``. At the end the mapper's per-robot last applied seq
is compared with what each robot sent.

    python benchmarks/soak.py [--duration 600] [--robots 100] [--rate 1.0] [--warmup 120]

The last line printed is one JSON object: ``observations_sent``, ``observations_applied``,
``observations_lost`` (target 0), ``sustained_obs_per_s`` (applied / publishing time) next to the
``offered_obs_per_s`` baseline (robots x rate, measured from the publisher's own clock),
``rss_growth_pct`` per service (target <= 5), ``rss_mb`` (first after warm-up, last),
``api_requests``, ``api_errors`` (5xx or refused) and the settings. Exit status 1 if anything was lost.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402
import zenoh  # noqa: E402

from rollmap.supervisor import Child, free_tcp_port, rollmap_command  # noqa: E402
from schemas import keys  # noqa: E402
from schemas.robot import Pose  # noqa: E402
from services.mapper.client import observation_publisher  # noqa: E402
from services.mapper.synthetic import synthetic_observation  # noqa: E402
from services.security import SecretsLayout, write_fleet_secrets  # noqa: E402
from services.zenoh_config import client_config  # noqa: E402

RUN_ID = "soak"
LOOP_WINDOWS = 50
"""Windows per lap of a robot's 10 m loop (0.2 m each)."""
RSS_PERIOD_S = 5.0


def robot_ids(n: int) -> list[str]:
    return [f"soak{i}" for i in range(n)]


def observation(robot: str, index: int, seq: int) -> bytes:
    x0 = (seq % LOOP_WINDOWS) * 0.2
    return synthetic_observation(robot, RUN_ID, seq, [(x0, 0.1), (x0 + 0.2, 0.1)], label="tar_road", cr=0.02,
                                 map_to_odom=(0.0, index * 0.5, 0.0), t_start_s=float(seq),
                                 distance_since_fix_m=0.2 * (seq % LOOP_WINDOWS + 1)).to_json_bytes()


def pose(robot: str, seq: int) -> bytes:
    return Pose(robot_id=robot, run_id=RUN_ID, seq=seq, time_s=float(seq), frame_id=f"{robot}/odom",
                child_frame_id=f"{robot}/base_link", x_m=(seq % LOOP_WINDOWS) * 0.2, y_m=0.1, yaw_rad=0.0,
                speed_mps=0.2, yaw_rate_radps=0.0, distance_since_fix_m=0.2 * (seq % LOOP_WINDOWS + 1)).to_json_bytes()


def publish(endpoint: str, robots: int, rate: float, duration_s: float, secrets_dir: str | None) -> None:
    """The robots: one session each; prints one JSON line with what each sent."""
    names = robot_ids(robots)
    layout = SecretsLayout(Path(secrets_dir)) if secrets_dir else None
    sessions = [zenoh.open(client_config(endpoint, credentials_file=None if layout is None else
                                         str(layout.robot_credential_file(r)))) for r in names]
    declared = []
    try:
        for session, robot in zip(sessions, names):
            declared.append(session.liveliness().declare_token(keys.alive_key(robot)))
        obs_pubs = [observation_publisher(s, r) for s, r in zip(sessions, names)]
        pose_pubs = [s.declare_publisher(keys.robot_key(r, "pose")) for s, r in zip(sessions, names)]
        declared += obs_pubs + pose_pubs
        time.sleep(2.0)
        sent = dict.fromkeys(names, 0)
        t0 = time.monotonic()
        tick = 0
        while time.monotonic() - t0 < duration_s:
            for i, robot in enumerate(names):
                obs_pubs[i].put(observation(robot, i, tick))
                pose_pubs[i].put(pose(robot, tick))
                sent[robot] += 1
            tick += 1
            delay = t0 + tick / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        elapsed = time.monotonic() - t0
        print(json.dumps({"sent": sent, "publish_s": elapsed}), flush=True)
        time.sleep(5.0)  # let the mapper apply what is still in transit before the sessions close
    finally:
        for item in reversed(declared):
            item.undeclare()
        for session in sessions:
            session.close()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


class ApiReader(threading.Thread):
    """Reads the API like a dashboard would, counting requests and failures."""

    def __init__(self, url: str, stop: threading.Event) -> None:
        super().__init__(daemon=True)
        self.url, self.stop, self.requests, self.errors = url, stop, 0, 0

    def run(self) -> None:
        paths = ["/v1/stats", "/v1/map/cells?bbox=0,0,10,50", "/v1/robots", "/v1/map"]
        with httpx.Client(base_url=self.url, timeout=10.0) as client:
            while not self.stop.wait(0.2):
                try:
                    status = client.get(paths[self.requests % len(paths)]).status_code
                except httpx.HTTPError:
                    status = 599
                self.requests += 1
                self.errors += status >= 400


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=600.0, help="publishing seconds (default 600)")
    parser.add_argument("--robots", type=int, default=100, help="robot sessions (default 100)")
    parser.add_argument("--rate", type=float, default=1.0, help="observations (and poses) per second per robot")
    parser.add_argument("--warmup", type=float, default=120.0, help="seconds before the RSS baseline (default 120)")
    parser.add_argument("--insecure", action="store_true", help="no authentication / access control")
    parser.add_argument("--publish", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--secrets", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publish:
        publish(args.publish, args.robots, args.rate, args.duration, args.secrets)
        return 0
    if args.warmup >= args.duration:
        parser.error("--warmup must be shorter than --duration")

    with tempfile.TemporaryDirectory(prefix="rollmap-soak-", ignore_cleanup_errors=True) as tmp_dir:
        tmp = Path(tmp_dir)  # its logs, map and every credential, removed however the run ends
        port = free_tcp_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        names = robot_ids(args.robots)
        layout = None if args.insecure else SecretsLayout(tmp / "secrets")
        if layout is not None:
            write_fleet_secrets(layout.root, names)

        def creds(user: str) -> list[str]:
            return [] if layout is None else ["--zenoh-credentials", str(layout.credential_file(user))]

        api_port = free_tcp_port()
        api_env = {} if layout is None else {"ROLLMAP_API_TOKEN_FILE": str(layout.api_token_file)}
        services = {
            "router": Child("router", rollmap_command("router", "--listen", endpoint, *(
                [] if layout is None else ["--zenoh-users", str(layout.users_file)])), tmp / "router.log"),
            "mapper": Child("mapper", rollmap_command("mapper", "--connect", endpoint, "--db", str(tmp / "map.sqlite"),
                                                      *creds("mapper")), tmp / "mapper.log"),
            "api": Child("api", rollmap_command("api", "--connect", endpoint, "--host", "127.0.0.1", "--port",
                                                str(api_port), *creds("api")), tmp / "api.log", env=api_env),
        }
        stop = threading.Event()
        publisher = None
        samples: dict[str, list[tuple[float, float]]] = {name: [] for name in services}
        try:
            services["router"].start().wait_tcp(port)
            services["mapper"].start().wait_log("mapper ready", timeout_s=60)
            url = f"http://127.0.0.1:{api_port}"
            services["api"].start().wait_http_ok(f"{url}/readyz", timeout_s=60)
            publisher = subprocess.Popen(
                [sys.executable, __file__, "--publish", endpoint, "--robots", str(args.robots),
                 "--rate", str(args.rate), "--duration", str(args.duration),
                 *([] if layout is None else ["--secrets", str(layout.root)])],
                stdout=subprocess.PIPE, text=True)
            reader = ApiReader(url, stop)
            reader.start()
            t0 = time.monotonic()
            while publisher.poll() is None:
                now = time.monotonic() - t0
                for name, child in services.items():
                    samples[name].append((now, rss_mb(child.proc.pid)))
                time.sleep(RSS_PERIOD_S)
            result = json.loads(publisher.stdout.read().strip().splitlines()[-1])
            stop.set()
            reader.join(timeout=15)
            with zenoh.open(client_config(endpoint, credentials_file=None if layout is None else
                                          str(layout.credential_file("api")))) as session:
                stats = None
                for reply in session.get(keys.Q_STATS, timeout=10.0):
                    stats = json.loads(reply.ok.payload.to_bytes())
        finally:
            stop.set()
            if publisher is not None and publisher.poll() is None:
                publisher.kill()
            for child in reversed(list(services.values())):
                child.stop(timeout_s=15.0)

    last_seq = {r["robot_id"]: r["last_seq"].get(RUN_ID, -1) for r in (stats or {}).get("robots", [])}
    sent = result["sent"]
    applied = {robot: last_seq.get(robot, -1) + 1 for robot in sent}
    lost = sum(max(0, sent[r] - applied[r]) for r in sent)
    growth, rss = {}, {}
    for name, series in samples.items():
        after = [mb for t, mb in series if t >= args.warmup]
        if len(after) >= 2:
            growth[name] = round(100.0 * (after[-1] - after[0]) / after[0], 2)
            rss[name] = [round(after[0], 1), round(after[-1], 1)]
    report = {
        "observations_sent": sum(sent.values()),
        "observations_applied": sum(applied.values()),
        "observations_lost": lost,
        "sustained_obs_per_s": round(sum(applied.values()) / result["publish_s"], 1),
        "offered_obs_per_s": round(sum(sent.values()) / result["publish_s"], 1),
        "rss_growth_pct": growth,
        "rss_mb": rss,
        "api_requests": reader.requests,
        "api_errors": reader.errors,
        "mapper_rejected": (stats or {}).get("rejected", {}),
        "robots": args.robots, "rate_per_robot": args.rate, "duration_s": args.duration, "warmup_s": args.warmup,
        "secured": layout is not None,
    }
    print(json.dumps(report))
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
