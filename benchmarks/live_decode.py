"""Live input decoding: robot-log rows per second through ``LiveLogDecoder``, against replay.

A 2 kHz twin log (straights at the paper's speeds joined by turns) is written as CSV and as
``.rmlog``; each is then pushed to the live decoder in pieces of 50 ms of rows, as a robot's link
delivers them, and read by the replay reader (``logio.iter_log_chunks``, 50 ms chunks, the same
checks but no row-by-row recovery) in the same run as the baseline. The figure that matters on a
robot is the share of one core the decoding takes at 2 kHz.

    python benchmarks/live_decode.py [--log-s 120] [--repeats 3]

Best of ``--repeats`` per side, by wall clock. The last line printed is one JSON object, per format
(``csv``, ``rmlog``): ``live_rows_per_s``, ``replay_rows_per_s``, ``ratio_vs_replay``,
``live_us_per_row`` and ``core_fraction_at_2khz`` (decoding time per second of robot data).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from estimator_throughput import tour  # noqa: E402
from services.estimator.live import Discontinuity, LiveLogDecoder  # noqa: E402
from services.estimator.logio import iter_log_chunks, write_log  # noqa: E402
from services.estimator.pipeline import current_ref_limit_a, encoder_jump_limit  # noqa: E402
from services.estimator.profile import load_profile  # noqa: E402
from services.estimator.twin import simulate  # noqa: E402

PIECE_S = 0.05


def pieces_of(data: bytes, header_bytes: int, row_bytes: list[int]) -> list[bytes]:
    """``data`` cut after the header and then every 50 ms of rows (``row_bytes``: each row's length)."""
    out, start = [data[:header_bytes]], header_bytes
    for k in range(0, len(row_bytes), 100):
        end = start + sum(row_bytes[k:k + 100])
        out.append(data[start:end])
        start = end
    return out


def time_live(profile, pieces: list[bytes]) -> tuple[float, int]:
    decoder = LiveLogDecoder("bench", profile.timing.sample_period_s, encoder_jump_limit(profile),
                             current_ref_limit_a(profile))
    rows = 0
    t0 = time.perf_counter()
    for piece in pieces:
        rows += sum(len(p) for p in decoder.push(piece) if not isinstance(p, Discontinuity))
    rows += sum(len(p) for p in decoder.finish() if not isinstance(p, Discontinuity))
    elapsed = time.perf_counter() - t0
    if decoder.rejected:
        raise SystemExit(f"the live decoder rejected rows of a clean log: {dict(decoder.rejected)}")
    return elapsed, rows


def time_replay(profile, path: Path, chunk: int) -> tuple[float, int]:
    t0 = time.perf_counter()
    rows = sum(len(part) for part in iter_log_chunks(path, chunk, sample_period_s=profile.timing.sample_period_s,
                                                     max_counts_per_sample=encoder_jump_limit(profile),
                                                     max_current_a=current_ref_limit_a(profile)))
    return time.perf_counter() - t0, rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log-s", type=float, default=120.0, help="seconds of 2 kHz log (default 120)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    profile = load_profile()
    period = profile.timing.sample_period_s
    chunk = round(PIECE_S / period)
    robot_log, _ = simulate(profile, tour(args.log_s), seed=0)
    n = int(args.log_s / period)
    robot_log = type(robot_log)(robot_log.time_s[:n], robot_log.current_ref_a[:n], robot_log.encoder_counts[:n])
    result = {"benchmark": "live_decode", "rows": n, "sample_period_s": period, "piece_rows": chunk}
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("csv", "rmlog"):
            path = write_log(Path(tmp) / f"log.{kind}", robot_log, sample_period_s=period)
            data = path.read_bytes()
            if kind == "csv":
                lines = data.splitlines(keepends=True)
                pieces = pieces_of(data, len(lines[0]), [len(line) for line in lines[1:]])
            else:
                pieces = pieces_of(data, 192, [40] * n)
            live = min(time_live(profile, pieces) for _ in range(args.repeats))
            replay = min(time_replay(profile, path, chunk) for _ in range(args.repeats))
            if live[1] != n or replay[1] != n:
                raise SystemExit(f"{kind}: decoded {live[1]} rows live, {replay[1]} by replay, of {n}")
            us_per_row = live[0] / n * 1e6
            result[kind] = {
                "live_rows_per_s": round(n / live[0]),
                "replay_rows_per_s": round(n / replay[0]),
                "ratio_vs_replay": round(replay[0] / live[0], 3),
                "live_us_per_row": round(us_per_row, 3),
                "core_fraction_at_2khz": round(us_per_row * 1e-6 / period, 4),
            }
            print(f"{kind}: live {result[kind]['live_rows_per_s']:,} rows/s, replay "
                  f"{result[kind]['replay_rows_per_s']:,} rows/s, {us_per_row:.2f} us per row live", file=sys.stderr)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
