"""The robot log format: exact round trips and one clear error per kind of bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from services.estimator.logio import (
    CSV_COLUMNS, CSV_HEADER, RMLOG_HEADER_SIZE, RMLOG_MAGIC, ROW_DTYPE, LogFormatError, RobotLog, iter_log_chunks,
    read_log, rmlog_header, write_log,
)

TS = 0.0005


def _log(n: int = 500, seed: int = 1) -> RobotLog:
    rng = np.random.default_rng(seed)
    counts = np.cumsum(rng.integers(-1, 4, size=(n, 2)), axis=0).astype(np.int64)
    return RobotLog(
        time_s=np.arange(n) * TS,
        current_ref_a=rng.normal(0.2, 0.05, size=(n, 2)),
        encoder_counts=counts,
        source="test",
    )


def _same(a: RobotLog, b: RobotLog) -> bool:
    return (
        np.array_equal(a.time_s, b.time_s)
        and np.array_equal(a.current_ref_a, b.current_ref_a)
        and np.array_equal(a.encoder_counts, b.encoder_counts)
    )


@pytest.mark.parametrize("suffix", ["csv", "rmlog"])
def test_round_trip_is_exact(tmp_path, suffix):
    log = _log()
    path = write_log(tmp_path / f"log.{suffix}", log)
    back = read_log(path, sample_period_s=TS, max_counts_per_sample=3)
    assert _same(log, back)
    assert back.source == str(path)


def test_binary_is_detected_by_content_not_suffix(tmp_path):
    log = _log()
    path = write_log(tmp_path / "log.rmlog", log)
    renamed = path.rename(tmp_path / "log.dat")
    assert _same(log, read_log(renamed))


def test_binary_layout_matches_the_documented_header(tmp_path):
    log = _log(10)
    path = write_log(tmp_path / "log.rmlog", log, sample_period_s=TS)
    raw = path.read_bytes()
    assert raw[:7] == RMLOG_MAGIC and raw[7] == 1
    period, wheels, fields, header_size, rows = struct.unpack_from("<dHHIQ", raw, 8)
    assert (period, wheels, fields, header_size, rows) == (TS, 2, 5, RMLOG_HEADER_SIZE, 10)
    assert raw[32:60].rstrip(b"\x00") == b"time_s" and raw[60:64].rstrip(b"\x00") == b"<f8"
    body = np.frombuffer(raw, dtype=ROW_DTYPE, offset=header_size)
    assert np.array_equal(body["encoder_right_counts"], log.encoder_counts[:, 1])
    assert len(raw) == RMLOG_HEADER_SIZE + 40 * 10


def test_streamed_binary_with_unknown_row_count(tmp_path):
    log = _log(50)
    path = tmp_path / "stream.rmlog"
    rows = np.empty(50, dtype=ROW_DTYPE)
    rows["time_s"] = log.time_s
    rows["current_ref_left_a"], rows["current_ref_right_a"] = log.current_ref_a.T
    rows["encoder_left_counts"], rows["encoder_right_counts"] = log.encoder_counts.T
    path.write_bytes(rmlog_header(TS, None) + rows.tobytes())
    assert _same(log, read_log(path))


@pytest.mark.parametrize("suffix", ["csv", "rmlog"])
def test_chunks_join_to_the_whole_log(tmp_path, suffix):
    log = _log(1001)
    path = write_log(tmp_path / f"log.{suffix}", log)
    chunks = list(iter_log_chunks(path, 128, sample_period_s=TS))
    assert [len(c) for c in chunks] == [128] * 7 + [105]
    assert _same(log, RobotLog.concatenate(chunks))


def _csv(tmp_path, lines: list[str], header: str = CSV_HEADER):
    path = tmp_path / "bad.csv"
    path.write_text("\n".join([header, *lines]) + "\n")
    return path


GOOD = ["0.0,0.1,0.1,0,0", "0.0005,0.1,0.1,1,1", "0.001,0.1,0.1,2,2", "0.0015,0.1,0.1,3,3"]


def _error(path, **kw) -> str:
    with pytest.raises(LogFormatError) as exc:
        read_log(path, **kw)
    msg = str(exc.value)
    assert str(path) in msg
    return msg


def test_missing_column(tmp_path):
    header = "time_s,current_ref_left_a,current_ref_right_a,encoder_left_counts"
    msg = _error(_csv(tmp_path, ["0.0,0.1,0.1,0"], header=header))
    assert "line 1" in msg and "missing column 'encoder_right_counts'" in msg


def test_wrong_header(tmp_path):
    header = "time,current_ref_left_a,current_ref_right_a,encoder_left_counts,encoder_right_counts"
    msg = _error(_csv(tmp_path, GOOD, header=header))
    assert "line 1" in msg and "'time_s'" in msg


@pytest.mark.parametrize(
    ("row", "text", "needles"),
    [
        (2, "0.001,0.1,abc,2,2", ("line 4, column 'current_ref_right_a'", "'abc' is not a number")),
        (1, "0.0005,0.1,0.1,1.5,1", ("line 3, column 'encoder_left_counts'", "not an integer count")),
        (3, "0.0015,0.1,0.1,3", ("line 5", "found 4")),
        (1, "0.0005,nan,0.1,1,1", ("line 3, column 'current_ref_left_a'", "not finite")),
        (1, "0.0005,inf,0.1,1,1", ("line 3, column 'current_ref_left_a'", "not finite")),
        (0, "-inf,0.1,0.1,0,0", ("line 2, column 'time_s'", "not finite")),
        (0, "-0.0005,0.1,0.1,0,0", ("line 2, column 'time_s': time -0.0005 s is negative: robot time starts at 0 s",)),
        (2, "0.0005,0.1,0.1,2,2", ("line 4, column 'time_s'", "time 0.0005 s is not after the previous "
                                                             "sample's 0.0005 s (time must strictly increase)")),
        (2, "0.001,0.1,0.1,99999999999999999999,2", ("line 4, column 'encoder_left_counts'",
                                                     "'99999999999999999999' is not an integer count "
                                                     "(count out of int64 range)")),
        (2, "0.001,0.1,0.1,1_0,2", ("line 4, column 'encoder_left_counts': '1_0' is not an integer count",)),
        (2, "0.001,0.1,0.1,2,\u0662", ("line 4, column 'encoder_right_counts': '\u0662' is not an integer count",)),
        (2, "0.001,1_0.5,0.1,2,2", ("line 4, column 'current_ref_left_a': '1_0.5' is not a number",)),
    ],
)
def test_bad_csv_cell_names_line_and_column(tmp_path, row, text, needles):
    lines = list(GOOD)
    lines[row] = text
    msg = _error(_csv(tmp_path, lines))
    for needle in needles:
        assert needle in msg


def test_a_bad_count_in_a_later_chunk_names_its_line_in_the_file(tmp_path):
    """Not the chunk-relative, 0-based row of numpy's own message."""
    lines = [f"{k * TS!r},0.1,0.1,{k},{k}" for k in range(10)]
    lines[7] = f"{7 * TS!r},0.1,0.1,99999999999999999999,7"
    path = _csv(tmp_path, lines)
    with pytest.raises(LogFormatError) as exc:
        list(iter_log_chunks(path, 3))
    assert str(exc.value) == (f"{path}: line 9, column 'encoder_left_counts': '99999999999999999999' is not an "
                              "integer count (count out of int64 range)")


