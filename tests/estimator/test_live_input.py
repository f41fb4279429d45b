"""The live source: a robot log arriving as a byte stream, with what a live link does to it.

The twin's log is the stream. Decoded in arbitrary pieces it must come out exactly as the file
reads; rows that do not parse are dropped and named; lost rows, a restarted clock and an encoder
jump are breaks the run carries on across, with the pose moved on by the encoder travel.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import struct
import subprocess
import threading
import time

import numpy as np
import pytest

from schemas.robot import Pose, RobotStatus, TerrainObservation, TorqueBatch
from rollmap.supervisor import rollmap_command
from services.estimator.live import MAX_BREAKS_IN_A_ROW, Discontinuity, LiveInput, LiveLogDecoder, live_chunks
from services.estimator.logio import (
    CSV_HEADER, RMLOG_HEADER_SIZE, ROW_DTYPE, LogFormatError, rmlog_header, rows_to_log, write_log,
)
from services.estimator.odometry import P_DISTANCE, P_X, P_Y, P_YAW
from services.estimator.pipeline import current_ref_limit_a, encoder_jump_limit
from services.estimator.service import RobotConfig, RobotRun
from services.estimator.twin import simulate, straight_mission

GRAVEL_CR = 0.045  # terrains.toml


@pytest.fixture(scope="module")
def gravel(profile, tmp_path_factory):
    """An 8 m straight at 0.5 m/s on gravel: the log, and its CSV and .rmlog files."""
    robot_log, _ = simulate(profile, straight_mission(0.5, distance_m=8.0), world="gravel", seed=5)
    folder = tmp_path_factory.mktemp("live")
    csv = write_log(folder / "gravel.csv", robot_log)
    rmlog = write_log(folder / "gravel.rmlog", robot_log, sample_period_s=profile.timing.sample_period_s)
    return robot_log, csv, rmlog


def _decoder(profile, rejects=None):
    on_reject = None if rejects is None else (lambda reason, message: rejects.append((reason, message)))
    return LiveLogDecoder("robot-link", profile.timing.sample_period_s, encoder_jump_limit(profile),
                          current_ref_limit_a(profile), on_reject=on_reject)


def _decode_in_pieces(decoder, data: bytes, n_pieces: int, seed: int):
    cuts = np.sort(np.random.default_rng(seed).integers(0, len(data), n_pieces))
    out = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(data)]):
        out += decoder.push(data[a:b])
    return out + decoder.finish()


def _rows(pieces):
    return np.concatenate([p for p in pieces if not isinstance(p, Discontinuity)])


def _breaks(pieces):
    return [p for p in pieces if isinstance(p, Discontinuity)]


@pytest.mark.parametrize("kind", ["csv", "rmlog"])
def test_a_stream_in_arbitrary_pieces_decodes_exactly_as_the_file(profile, gravel, kind):
    robot_log, csv, rmlog = gravel
    data = (csv if kind == "csv" else rmlog).read_bytes()
    pieces = _decode_in_pieces(_decoder(profile), data, n_pieces=2000, seed=1)
    decoded = rows_to_log(_rows(pieces), "robot-link")
    assert _breaks(pieces) == []
    assert np.array_equal(decoded.time_s, robot_log.time_s)
    assert np.array_equal(decoded.current_ref_a, robot_log.current_ref_a)
    assert np.array_equal(decoded.encoder_counts, robot_log.encoder_counts)


def test_rows_that_do_not_parse_are_dropped_counted_and_named(profile, gravel):
    _, csv, _ = gravel
    lines = csv.read_text().splitlines(keepends=True)
    # line numbers in the stream: the header is line 1, lines[k] is line k + 1
    garbled = lines[:10] + ["0.0045,0.1,oops,5,5\n", "\n", "0.0045,0.1\n", "0.0045,nan,0.1,5,5\n"] + lines[14:]
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = _decode_in_pieces(decoder, "".join(garbled).encode(), n_pieces=50, seed=2)
    assert decoder.rejected == {"not_a_number": 1, "empty_line": 1, "field_count": 1, "not_finite": 1}
    assert [r for r, _ in rejects] == ["not_a_number", "empty_line", "field_count", "not_finite"]
    assert "robot-link: line 11, column 'current_ref_right_a': 'oops' is not a number" in rejects[0][1]
    assert "line 12" in rejects[1][1] and "line 13" in rejects[2][1] and "found 2" in rejects[2][1]
    assert "line 14, column 'current_ref_left_a'" in rejects[3][1]
    # Four samples (lines 11-14) never arrived: one break, with the encoder travel across it.
    (gap,) = _breaks(pieces)
    assert gap.reason == "samples_lost" and gap.lost_samples == 4
    rows = _rows(pieces)
    before, after = rows[8], rows[9]  # samples of lines 10 and 15
    assert (gap.before_s, gap.after_s) == (before["time_s"], after["time_s"])
    assert gap.travel_counts == (after["encoder_left_counts"] - before["encoder_left_counts"],
                                 after["encoder_right_counts"] - before["encoder_right_counts"])


def test_noise_without_newlines_is_dropped_and_the_rows_after_it_decode(profile, gravel):
    robot_log, csv, _ = gravel
    lines = csv.read_bytes().splitlines(keepends=True)
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(b"".join(lines[:6]))
    pieces += decoder.push(bytes(range(1, 10)) * 1000)  # 9 kB of line noise with no newline in it
    pieces += decoder.push(b"\n" + b"".join(lines[6:]))
    pieces += decoder.finish()
    assert [r for r, _ in rejects] == ["line_too_long"]  # the newline after it ends that line, not another
    assert "line 7: more than 4096 bytes without a newline" in rejects[0][1]
    assert np.array_equal(_rows(pieces)["time_s"], robot_log.time_s)


def test_an_over_long_line_is_one_rejection_however_it_arrives(profile, gravel):
    """Continuous noise in 4 kB pieces, then the rest of its line: one rejection for the line,
    and the lines after it keep their numbers."""
    robot_log, csv, _ = gravel
    lines = csv.read_bytes().splitlines(keepends=True)
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(b"".join(lines[:6]))
    for _ in range(5):  # 20 kB of noise, line 7
        pieces += decoder.push(b"\x55" * 4096)
    pieces += decoder.push(b"noise ends\n" + b"0.1,oops\n" + b"".join(lines[6:]))  # line 8 is bad
    pieces += decoder.finish()
    assert [r for r, _ in rejects] == ["line_too_long", "field_count"]
    assert decoder.rejected == {"line_too_long": 1, "field_count": 1}
    assert "robot-link: line 7: more than 4096 bytes" in rejects[0][1] and "robot-link: line 8: " in rejects[1][1]
    assert np.array_equal(_rows(pieces)["time_s"], robot_log.time_s)


def test_a_stream_ending_inside_an_over_long_line_adds_no_rejection(profile):
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    decoder.push((CSV_HEADER + "\n0.0,0.1,0.1,0,0\n").encode())
    decoder.push(b"x" * 5000)
    assert decoder.push(b"y" * 100) == [] and decoder.finish() == []
    assert decoder.rejected == {"line_too_long": 1}


def _csv_stream(rows) -> bytes:
    return (CSV_HEADER + "\n" + "".join(f"{t!r},{a!r},{b!r},{c},{d}\n" for t, a, b, c, d in rows)).encode()


def test_a_lone_row_with_a_time_far_beyond_the_clock_is_dropped_and_named_and_one_sample_is_lost(profile):
    """1e306 s between two rows that follow on from each other is line noise, not two breaks: the
    row is dropped and named, and the row after it is one sample lost. The decoder holds a row that
    breaks continuity back until the next one arrives (here, the end of the stream)."""
    period = profile.timing.sample_period_s
    rows = [(k * period, 0.1, 0.1, k, k) for k in range(4)]
    rows[2] = (1e306, 0.1, 0.1, 9102313, 2)  # line 4
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pushed = decoder.push(_csv_stream(rows))
    assert [len(p) for p in pushed] == [2]  # line 5 waits: is it a break, or is line 6 one?
    pieces = pushed + decoder.finish()
    assert rejects == [("out_of_sequence", f"robot-link: line 4: time 1e+306 s, counts (9102313, 2): out of sequence "
                        f"between the rows before and after it (t={period!r} s and t={3 * period!r} s), which "
                        "follow on from each other")]
    (gap,) = _breaks(pieces)
    assert (gap.reason, gap.at, gap.lost_samples, gap.travel_counts) == ("samples_lost", "line 5", 1, (2, 2))
    assert _rows(pieces)["time_s"].tolist() == [0.0, period, 3 * period]


def test_a_binary_row_with_a_time_far_beyond_the_clock_is_dropped_and_named(profile):
    period = profile.timing.sample_period_s
    rows = np.zeros(5, ROW_DTYPE)
    rows["time_s"] = np.arange(5) * period
    rows["time_s"][2] = 1e306
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(rmlog_header(period, None) + rows.tobytes()) + decoder.finish()
    assert [r for r, _ in rejects] == ["out_of_sequence"] and "row 3: time 1e+306 s" in rejects[0][1]
    assert [(b.reason, b.at, b.lost_samples) for b in _breaks(pieces)] == [("samples_lost", "row 4", 1)]
    assert _rows(pieces)["time_s"].tolist() == [0.0, period, 3 * period, 4 * period]


def test_a_step_too_many_periods_to_count_is_a_time_step_without_travel(profile):
    """Two garbled rows in a row are no lone row: breaks. 6.5e162 s rounds to a whole number of
    periods, but one beyond 2**53 counts nothing, so it bounds no encoder increment either."""
    period = profile.timing.sample_period_s
    rows = [(k * period, 0.1, 0.1, k, k) for k in range(5)]
    rows[2] = (6.534189219477724e+162, 0.1, 0.1, 9102313, 102315)
    rows[3] = (1e306, 0.1, 0.1, 9102313, 102315)
    decoder = _decoder(profile)
    breaks = _breaks(decoder.push(_csv_stream(rows)) + decoder.finish())
    assert [(b.reason, b.at, b.lost_samples, b.travel_counts) for b in breaks] == [
        ("time_step", "line 4", 0, None), ("time_step", "line 5", 0, None), ("time_not_increasing", "line 6", 0, None)]


def test_counts_outside_int64_and_digits_only_python_reads_are_not_numbers(profile):
    """As a replay refuses them: a count beyond int64, digit-group underscores, Arabic-Indic digits."""
    period = profile.timing.sample_period_s
    text = _csv_stream([(0.0, 0.1, 0.1, 0, 0)]) + (
        f"{period!r},0.1,0.1,99999999999999999999,1\n"
        f"{period!r},0.1,0.1,1_0,1\n"
        f"{period!r},0.1,0.1,1,\u0661\n"
        f"{period!r},0.1,1_0.5,1,1\n"
        f"{period!r},0.1,0.1,1,1\n"
    ).encode()
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(text)
    assert decoder.rejected == {"not_a_number": 4}
    assert [m for _, m in rejects] == [
        "robot-link: line 3, column 'encoder_left_counts': '99999999999999999999' is not an integer count "
        "(count out of int64 range)",
        "robot-link: line 4, column 'encoder_left_counts': '1_0' is not an integer count",
        "robot-link: line 5, column 'encoder_right_counts': '\u0661' is not an integer count",
        "robot-link: line 6, column 'current_ref_right_a': '1_0.5' is not a number",
    ]
    assert _rows(pieces)["encoder_left_counts"].tolist() == [0, 1]


def test_a_negative_time_is_dropped_and_named(profile):
    """Every message a robot publishes has time_s >= 0, so a row before time 0 would end the run when
    its torque batch or pose is built: it is dropped at input, CSV line or binary row named."""
    period = profile.timing.sample_period_s
    rows = [(-period, 0.1, 0.1, 0, 0)] + [(k * period, 0.1, 0.1, k, k) for k in range(4)]
    rejects: list[tuple[str, str]] = []
    pieces = _decoder(profile, rejects).push(_csv_stream(rows))
    assert rejects == [("negative_time", f"robot-link: line 2, column 'time_s': time {-period!r} s is negative: "
                                         "robot time starts at 0 s")]
    assert not _breaks(pieces) and np.concatenate(pieces)["time_s"].tolist() == [k * period for k in range(4)]
    rejects.clear()
    _decoder(profile, rejects).push(rmlog_header(period, None) + np.array(rows, dtype=ROW_DTYPE).tobytes())
    assert [m for _, m in rejects] == [f"robot-link: row 1, column 'time_s': time {-period!r} s is negative: "
                                       "robot time starts at 0 s"]


def test_a_current_reference_beyond_the_plausible_is_dropped_and_named(profile):
    """1e100 A is finite; the estimator's features would overflow on it. Refused at input, CSV
    line or binary row and column named, like any row that does not parse."""
    period = profile.timing.sample_period_s
    limit_a = current_ref_limit_a(profile)
    assert limit_a == 40.0  # ten times the paper robot's 4 A motor current limit
    rows = [(k * period, 0.1, 0.1, k, k) for k in range(5)]
    rows[2] = (2 * period, 1e100, 0.1, 2, 2)
    rows[3] = (3 * period, 0.1, -40.5, 3, 3)
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(_csv_stream(rows)) + decoder.finish()
    assert decoder.rejected == {"current_out_of_range": 2}
    assert [m for _, m in rejects] == [
        "robot-link: line 4, column 'current_ref_left_a': current reference 1e+100 A is beyond the plausible "
        "magnitude of 40 A",
        "robot-link: line 5, column 'current_ref_right_a': current reference -40.5 A is beyond the plausible "
        "magnitude of 40 A",
    ]
    (gap,) = _breaks(pieces)
    assert (gap.reason, gap.at, gap.lost_samples, gap.travel_counts) == ("samples_lost", "line 6", 2, (3, 3))

    binary = np.array(rows, dtype=ROW_DTYPE)
    rejects.clear()
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(rmlog_header(period, None) + binary.tobytes()) + decoder.finish()
    assert [m for _, m in rejects] == [
        "robot-link: row 3, column 'current_ref_left_a': current reference 1e+100 A is beyond the plausible "
        "magnitude of 40 A",
        "robot-link: row 4, column 'current_ref_right_a': current reference -40.5 A is beyond the plausible "
        "magnitude of 40 A",
    ]
    assert _rows(pieces)["time_s"].tolist() == [0.0, period, 4 * period]


def test_an_encoder_count_wrapping_int64_is_an_encoder_jump_without_travel(profile):
    """0 -> -2**63 in one period: the int64 difference wraps to -2**63 and its abs() too, so only
    a wrap-proof comparison sees the jump."""
    period = profile.timing.sample_period_s
    rows = [(0.0, 0.1, 0.1, 0, 0), (period, 0.1, 0.1, -2**63, 1), (2 * period, 0.1, 0.1, -2**63 + 1, 2)]
    pieces = _decoder(profile).push(_csv_stream(rows))
    (jump,) = _breaks(pieces)
    assert (jump.reason, jump.at, jump.travel_counts) == ("encoder_jump", "line 3", None)
    assert [len(p) for p in pieces if not isinstance(p, Discontinuity)] == [1, 2]


def test_a_binary_stream_cut_inside_a_row_keeps_the_whole_rows(profile, gravel):
    robot_log, _, rmlog = gravel
    rejects: list[tuple[str, str]] = []
    decoder = _decoder(profile, rejects)
    pieces = decoder.push(rmlog.read_bytes()[:-10]) + decoder.finish()
    assert np.array_equal(_rows(pieces)["time_s"], robot_log.time_s[:-1])
    assert rejects == [("truncated_row", f"robot-link: row {len(robot_log)}: the stream ended 30 bytes into a "
                        "40-byte row")]


def test_a_restarted_clock_and_an_impossible_encoder_jump_are_breaks_without_travel(profile):
    period = profile.timing.sample_period_s
    limit = encoder_jump_limit(profile)
    header = "time_s,current_ref_left_a,current_ref_right_a,encoder_left_counts,encoder_right_counts\n"
    rows = [(k * period, 0.1, 0.1, 10 * k, 10 * k) for k in range(5)]
    rows += [(5 * period, 0.1, 0.1, 40 + limit + 1, 50)]  # one period on, left wheel jumps too far
    rows += [(0.0, 0.1, 0.1, 0, 0), (period, 0.1, 0.1, 3, 3)]  # the microcontroller restarted
    text = header + "".join(f"{t!r},{a},{b},{c},{d}\n" for t, a, b, c, d in rows)
    pieces = _decoder(profile).push(text.encode())
    jump, reset = _breaks(pieces)
    assert jump.reason == "encoder_jump" and jump.travel_counts is None and jump.lost_samples == 0
    assert reset.reason == "time_not_increasing" and reset.travel_counts is None
    assert [len(p) for p in pieces if not isinstance(p, Discontinuity)] == [5, 1, 2]


def test_a_stream_that_is_not_a_robot_log_is_an_error_naming_it(profile):
    with pytest.raises(LogFormatError, match="robot-link: line 1: missing column 'encoder_left_counts'"):
        _decoder(profile).push(b"time_s,current_ref_left_a,current_ref_right_a,speed\n0,0,0,0\n")
    with pytest.raises(LogFormatError, match="robot-link: line 1: the stream ended before the header"):
        _decoder(profile).finish()


def _run_over(profile, pieces, chunk_samples=100):
    run = RobotRun(profile, RobotConfig("r1", "run-live"), None)
    messages = []
    for piece in pieces:
        if isinstance(piece, Discontinuity):
            messages += run.resync(piece)
            continue
        for start in range(0, len(piece), chunk_samples):
            part = rows_to_log(piece[start:start + chunk_samples], "robot-link")
            messages += run.feed(part.time_s, part.current_ref_a, part.encoder_counts)
    messages += run.finish()
    return run, {kind: [m for k, m in messages if k == kind] for kind in ("observation", "pose", "status", "torque")}


def _torque_series(batches: list[bytes]) -> dict[float, np.ndarray]:
    """{sample time rounded to 0.1 us: rolling torque (left, right)} over a run's TorqueBatches."""
    out = {}
    for batch in map(TorqueBatch.from_bytes, batches):
        for k, torque in enumerate(batch.torque_nm):
            out[round(batch.start_time_s + k * batch.sample_period_s, 7)] = torque
    return out


