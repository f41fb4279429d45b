"""The ``--metrics-port`` of services without an HTTP API of their own (``rollmap robot``, ``rollmap
router``): `MetricsEndpoint` serves `services.metrics.REGISTRY` at ``/metrics``, and
`ProcessMetrics` keeps the process figures there: uptime, CPU time, resident memory, open files.

The registry has no scrape-time callbacks, so `MetricsEndpoint` refreshes them from a thread of its
own every ``min_interval_s`` (1 s): refreshed only from the service's work loop, they froze while a
live robot's stream stalled, while it drained its outbox or waited for its router (a scrape then
read an uptime of 0.00004 s for the whole stall). Names follow Prometheus' process-collector
conventions.
"""

from __future__ import annotations

import argparse
import os
import threading
import time

from services.metrics import REGISTRY, Registry, start_metrics_server

_PAGE_BYTES = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


class ProcessMetrics:
    """Keeps this process's gauges in ``registry`` current (Linux /proc for memory and files)."""

    def __init__(self, service: str, registry: Registry = REGISTRY, min_interval_s: float = 1.0) -> None:
        self.service = service
        self.min_interval_s = min_interval_s
        self._started_s = time.monotonic()
        self._last_update_s = float("-inf")
        self._cpu_s = 0.0
        registry.gauge("process_start_time_seconds", "When the service started, seconds since the Unix epoch"
                       ).set(time.time())
        self._uptime = registry.gauge("rollmap_uptime_seconds", "Seconds since the service started")
        self._cpu = registry.counter("process_cpu_seconds_total", "User and system CPU time spent, seconds")
        self._rss = registry.gauge("process_resident_memory_bytes", "Resident memory size, bytes")
        self._fds = registry.gauge("process_open_fds", "Open file descriptors")
        self.update()

    def update(self) -> None:
        now = time.monotonic()
        if now - self._last_update_s < self.min_interval_s:
            return
        self._last_update_s = now
        self._uptime.set(now - self._started_s, service=self.service)
        times = os.times()
        cpu_s = times.user + times.system
        self._cpu.inc(max(0.0, cpu_s - self._cpu_s))
        self._cpu_s = cpu_s
        try:
            with open("/proc/self/statm") as statm:
                self._rss.set(int(statm.read().split()[1]) * _PAGE_BYTES)
            self._fds.set(len(os.listdir("/proc/self/fd")))
        except OSError:  # no /proc (not Linux): uptime and CPU only
            pass


def add_metrics_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--metrics-port", type=int, default=None, metavar="P",
                        help="serve Prometheus metrics at http://HOST:P/metrics (default: off)")
    parser.add_argument("--metrics-host", default="127.0.0.1", help="address of --metrics-port (default 127.0.0.1)")


class MetricsEndpoint:
    """``with MetricsEndpoint(args, "robot") as process:`` serves the registry on ``--metrics-port``
    while the block runs; ``process`` is the service's `ProcessMetrics`, or None when the port is off.
    A port that cannot be bound raises OSError naming it."""

    def __init__(self, args: argparse.Namespace, service: str) -> None:
        self.port, self.host, self.service = args.metrics_port, args.metrics_host, service
        self._server = None
        self._stop = threading.Event()

    def __enter__(self) -> ProcessMetrics | None:
        if self.port is None:
            return None
        try:
            self._server = start_metrics_server(self.port, host=self.host)
        except OSError as exc:
            raise OSError(f"--metrics-port {self.port}: {exc.strerror or exc}") from None
        process = ProcessMetrics(self.service)
        threading.Thread(target=self._refresh, args=(process,), name="process-metrics", daemon=True).start()
        return process

    def _refresh(self, process: ProcessMetrics) -> None:
        while not self._stop.wait(process.min_interval_s):
            process.update()

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