@pytest.mark.parametrize(("line_no", "column"), [(1, "time_s"), (3, "current_ref_right_a"), (5, "encoder_right_counts")])
def test_a_byte_that_is_not_utf8_names_its_line_and_column(tmp_path, line_no, column):
    raw = [line.encode() for line in (CSV_HEADER, *GOOD)]
    fields = raw[line_no - 1].split(b",")
    k = CSV_COLUMNS.index(column)
    fields[k] += b"\xff"
    raw[line_no - 1] = b",".join(fields)
    path = tmp_path / "bad.csv"
    path.write_bytes(b"\n".join(raw) + b"\n")
    assert _error(path) == f"{path}: line {line_no}, column '{column}': byte 0xff is not UTF-8 text"


def _error_of_row(tmp_path, index: int, text: str, **limits) -> str:
    """The read error of the good log with its row ``index`` replaced by ``text``."""
    lines = list(GOOD)
    lines[index] = text
    return _error(_csv(tmp_path, lines), **limits)


def test_a_current_reference_beyond_the_limit_is_refused(tmp_path):
    msg = _error_of_row(tmp_path, 2, "0.001,0.1,1e100,2,2", max_current_a=40.0)
    assert msg.endswith("line 4, column 'current_ref_right_a': current reference 1e+100 A is beyond the plausible "
                        "magnitude of 40 A")
    at_limit = [*GOOD[:2], "0.001,-40.0,40.0,2,2", *GOOD[3:]]  # the limit itself is plausible
    assert len(read_log(_csv(tmp_path, at_limit), max_current_a=40.0)) == 4
    log = _log(20)
    bad = RobotLog(log.time_s, log.current_ref_a.copy(), log.encoder_counts)
    bad.current_ref_a[12, 0] = -1e100
    msg = _error(write_log(tmp_path / "log.rmlog", bad, sample_period_s=TS), max_current_a=40.0)
    assert f"row 13 (byte {RMLOG_HEADER_SIZE + 12 * 40}), column 'current_ref_left_a': current reference -1e+100 A" in msg


