"""The `--metrics-port` of `rollmap router` and `rollmap robot`: real processes scraped over HTTP."""

from __future__ import annotations

import httpx
import zenoh

from rollmap.supervisor import Child, free_tcp_port, rollmap_command, wait_until
from services.metrics import parse_text
from services.zenoh_config import client_config


def _series(port: int) -> dict[str, float]:
    return parse_text(httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=2.0).text)


def test_router_metrics_count_its_client_sessions(service_children, tmp_path):
    port, metrics_port = free_tcp_port(), free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Child("router", rollmap_command("router", "--listen", endpoint, "--metrics-port", str(metrics_port)),
                   tmp_path / "router.log")
    service_children.append(router.start())
    router.wait_tcp(port)
    router.wait_tcp(metrics_port)
    sessions = [zenoh.open(client_config(endpoint)) for _ in range(2)]
    try:
        two = wait_until(lambda: _series(metrics_port).get('rollmap_router_sessions{kind="client"}') == 2.0,
                         timeout_s=10)
        assert two, _series(metrics_port)
        metrics = _series(metrics_port)
        assert metrics["rollmap_router_links"] == 2.0  # one TCP link per client
        assert metrics['rollmap_router_sessions{kind="router"}'] == 0.0
        assert metrics['rollmap_uptime_seconds{service="router"}'] > 0.0
        assert metrics["process_resident_memory_bytes"] > 1e6 and metrics["process_cpu_seconds_total"] > 0.0
    finally:
        for session in sessions:
            session.close()
    assert wait_until(lambda: _series(metrics_port).get('rollmap_router_sessions{kind="client"}') == 0.0,
                      timeout_s=10), _series(metrics_port)
    assert httpx.get(f"http://127.0.0.1:{metrics_port}/other").status_code == 404


def test_a_waiting_robots_process_figures_stay_current(service_children, tmp_path):
    """The process figures are refreshed by the metrics endpoint itself: a robot that does no work
    (here it waits for a router that is not there; a stalled live stream or an outbox drain are the
    same) still shows its uptime growing between two scrapes."""
    metrics_port = free_tcp_port()
    argv = rollmap_command("robot", "--id", "r1", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                           "--outbox", str(tmp_path / "r1.sqlite"), "--metrics-port", str(metrics_port))
    robot = Child("robot", argv, tmp_path / "robot.log")
    service_children.append(robot.start())
    robot.wait_tcp(metrics_port)
    uptime = 'rollmap_uptime_seconds{service="robot"}'
    first = _series(metrics_port)[uptime]
    assert wait_until(lambda: _series(metrics_port)[uptime] >= first + 2.0, timeout_s=10), _series(metrics_port)
    assert robot.stop(timeout_s=10) == 0, robot.log_tail()