def test_the_run_carries_on_across_lost_samples_with_the_pose_moved_by_the_encoder_travel(profile, gravel):
    robot_log, csv, _ = gravel
    lines = csv.read_text().splitlines(keepends=True)
    lost = slice(len(lines) // 2, len(lines) // 2 + 200)  # 0.1 s at 0.5 m/s: 5 cm of cruise
    whole_run, whole = _run_over(profile, _decode_in_pieces(_decoder(profile), "".join(lines).encode(), 100, 3))
    cut_pieces = _decode_in_pieces(_decoder(profile), "".join(lines[:lost.start] + lines[lost.stop:]).encode(), 100, 3)
    (gap,) = _breaks(cut_pieces)
    cut_run, cut = _run_over(profile, cut_pieces)

    end_whole, end_cut = Pose.model_validate_json(whole["pose"][-1]), Pose.model_validate_json(cut["pose"][-1])
    assert end_whole.x_m == pytest.approx(8.0, abs=0.08)  # 1 % of distance
    # The 5 cm driven while the rows were lost are in the pose and in the distance driven.
    assert abs(end_cut.x_m - end_whole.x_m) < 1e-3 and abs(end_cut.y_m - end_whole.y_m) < 1e-3
    assert end_cut.distance_since_fix_m == pytest.approx(end_whole.distance_since_fix_m, abs=1e-3)
    assert cut_run.samples_seen == whole_run.samples_seen - 200 == len(robot_log) - 200

    observations = [TerrainObservation.model_validate_json(m) for m in cut["observation"]]
    assert len(observations) >= len(whole["observation"]) - 2  # at most the windows around the gap
    for o in observations:
        assert o.cr == pytest.approx(GRAVEL_CR, rel=0.10)  # the restarted observers settle outside windows
        assert o.t_end_s <= gap.before_s or o.t_start_s >= gap.after_s  # no window spans the gap
    # The observers restart in steady state at the speed over the gap: the torque after it follows
    # the unbroken run's within half the cruise torque (0.055 N m here; started at rest, 5.5 N m).
    whole_torque, cut_torque = _torque_series(whole["torque"]), _torque_series(cut["torque"])
    after = [t for t in cut_torque if gap.after_s <= t < gap.after_s + 0.5]
    assert len(after) == 1000
    cruise_nm = GRAVEL_CR * profile.body.wheel_radius_m * profile.normal_load_n("left")
    assert max(np.abs(cut_torque[t] - whole_torque[t]).max() for t in after) < cruise_nm / 2
    statuses = [RobotStatus.model_validate_json(m) for m in cut["status"]]
    assert [s.detail for s in statuses if "discontinuity" in s.detail] == [
        f"input discontinuity (1 so far): {gap.describe()}"]


def test_chunks_come_as_the_link_delivers_them_and_a_stop_ends_a_silent_link(profile, gravel, tmp_path):
    robot_log, csv, _ = gravel
    fifo = tmp_path / "link"
    os.mkfifo(fifo)
    data = csv.read_bytes()
    first_part = data[: data.index(b"\n", len(data) // 4) + 1]
    n_first = first_part.count(b"\n") - 1  # rows after the header
    stop = threading.Event()

    def link():  # writes a quarter of the log in bursts, then stays silent with the FIFO open
        with open(fifo, "wb", buffering=0) as fh:
            for k in range(0, len(first_part), 4096):
                fh.write(first_part[k:k + 4096])
                time.sleep(0.001)
            stop.wait(30)

    writer = threading.Thread(target=link)
    writer.start()
    try:
        chunks = live_chunks(LiveInput(str(fifo)), _decoder(profile), 100, stop)
        got, n_got = [], 0
        for chunk in chunks:
            got.append(chunk)
            n_got += len(chunk[0])
            if n_got == n_first:
                stop.set()  # everything sent has arrived, in spite of the partial chunks
        assert all(not isinstance(c, Discontinuity) and 0 < len(c[0]) <= 100 for c in got)
        assert np.array_equal(np.concatenate([c[0] for c in got]), robot_log.time_s[:n_first])
        assert np.array_equal(np.vstack([c[2] for c in got]), robot_log.encoder_counts[:n_first])
    finally:
        stop.set()
        writer.join(timeout=10)


def test_an_input_that_cannot_be_opened_is_an_error_naming_it(tmp_path, free_port):
    with pytest.raises(OSError, match=f"--live-input tcp:127.0.0.1:{free_port}: Connection refused"):
        LiveInput(f"tcp:127.0.0.1:{free_port}")
    with pytest.raises(OSError, match="--live-input .*missing: No such file"):
        LiveInput(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="expected tcp:HOST:PORT"):
        LiveInput("tcp:7447")


def test_a_link_reset_ends_the_stream_as_a_close_does(profile, gravel, caplog):
    """A bridge that resets the TCP connection (RST, not FIN) after its rows: every row arrives,
    the reader ends as at a clean close, and the log says the link was reset."""
    robot_log, csv, _ = gravel
    n_rows = 2000
    part = b"".join(csv.read_bytes().splitlines(keepends=True)[:1 + n_rows])  # the header, then the rows
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(10)

        every_row_read = threading.Event()

        def bridge():
            connection, _ = server.accept()
            connection.sendall(part)
            every_row_read.wait(timeout=10)  # a reset discards what the reader has not read yet
            connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            connection.close()

        writer = threading.Thread(target=bridge)
        writer.start()
        chunks, n_read = [], 0
        with caplog.at_level(logging.WARNING, logger="services.estimator.live"):
            for chunk in live_chunks(LiveInput(f"tcp:127.0.0.1:{server.getsockname()[1]}"), _decoder(profile), 100,
                                     threading.Event()):
                chunks.append(chunk)
                n_read += len(chunk[0])
                if n_read == n_rows:
                    every_row_read.set()
        writer.join(timeout=10)
    assert np.array_equal(np.concatenate([c[0] for c in chunks]), robot_log.time_s[:n_rows])
    assert any("the link was reset (Connection reset by peer)" in r.getMessage() for r in caplog.records)


def test_an_io_error_of_the_device_ends_the_stream_and_the_rows_before_it_are_kept(profile, gravel, tmp_path,
                                                                                    monkeypatch):
    """A USB serial device unplugged reads EIO: the end of the stream, after the rows it sent."""
    robot_log, csv, _ = gravel
    path = tmp_path / "ttyACM0"
    n_rows = 1000
    path.write_bytes(b"".join(csv.read_bytes().splitlines(keepends=True)[:1 + n_rows]))  # under one read
    live_input = LiveInput(str(path))
    real_read = os.read
    reads = []

    def read(fd, n):  # the device's first read gets the rows, the next one fails as an unplugged one does
        if fd == live_input.fd:
            reads.append(n)
            if len(reads) > 1:
                raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real_read(fd, n)

    monkeypatch.setattr(os, "read", read)
    chunks = list(live_chunks(live_input, _decoder(profile), 100, threading.Event()))
    assert len(reads) == 2
    assert np.array_equal(np.concatenate([c[0] for c in chunks]), robot_log.time_s[:n_rows])


def test_after_the_clock_went_back_poses_and_statuses_follow_the_new_clock(profile):
    """The microcontroller restarts 100 s into its run: without restarting the schedules, the run
    would send no pose and no periodic status until its new clock passed 100 s."""
    period = profile.timing.sample_period_s
    rows = [(100 + k * period, 0.1, 0.1, 0, 0) for k in range(2000)]  # 1 s at rest, then the restart
    rows += [(k * period, 0.1, 0.1, 0, 0) for k in range(6000)]  # 3 s at rest on the new clock
    decoder = _decoder(profile)
    _, messages = _run_over(profile, decoder.push(_csv_stream(rows)) + decoder.finish())
    pose_times = [Pose.model_validate_json(m).time_s for m in messages["pose"]]
    after = [t for t in pose_times if t < 100]
    assert len(after) == 60 and after[-1] == pytest.approx(3.0, abs=period)  # 20 Hz on the new clock
    statuses = [RobotStatus.model_validate_json(m) for m in messages["status"]]
    # every 2 s on the new clock, at the end of the 50 ms chunk that reaches it
    assert [s.time_s for s in statuses if s.time_s < 100] == [pytest.approx(2.05, abs=period)]


def _end_state(run: RobotRun) -> tuple[float, float, float, float]:
    """(x_m, y_m, yaw_rad, distance_m) of the run's dead reckoning at its last sample."""
    state = run.estimator.odometry.state
    return float(state[P_X]), float(state[P_Y]), float(state[P_YAW]), float(state[P_DISTANCE])


GARBLED_AT_4_S = [  # the reviewer's rows of a live link, in place of the 2 kHz row at t = 4.0 s (line 8002)
    b"1e306,0.36,0.38,9102313,102315\n",
    b"6.534189219477724e+162,0.36,0.38,9102313,102315\n",  # rounds to a whole number of periods
]


@pytest.mark.parametrize("garbled, rejected, reasons", [
    ([GARBLED_AT_4_S[0]], 1, ["samples_lost"]),
    ([GARBLED_AT_4_S[1]], 1, ["samples_lost"]),
    (GARBLED_AT_4_S[::-1], 0, ["time_step", "time_step", "time_not_increasing"]),  # two in a row: breaks
], ids=["1e306", "6.5e162", "both-in-a-row"])
def test_a_garbled_time_and_count_do_not_move_the_pose(profile, gravel, garbled, rejected, reasons):
    """A garbled row's counts (9 M counts, a wheel turning 70 m in no time) must never be the travel
    across a gap: on the twin's 8 m straight the run ends where the clean run does."""
    _, csv, _ = gravel
    lines = csv.read_bytes().splitlines(keepends=True)
    assert lines[8001].startswith(b"4.0,")
    clean_run, _ = _run_over(profile, _decode_in_pieces(_decoder(profile), b"".join(lines), 100, 4))
    decoder = _decoder(profile)
    pieces = _decode_in_pieces(decoder, b"".join(lines[:8001] + garbled + lines[8001 + len(garbled):]), 100, 4)
    assert decoder.rejected == ({"out_of_sequence": rejected} if rejected else {})
    assert [b.reason for b in _breaks(pieces)] == reasons
    assert [b.travel_counts is None for b in _breaks(pieces)] == [r != "samples_lost" for r in reasons]
    run, _ = _run_over(profile, pieces)
    x, y, yaw, distance = _end_state(run)
    x0, y0, yaw0, distance0 = _end_state(clean_run)
    assert x0 == pytest.approx(8.0, abs=0.08) and distance0 == pytest.approx(8.0, abs=0.08)
    # the travel of the 1 or 2 rows lost is 0.5 m/s x 1.5 ms at most, when it is unknown
    assert abs(x - x0) < 1e-3 and abs(y - y0) < 1e-3 and abs(yaw - yaw0) < 1e-3 and abs(distance - distance0) < 1e-3


def _write_fifo(path, data: bytes, piece_bytes: int = 4096) -> threading.Thread:
    """A writer thread feeding ``data`` to the FIFO at ``path`` in pieces, then closing it."""
    def link():
        with open(path, "wb", buffering=0) as fh:
            for k in range(0, len(data), piece_bytes):
                try:
                    fh.write(data[k:k + piece_bytes])
                except BrokenPipeError:  # the reader gave up on the stream
                    return
                time.sleep(0.001)

    writer = threading.Thread(target=link)
    writer.start()
    return writer


def _other_tick(robot_log, kind: str):
    """The twin's log as a robot ticking at 1 kHz (every other row) or at 3 kHz (times scaled by 2/3)."""
    if kind == "1kHz":
        return robot_log.time_s[::2], robot_log.current_ref_a[::2], robot_log.encoder_counts[::2]
    return robot_log.time_s * (2 / 3), robot_log.current_ref_a, robot_log.encoder_counts


@pytest.mark.parametrize("kind, measured", [("1kHz", "0.001"), ("3kHz", "0.000333333")])
def test_a_stream_at_another_tick_rate_is_one_error_naming_both_periods(profile, gravel, tmp_path, kind, measured):
    """1 kHz rows into the 2 kHz profile: every row one sample lost (a new estimator and a status
    per row); 3 kHz rows: within the observers' tolerance, so no break, but the wrong period."""
    robot_log, _, _ = gravel
    time_s, current_ref_a, counts = _other_tick(robot_log, kind)
    data = _csv_stream(zip(time_s.tolist(), current_ref_a[:, 0].tolist(), current_ref_a[:, 1].tolist(),
                           counts[:, 0].tolist(), counts[:, 1].tolist()))
    fifo = tmp_path / "link"
    os.mkfifo(fifo)
    writer = _write_fifo(fifo, data)
    got = []
    try:
        with pytest.raises(LogFormatError) as error:
            got.extend(live_chunks(LiveInput(str(fifo)), _decoder(profile), 100, threading.Event()))
    finally:
        writer.join(timeout=10)
    assert str(error.value) == (f"robot-link: line 12: time step {measured} s in 10 rows in a row, not the profile's "
                                "sample_period_s 0.0005 s: the stream ticks at another rate than the profile's")
    assert len([c for c in got if isinstance(c, Discontinuity)]) <= (9 if kind == "1kHz" else 0)


def test_a_binary_stream_that_lost_a_byte_ends_with_an_error_after_a_bounded_run_of_breaks(profile, gravel):
    """Over TCP, one byte of row 2001 lost: every later row is read shifted. The 2000 rows before
    arrive exactly; then, instead of breaks to the end of the stream, one error."""
    robot_log, _, rmlog = gravel
    data = rmlog.read_bytes()
    cut = RMLOG_HEADER_SIZE + 2000 * ROW_DTYPE.itemsize + 17
    stream = rmlog_header(profile.timing.sample_period_s, None) + data[RMLOG_HEADER_SIZE:cut] + data[cut + 1:]
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(10)

        def bridge():
            connection, _ = server.accept()
            with connection:
                try:
                    for k in range(0, len(stream), 8192):
                        connection.sendall(stream[k:k + 8192])
                        time.sleep(0.001)
                except OSError:  # the reader closed the link on its error
                    pass

        writer = threading.Thread(target=bridge)
        writer.start()
        got = []
        try:
            with pytest.raises(LogFormatError, match=r"row \d+: stream lost alignment: (50 breaks in continuity|\d+ "
                               "unreadable rows) in a row. A .rmlog row is a fixed 40-byte slice, so a byte lost or "
                               "added on the link shifts every row after it: .rmlog needs a byte-exact transport"):
                got.extend(live_chunks(LiveInput(f"tcp:127.0.0.1:{server.getsockname()[1]}"), _decoder(profile),
                                       100, threading.Event()))
        finally:
            writer.join(timeout=10)
    chunks = [c for c in got if not isinstance(c, Discontinuity)]
    assert np.array_equal(np.concatenate([c[0] for c in chunks])[:2000], robot_log.time_s[:2000])
    assert len(got) - len(chunks) < MAX_BREAKS_IN_A_ROW
    assert sum(len(c[0]) for c in chunks) < 2000 + 2 * MAX_BREAKS_IN_A_ROW  # of the 32,000 rows in the stream


@pytest.mark.parametrize("kind", ["1kHz-csv", "rmlog-lost-a-byte"])
def test_the_robot_exits_2_with_one_error_line_on_a_stream_it_cannot_use(profile, gravel, tmp_path, kind):
    """The whole command: ``rollmap robot --source live`` on standard input, a Zenoh peer of its own."""
    robot_log, _, rmlog = gravel
    if kind == "1kHz-csv":
        time_s, current_ref_a, counts = _other_tick(robot_log, "1kHz")
        stream = _csv_stream(zip(time_s.tolist(), current_ref_a[:, 0].tolist(), current_ref_a[:, 1].tolist(),
                                 counts[:, 0].tolist(), counts[:, 1].tolist()))
        expected = "rollmap robot: stdin: line 12: time step 0.001 s in 10 rows in a row, not the profile's"
    else:
        data = rmlog.read_bytes()
        cut = RMLOG_HEADER_SIZE + 2000 * ROW_DTYPE.itemsize + 17
        stream = rmlog_header(profile.timing.sample_period_s, None) + data[RMLOG_HEADER_SIZE:cut] + data[cut + 1:]
        expected = "rollmap robot: stdin: row "
    peer = tmp_path / "peer.json5"
    peer.write_text('{mode: "peer", scouting: {multicast: {enabled: false}, gossip: {enabled: false}}, '
                    'listen: {endpoints: []}, transport: {shared_memory: {enabled: false}}}')
    done = subprocess.run(rollmap_command("robot", "--id", "r1", "--source", "live", "--live-input", "-",
                                          "--zenoh-config", str(peer), "--outbox", str(tmp_path / "r1.sqlite"),
                                          "--drain-timeout", "1"),
                          input=stream, capture_output=True, timeout=120)
    assert done.returncode == 2, done.stderr.decode()[-2000:]
    errors = [line for line in done.stderr.decode().splitlines() if line.startswith("rollmap robot: ")]
    assert len(errors) == 1 and errors[0].startswith(expected), errors
    assert not done.stdout
    if kind != "1kHz-csv":
        assert "stream lost alignment" in errors[0]


def test_breaks_are_logged_and_sent_as_statuses_for_the_first_ones_then_every_1000th(profile, gravel, caplog):
    """A link losing one row in five for 4 s: 1,600 breaks, the pose carried across each by the
    encoder travel; 21 warnings and 21 discontinuity statuses (the first 20 and the 1000th)."""
    _, csv, _ = gravel
    lines = csv.read_bytes().splitlines(keepends=True)[:8001]
    lossy = [line for k, line in enumerate(lines) if k == 0 or k % 5]
    clean_run, _ = _run_over(profile, _decode_in_pieces(_decoder(profile), b"".join(lines), 100, 5))
    pieces = _decode_in_pieces(_decoder(profile), b"".join(lossy), 100, 5)
    assert len(_breaks(pieces)) == 1600 - 1  # the last row (line 8001) is lost too: no break after it
    with caplog.at_level(logging.WARNING, logger="services.estimator.service"):
        run, messages = _run_over(profile, pieces)
    warnings = [r.getMessage() for r in caplog.records if "discontinuity" in r.getMessage()]
    statuses = map(RobotStatus.model_validate_json, messages["status"])
    details = [s.detail for s in statuses if "discontinuity" in s.detail]
    assert len(warnings) == len(details) == 21 and run.discontinuities == 1599
    assert details[-1].startswith("input discontinuity (1000 so far): samples_lost at line ")
    assert "live input discontinuity (1000 so far): samples_lost" in warnings[-1]
    x, y, yaw, distance = _end_state(run)
    x0, y0, yaw0, distance0 = _end_state(clean_run)
    assert distance0 == pytest.approx(1.59, abs=0.01)  # 4 s accelerating from rest
    assert abs(x - x0) < 2e-3 and abs(y - y0) < 2e-3 and abs(yaw - yaw0) < 2e-3 and abs(distance - distance0) < 2e-3