def test_an_encoder_count_wrapping_int64_is_an_impossible_jump(tmp_path):
    """0 -> -2**63: the int64 difference wraps to -2**63, which no abs() makes larger than a limit."""
    msg = _error_of_row(tmp_path, 1, "0.0005,0.1,0.1,-9223372036854775808,1", max_counts_per_sample=10)
    assert msg.endswith("line 3, column 'encoder_left_counts': encoder jumped by 9223372036854775808 counts in one "
                        "sample, more than the possible 10")
    log = _log(10)
    counts = log.encoder_counts.copy()
    counts[6:, 1] = np.iinfo(np.int64).max  # from a small count to the largest: a wrap in the other direction
    path = write_log(tmp_path / "log.rmlog", RobotLog(log.time_s, log.current_ref_a, counts), sample_period_s=TS)
    assert f"row 7 (byte {RMLOG_HEADER_SIZE + 6 * 40}), column 'encoder_right_counts'" in _error(
        path, max_counts_per_sample=10)


def test_time_not_increasing_across_a_chunk_edge(tmp_path):
    lines = list(GOOD)
    lines[2] = "0.0005,0.1,0.1,2,2"
    path = _csv(tmp_path, lines)
    with pytest.raises(LogFormatError, match="line 4, column 'time_s'"):
        list(iter_log_chunks(path, 2))


def test_sample_period_inconsistent_with_profile(tmp_path):
    msg = _error(_csv(tmp_path, GOOD), sample_period_s=0.001)
    assert "line 3, column 'time_s'" in msg and "sample period" in msg


def test_binary_sample_period_inconsistent_with_profile(tmp_path):
    path = write_log(tmp_path / "log.rmlog", _log())
    msg = _error(path, sample_period_s=0.001)
    assert "byte 8" in msg and "sample period" in msg


def test_encoder_jump_larger_than_possible(tmp_path):
    lines = list(GOOD)
    lines[3] = "0.0015,0.1,0.1,3,300"
    msg = _error(_csv(tmp_path, lines), max_counts_per_sample=50)
    assert "line 5, column 'encoder_right_counts'" in msg and "298 counts" in msg
    assert len(read_log(_csv(tmp_path, lines))) == 4  # no limit given: accepted


def test_empty_line_inside(tmp_path):
    lines = list(GOOD)
    lines.insert(2, "")
    msg = _error(_csv(tmp_path, lines))
    assert "line 4" in msg and "empty line" in msg


def test_header_only(tmp_path):
    msg = _error(_csv(tmp_path, []))
    assert "no samples" in msg


def test_truncated_binary(tmp_path):
    path = write_log(tmp_path / "log.rmlog", _log(100))
    raw = path.read_bytes()
    path.write_bytes(raw[:-13])
    msg = _error(path)
    assert "row 100" in msg and "truncated" in msg and "99" in msg


@pytest.mark.parametrize(("header_rows", "stray", "bytes_after"), [(2, b"", 3 * 40), (5, b"xyz", 3)])
def test_binary_holding_more_than_its_header_says(tmp_path, header_rows, stray, bytes_after):
    """5 rows under a header saying 2, or 5 rows and 3 stray bytes under one saying 5."""
    raw = bytearray(write_log(tmp_path / "log.rmlog", _log(5), sample_period_s=TS).read_bytes())
    struct.pack_into("<Q", raw, 24, header_rows)  # the row count field
    path = tmp_path / "more.rmlog"
    path.write_bytes(bytes(raw) + stray)
    assert _error(path) == (f"{path}: byte {RMLOG_HEADER_SIZE + header_rows * 40}: header says {header_rows} rows, "
                            f"file holds more ({bytes_after} bytes after row {header_rows})")


def test_truncated_binary_header(tmp_path):
    path = tmp_path / "log.rmlog"
    path.write_bytes(RMLOG_MAGIC + b"\x01\x00")
    assert "truncated binary header" in _error(path)


def test_non_finite_value_in_binary(tmp_path):
    log = _log(20)
    bad = RobotLog(log.time_s, log.current_ref_a.copy(), log.encoder_counts)
    bad.current_ref_a[7, 1] = np.nan
    path = write_log(tmp_path / "log.rmlog", bad, sample_period_s=TS)
    msg = _error(path)
    assert "row 8" in msg and "column 'current_ref_right_a'" in msg


def test_missing_file(tmp_path):
    assert "no such log file" in _error(tmp_path / "absent.csv")


def test_windows_line_endings_and_byte_order_mark_are_accepted(tmp_path):
    path = tmp_path / "crlf.csv"
    path.write_bytes(("\ufeff" + CSV_HEADER + "\r\n" + "\r\n".join(GOOD) + "\r\n").encode("utf-8"))
    log = read_log(path, sample_period_s=TS)
    assert len(log) == 4 and log.encoder_counts[-1].tolist() == [3, 3]
