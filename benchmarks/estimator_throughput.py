"""Estimator throughput: log samples per second through the streaming estimator on one core.

A 10-minute 2 kHz log from the digital twin (straights at the paper's speeds joined by turns, in
the default world with its terrain regions, noise on) is fed to ``Estimator`` in 50 ms chunks, as
a robot would feed it, windows and their features included; the plain per-sample reference of the
same equations (the tests' oracle, ``tests/estimator/estimator_reference.py``) runs over the same
log in the same run as the baseline. A sample is one log row: both wheels at one tick.

    python benchmarks/estimator_throughput.py [--rounds 5] [--estimator-s 3] [--chunk-s 0.05]

Both sides are timed in the same rounds, one after the other: in each, the estimator passes over
the log again and again for at least ``--estimator-s`` of CPU time, then the reference passes over
it once (6-10 s). Each side's rate in a round is its samples over its time, by wall clock
(``time.perf_counter``) and by this process's CPU time (``time.process_time``), and the figures are
the medians over the rounds. Until 2026-12-25 they were the best of 3 single estimator passes
(0.12-0.18 s each) against the best of 2 reference passes: a single pass can fall in a burst of
boost clock that the longer reference passes do not get (on a 2-core AMD EPYC, 2026-12-25: the
first pass 0.119 s, the next five 0.152-0.179 s, CPU time alike), and four runs of that benchmark
gave 41.0, 79.7, 49.2 and 51.1 times the reference. The last line printed is one JSON object:
``samples_per_s``, ``reference_samples_per_s``, ``speedup_vs_reference`` (median of the rounds'
ratios), ``realtime_factor`` (log seconds per wall second), the same per CPU second
(``samples_per_cpu_s``, ``reference_samples_per_cpu_s``, ``speedup_vs_reference_cpu``,
``realtime_factor_cpu``: what a busy shared machine distorts less), ``speedup_vs_reference_rounds``
(each round's wall-clock ratio), ``windows``, ``samples``, ``chunk_samples`` and the targets.
"""

from __future__ import annotations

import os

# One core: no BLAS or numba thread pools (set before numpy/numba are imported).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "estimator"))

from estimator_reference import reference_estimate  # noqa: E402
from services.estimator.pipeline import Estimator  # noqa: E402
from services.estimator.profile import load_profile  # noqa: E402
from services.estimator.twin import simulate  # noqa: E402
from services.estimator.twin.mission import Mission, Segment  # noqa: E402

LOG_S = 600.0
PAPER_SPEEDS_MPS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
TARGET_REALTIME_FACTOR = 1000.0
TARGET_SPEEDUP = 50.0


def tour(duration_s: float) -> Mission:
    """Straights of 4 m at the paper's speeds with a 90 degree turn after each, repeated past ``duration_s``."""
    segments, elapsed = [], 0.0
    while elapsed < duration_s + 30.0:
        for v in PAPER_SPEEDS_MPS:
            segments.append(Segment(kind="straight", distance_m=4.0, speed_mps=v, accel_mps2=0.3))
            segments.append(Segment(kind="turn", angle_deg=90.0, yaw_rate_radps=0.8))
            elapsed += 4.0 / v + v / 0.3 + 2.5
    return Mission(segments=tuple(segments), source="benchmark tour")


def run_estimator(profile, log, chunk: int) -> tuple[float, float, int]:
    est = Estimator(profile)
    t, current, counts = log.time_s, log.current_ref_a, log.encoder_counts
    windows = 0
    w0, c0 = time.perf_counter(), time.process_time()
    for k in range(0, len(t), chunk):
        windows += len(est.feed(t[k:k + chunk], current[k:k + chunk], counts[k:k + chunk]).windows)
    windows += len(est.finish())
    return time.perf_counter() - w0, time.process_time() - c0, windows


def sustained_estimator(profile, log, chunk: int, min_cpu_s: float) -> tuple[float, float, int, int]:
    """(wall s, CPU s, windows of one pass, passes) of the estimator over ``log`` again and again
    until ``min_cpu_s`` of CPU time has passed, so that its rate is one of sustained clocks."""
    wall = cpu = 0.0
    passes = windows = 0
    while cpu < min_cpu_s:
        w, c, windows = run_estimator(profile, log, chunk)
        wall, cpu, passes = wall + w, cpu + c, passes + 1
    return wall, cpu, windows, passes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--estimator-s", type=float, default=3.0,
                        help="CPU seconds of estimator passes per round (default 3)")
    parser.add_argument("--chunk-s", type=float, default=0.05)
    args = parser.parse_args()

    profile = load_profile()
    ts = profile.timing.sample_period_s
    n = round(LOG_S / ts)
    log, _ = simulate(profile, tour(LOG_S), world=None, seed=2024)
    if len(log) < n:
        raise SystemExit(f"the tour ran {len(log) * ts:.0f} s, shorter than {LOG_S:.0f} s")
    log = type(log)(time_s=log.time_s[:n], current_ref_a=log.current_ref_a[:n],
                    encoder_counts=log.encoder_counts[:n], source=log.source)
    chunk = max(1, round(args.chunk_s / ts))
    print(f"log: {n} samples ({LOG_S:.0f} s at {1 / ts:.0f} Hz), chunks of {chunk} samples", flush=True)

    run_estimator(profile, type(log)(time_s=log.time_s[:20000], current_ref_a=log.current_ref_a[:20000],
                                     encoder_counts=log.encoder_counts[:20000], source="warm-up"), chunk)
    rates: dict[str, list[float]] = {"wall": [], "cpu": [], "ref_wall": [], "ref_cpu": []}
    windows = 0
    for i in range(args.rounds):
        wall, cpu, windows, passes = sustained_estimator(profile, log, chunk, args.estimator_s)
        w0, c0 = time.perf_counter(), time.process_time()
        reference_estimate(profile, log.time_s, log.current_ref_a, log.encoder_counts)
        ref_wall, ref_cpu = time.perf_counter() - w0, time.process_time() - c0
        for key, value in (("wall", passes * n / wall), ("cpu", passes * n / cpu), ("ref_wall", n / ref_wall),
                           ("ref_cpu", n / ref_cpu)):
            rates[key].append(value)
        print(f"round {i + 1}: estimator {passes} passes in {wall:.2f} s wall, {cpu:.2f} s CPU, {windows} windows "
              f"a pass; reference {ref_wall:.1f} s wall, {ref_cpu:.1f} s CPU; "
              f"{rates['wall'][-1] / rates['ref_wall'][-1]:.1f} times", flush=True)

    ratios = [est / ref for est, ref in zip(rates["wall"], rates["ref_wall"])]
    ratios_cpu = [est / ref for est, ref in zip(rates["cpu"], rates["ref_cpu"])]
    median = {key: statistics.median(values) for key, values in rates.items()}
    print(json.dumps({
        "samples_per_s": round(median["wall"]),
        "reference_samples_per_s": round(median["ref_wall"]),
        "speedup_vs_reference": round(statistics.median(ratios), 1),
        "realtime_factor": round(median["wall"] * ts, 1),
        "samples_per_cpu_s": round(median["cpu"]),
        "reference_samples_per_cpu_s": round(median["ref_cpu"]),
        "speedup_vs_reference_cpu": round(statistics.median(ratios_cpu), 1),
        "realtime_factor_cpu": round(median["cpu"] * ts, 1),
        "speedup_vs_reference_rounds": [round(r, 1) for r in ratios],
        "windows": windows,
        "samples": n,
        "chunk_samples": chunk,
        "target_realtime_factor": TARGET_REALTIME_FACTOR,
        "target_speedup_vs_reference": TARGET_SPEEDUP,
    }))


if __name__ == "__main__":
    main()
