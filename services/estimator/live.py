"""The live source: a robot log arriving as a byte stream while the robot drives.

A robot's microcontroller (the paper's STM32) can send the same rows it would log to its microSD
card (``logio``: CSV with its header, or ``.rmlog`` with an unknown row count) over a USB serial
line, a pipe from a bridge program, or TCP. ``rollmap robot --source live --live-input SPEC`` reads
them as they come: ``-`` (standard input), a path (a serial device such as ``/dev/ttyACM0``, a
FIFO, a file), or ``tcp:HOST:PORT`` (it connects to a bridge that serves the stream).

Two layers, as elsewhere:

- ``LiveLogDecoder`` (no I/O): bytes in any pieces -> rows of good samples and `Discontinuity`
  markers. A live link can garble what a log file would not, so a bad row does not end the run as
  it ends a replay: a row that does not parse (wrong field count, not a number, not finite, a
  current reference beyond the plausible, an empty line) is dropped and reported by reason and
  line (``on_reject``), and so is a lone row out of sequence with both its neighbours (a garbled
  time or count between two rows that follow on from each other). A header that is not the robot
  log's, a stream ticking at another rate than the profile's and one whose rows no longer follow on
  from each other at all (a ``.rmlog`` stream that lost a byte) are the wrong stream altogether and
  raise ``LogFormatError``.
- ``live_chunks`` (the shell): opens the input, reads whatever has arrived (``select`` with a short
  timeout, so a stop request is seen while the link is silent), and yields chunks of at most
  ``chunk_samples`` rows; a chunk goes out early once its first row has waited ``flush_s``, so a
  slow link still reaches the estimator promptly. A link that is reset or fails with an I/O
  error (a TCP reset, a USB serial device unplugged) ends the stream as a close does: the rows
  before it are estimated and the run finishes normally.

Why discontinuities are markers and not errors: the observers' discretisation needs every sample
one period apart (``pipeline.PERIOD_TOLERANCE_FRAC``), so a dropped row, a clock that restarted or
an encoder that jumped breaks the estimator's continuity. A replayed log with such a break is a
bad log; a live link that lost 3 ms must carry on. ``RobotRun.resync`` closes the open window at
the last good sample and restarts the observers, and the pose moves on by the wheels' travel across
the gap, which the cumulative encoder counts still tell when the gap is a countable number of
periods and their jump is physically possible in it.
"""

from __future__ import annotations

import errno
import io
import logging
import math
import os
import select
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.estimator.logio import (
    CSV_COLUMNS,
    CSV_HEADER,
    PERIOD_TOLERANCE_FRAC as HEADER_PERIOD_TOLERANCE_FRAC,
    RMLOG_HEADER_SIZE,
    RMLOG_MAGIC,
    ROW_DTYPE,
    Chunk,
    CsvRowError,
    LogFormatError,
    check_csv_header,
    current_detail,
    negative_time_detail,
    parse_csv_row,
    read_rmlog_header,
    rows_to_log,
)
from services.estimator.odometry import increment_exceeds
from services.estimator.pipeline import PERIOD_TOLERANCE_FRAC
from services.metrics import REGISTRY

log = logging.getLogger(__name__)

RejectHandler = Callable[[str, str], None]
"""Called with (reason, message naming the source and line) for every dropped row."""

READ_BYTES = 1 << 16
POLL_S = 0.1
"""Longest wait for input before the reader looks at its stop event again."""
FLUSH_S = 0.05
"""A partial chunk is handed on once its first row has waited this long (a slow or bursty link)."""
CONNECT_TIMEOUT_S = 10.0
MAX_LINE_BYTES = 4096
"""A CSV row is under 120 bytes; this much without a newline is noise on the link, dropped."""
REPORTED_FIRST = 20
"""Dropped rows and breaks reported one by one; after these, every `REPORTED_EVERY`-th (`reported`)."""
REPORTED_EVERY = 1000
TICK_CHECK_STEPS = 10
"""This many time steps in a row, all the same and not the profile's period (1 % tolerance, as a
.rmlog header's), and the stream ticks at another rate than the profile's: an error, not a break
at every row (a 1 kHz stream into a 2 kHz profile loses "one sample" at each row)."""
MAX_BREAKS_IN_A_ROW = 50
"""This many breaks with never two rows following on from each other between them, or (.rmlog)
this many rows in a row dropped as unreadable, and the stream is no longer a robot log (a .rmlog
stream that lost or gained a byte reads every later row shifted): an error instead of a run that
goes on restarting its estimator at every row."""
LINK_LOST_ERRNOS = frozenset({errno.ECONNRESET, errno.ECONNABORTED, errno.ETIMEDOUT, errno.EIO})
"""Read errors that mean the link is gone (a TCP reset or timeout, a serial device unplugged):
the end of the stream, not a failure of the run."""

ROWS_REJECTED = REGISTRY.counter("rollmap_robot_input_rows_rejected_total",
                                 "Rows of a live input dropped because they did not parse, by reason")


@dataclass(frozen=True)
class Discontinuity:
    """Continuity broke between two good samples at ``before_s`` and ``after_s`` (robot clock, s);
    ``at`` is where the second one is in the stream (``line N`` of CSV, ``row N`` of .rmlog).

    ``reason``: ``samples_lost`` (the step is a whole number of periods: rows were lost on the
    link), ``time_step`` (a step that is no whole number of periods, or too large to count them),
    ``time_not_increasing`` (the robot's clock restarted, or rows came out of order) or
    ``encoder_jump`` (an increment no wheel can make in the time between). ``travel_counts`` is the
    encoder increment (left, right) across a ``samples_lost`` gap when it is physically possible in
    that many periods, else None (counters reset, or unknown): a step that cannot be counted bounds
    no increment, so a garbled time must not pass a garbled count on to the pose.
    """

    reason: str
    at: str
    before_s: float
    after_s: float
    lost_samples: int
    travel_counts: tuple[int, int] | None

    def describe(self) -> str:
        lost = f", {self.lost_samples} samples lost" if self.lost_samples else ""
        travel = "" if self.travel_counts is not None else ", travel across it unknown"
        return f"{self.reason} at {self.at}, between t={self.before_s!r} s and t={self.after_s!r} s{lost}{travel}"


class LiveLogDecoder:
    """Robot-log bytes (CSV or ``.rmlog``, told apart by the first bytes) -> rows and breaks.

    ``push(data)`` returns, in stream order, structured row arrays of ``logio.ROW_DTYPE`` (each one
    continuous: samples one period apart, plausible encoder increments, across pushes too) and
    `Discontinuity` markers between them. A row that breaks continuity is held back until the next
    one arrives, which tells a lone row out of sequence (dropped) from a real break. ``finish()``
    does the same for a last line without its newline, and the row held back, when the stream ends.
    ``rejected`` counts dropped rows by reason, one per row. A stream ticking at another rate
    (`TICK_CHECK_STEPS`) or one whose rows no longer follow on (`MAX_BREAKS_IN_A_ROW`) raises
    ``LogFormatError`` naming the line or row.
    ``max_counts_per_sample`` and ``max_current_a`` are the estimator's own input limits
    (``pipeline.encoder_jump_limit``, ``pipeline.current_ref_limit_a``): a row the estimator would
    refuse must not reach it, since a refused chunk ends the run.
    """

    def __init__(self, source: str, sample_period_s: float, max_counts_per_sample: int, max_current_a: float,
                 on_reject: RejectHandler | None = None) -> None:
        if not sample_period_s > 0 or max_counts_per_sample < 1 or not max_current_a > 0:
            raise ValueError("sample_period_s and max_current_a must be > 0 and max_counts_per_sample >= 1")
        self.source = source
        self.sample_period_s = sample_period_s
        self.max_counts_per_sample = max_counts_per_sample
        self.max_current_a = max_current_a
        self.on_reject = on_reject
        self.rejected: Counter[str] = Counter()
        self._buffer = bytearray()
        self._format: str | None = None  # "csv" | "rmlog" once the header has been read
        self._line_no = 1  # CSV: the line number of the next complete line
        self._dropping_line = False  # CSV: the rest of an over-long line, already rejected, is skipped
        self._row_no = 0  # rmlog: rows read so far
        self._last_time: float | None = None  # the last row passed on, across pushes
        self._last_counts: np.ndarray | None = None
        self._last_position = 0  # line or row number of the last row looked at (one out of sequence too)
        self._held: tuple[np.ndarray, np.ndarray] | None = None  # a row that broke continuity, and its position
        self._tick_run = (0.0, 0)  # (step s, how many in a row) of the off-period steps up to the last row
        self._segment_rows = 0  # rows passed on since the last break
        self._breaks_in_a_row = 0
        self._unreadable_in_a_row = 0  # .rmlog rows dropped since the last good one
        self._max_counted_periods = min(2**53, (2**63 - 1) // max_counts_per_sample)
        """Beyond 2**53 periods a float64 step no longer counts them exactly, and beyond
        int64 / max_counts_per_sample any int64 increment would be physically possible in the gap."""

    def push(self, data: bytes) -> list[np.ndarray | Discontinuity]:
        self._buffer += data
        if self._format is None and not self._read_header(final=False):
            return []
        return self._split(*(self._csv_rows(final=False) if self._format == "csv" else self._rmlog_rows()))

    def finish(self) -> list[np.ndarray | Discontinuity]:
        """End of stream: the last CSV line even without a newline; a cut binary row is dropped."""
        if self._format is None:
            if not self._buffer:
                raise LogFormatError(f"{self.source}: line 1: the stream ended before the header '{CSV_HEADER}'")
            self._read_header(final=True)
        if self._format == "csv":
            return self._split(*self._csv_rows(final=True), final=True)
        if self._buffer:
            self._reject("truncated_row", f"row {self._row_no + 1}: the stream ended {len(self._buffer)} bytes "
                         f"into a {ROW_DTYPE.itemsize}-byte row")
            self._buffer.clear()
        return self._split(*_no_rows(), final=True)

    # ---- header ------------------------------------------------------------------------------

    def _read_header(self, final: bool) -> bool:
        buf = self._buffer
        if buf[:len(RMLOG_MAGIC)] == RMLOG_MAGIC[:len(buf)] and len(buf) < RMLOG_HEADER_SIZE and not final:
            return False  # maybe a binary header still arriving
        if buf.startswith(RMLOG_MAGIC):
            if len(buf) < RMLOG_HEADER_SIZE:
                raise LogFormatError(f"{self.source}: truncated binary header ({len(buf)} of {RMLOG_HEADER_SIZE} "
                                     "bytes)")
            period, _ = read_rmlog_header(Path(self.source), io.BytesIO(bytes(buf[:RMLOG_HEADER_SIZE])))
            if abs(period - self.sample_period_s) > HEADER_PERIOD_TOLERANCE_FRAC * self.sample_period_s:
                raise LogFormatError(f"{self.source}: byte 8: header sample period {period!r} s differs from the "
                                     f"profile's {self.sample_period_s!r} s")
            del buf[:RMLOG_HEADER_SIZE]
            self._format = "rmlog"
            return True
        end = buf.find(b"\n")
        if end < 0 and not final:
            if len(buf) > 4 * len(CSV_HEADER):
                raise LogFormatError(f"{self.source}: line 1: no header line in the first {len(buf)} bytes, "
                                     f"expected '{CSV_HEADER}'")
            return False
        header = bytes(buf if end < 0 else buf[:end]).decode("utf-8", "replace")
        check_csv_header(Path(self.source), header)
        del buf[:len(buf) if end < 0 else end + 1]
        self._format = "csv"
        self._line_no = 2
        return True

    # ---- rows --------------------------------------------------------------------------------

    def _reject(self, reason: str, where_and_what: str) -> None:
        self.rejected[reason] += 1
        if self.on_reject is not None:
            self.on_reject(reason, f"{self.source}: {where_and_what}")

    def _csv_rows(self, final: bool) -> tuple[np.ndarray, np.ndarray]:
        """The good rows of the complete lines buffered, and their line numbers."""
        buf = self._buffer
        if self._dropping_line:
            end = buf.find(b"\n")
            if end < 0:
                buf.clear()
                return _no_rows()
            del buf[:end + 1]
            self._line_no += 1
            self._dropping_line = False
        end = len(buf) if final else buf.rfind(b"\n") + 1
        if end <= 0:
            if len(buf) > MAX_LINE_BYTES:
                self._reject("line_too_long", f"line {self._line_no}: more than {MAX_LINE_BYTES} bytes without "
                             "a newline, dropped")
                buf.clear()
                self._dropping_line = True
            return _no_rows()
        lines = bytes(buf[:end]).split(b"\n")
        del buf[:end]
        if lines and lines[-1] == b"":
            lines.pop()  # the piece ended with a newline
        parsed, line_nos = [], []
        for line in lines:
            row = self._parse_csv_line(line.rstrip(b"\r"))
            if row is not None:
                parsed.append(row)
                line_nos.append(self._line_no)
            self._line_no += 1
        return np.array(parsed, dtype=ROW_DTYPE), np.array(line_nos, dtype=np.int64)

    def _parse_csv_line(self, line: bytes) -> tuple | None:
        where = f"line {self._line_no}"
        if not line.strip():
            self._reject("empty_line", f"{where}: empty line")
            return None
        try:
            values = parse_csv_row(line.decode("utf-8", "replace"))
        except CsvRowError as exc:
            self._reject(exc.reason, where + exc.detail)
            return None
        for name, value in zip(CSV_COLUMNS, values):
            if not math.isfinite(value):
                self._reject("not_finite", f"{where}, column '{name}': value {value} is not finite")
                return None
        if values[0] < 0:
            self._reject("negative_time", f"{where}, column 'time_s': {negative_time_detail(values[0])}")
            return None
        for name, value in zip(CSV_COLUMNS[1:3], values[1:3]):
            if abs(value) > self.max_current_a:
                self._reject("current_out_of_range",
                             f"{where}, column '{name}': {current_detail(value, self.max_current_a)}")
                return None
        return values

    def _rmlog_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """The good whole rows buffered, and their 1-based row numbers."""
        n = len(self._buffer) // ROW_DTYPE.itemsize
        rows = np.frombuffer(bytes(self._buffer[:n * ROW_DTYPE.itemsize]), dtype=ROW_DTYPE)
        del self._buffer[:n * ROW_DTYPE.itemsize]
        first = self._row_no
        self._row_no += n
        currents = ("current_ref_left_a", "current_ref_right_a")
        finite = np.isfinite(rows["time_s"]) & np.isfinite(rows[currents[0]]) & np.isfinite(rows[currents[1]])
        plausible = ((np.abs(rows[currents[0]]) <= self.max_current_a)
                     & (np.abs(rows[currents[1]]) <= self.max_current_a))
        good = finite & plausible & (rows["time_s"] >= 0)  # NaN is never within the bound
        for i in np.flatnonzero(~good).tolist():
            if not finite[i]:
                self._reject("not_finite", f"row {first + i + 1}: a value is not finite")
            elif rows["time_s"][i] < 0:
                self._reject("negative_time", f"row {first + i + 1}, column 'time_s': "
                             f"{negative_time_detail(float(rows['time_s'][i]))}")
            else:
                name = next(c for c in currents if abs(rows[c][i]) > self.max_current_a)
                self._reject("current_out_of_range",
                             f"row {first + i + 1}, column '{name}': "
                             f"{current_detail(float(rows[name][i]), self.max_current_a)}")
        kept = np.flatnonzero(good)
        self._unreadable_in_a_row = n - 1 - int(kept[-1]) if len(kept) else self._unreadable_in_a_row + n
        if self._unreadable_in_a_row >= MAX_BREAKS_IN_A_ROW:  # a byte-exact stream has none
            raise self._lost_continuity(f"row {self._row_no}", f"{self._unreadable_in_a_row} unreadable rows in a row")
        return rows[good], first + 1 + kept

    @property
    def _unit(self) -> str:
        return "line" if self._format == "csv" else "row"

    def _split(self, rows: np.ndarray, positions: np.ndarray, final: bool = False) -> list[np.ndarray | Discontinuity]:
        """Cut ``rows`` (at CSV lines or .rmlog rows ``positions``) where continuity with the sample
        before breaks (the last good sample of earlier pushes included).

        A lone row out of sequence is dropped instead: one that breaks continuity while the row after
        it follows on from the row before it, two periods on (a time such as 1e306 s, or a count,
        garbled between two good rows). Taken as two breaks it would restart the estimator twice,
        and its garbled counts would be the travel across a gap. So a row that breaks continuity
        waits for the next one (``final``: no next one comes)."""
        if self._held is not None:
            rows, positions = np.concatenate([self._held[0], rows]), np.concatenate([self._held[1], positions])
            self._held = None
        if not len(rows):
            return []
        times = rows["time_s"]
        counts = np.column_stack([rows["encoder_left_counts"], rows["encoder_right_counts"]])
        prev_t = np.concatenate([[np.nan if self._last_time is None else self._last_time], times[:-1]])
        prev_c = np.vstack([counts[:1] if self._last_counts is None else self._last_counts[None, :], counts[:-1]])
        period, limit = self.sample_period_s, self.max_counts_per_sample
        with np.errstate(over="ignore"):  # finite times far apart: an infinite step, a break like any other
            dt = times - prev_t
        jumped = increment_exceeds(counts, prev_c, limit).any(axis=1)
        broke = ~np.isnan(prev_t) & ((np.abs(dt - period) > PERIOD_TOLERANCE_FRAC * period) | jumped)
        n = len(rows)  # the rows decided on now: all but a last one that broke continuity
        if broke[-1] and not final:
            n -= 1
            self._held = rows[n:], positions[n:]
        self._check_tick(dt[:n], counts[:n], prev_c[:n], positions[:n])
        out: list[np.ndarray | Discontinuity] = []
        start = 0
        for i in np.flatnonzero(broke[:n]).tolist():
            if i > start:
                out.append(rows[start:i])
            self._segment_rows += i - start
            if (i + 1 < len(rows) and broke[i + 1]
                    and abs(times[i + 1] - prev_t[i] - 2 * period) <= PERIOD_TOLERANCE_FRAC * period
                    and not increment_exceeds(counts[i + 1], prev_c[i], 2 * limit).any()):
                self._reject("out_of_sequence", f"{self._unit} {positions[i]}: time {float(times[i])!r} s, counts "
                             f"{tuple(counts[i].tolist())}: out of sequence between the rows before and after it "
                             f"(t={float(prev_t[i])!r} s and t={float(times[i + 1])!r} s), which follow on from "
                             "each other")
                # the next row now follows the one before this, one sample lost: still a break (broke[i + 1])
                prev_t[i + 1], prev_c[i + 1] = prev_t[i], prev_c[i]
                start = i + 1
                continue
            at = f"{self._unit} {positions[i]}"
            self._breaks_in_a_row = self._breaks_in_a_row + 1 if self._segment_rows <= 1 else 1
            if self._breaks_in_a_row >= MAX_BREAKS_IN_A_ROW:
                raise self._lost_continuity(at, f"{self._breaks_in_a_row} breaks in continuity in a row")
            out.append(self._discontinuity(at, float(prev_t[i]), float(times[i]), prev_c[i].tolist(),
                                           counts[i].tolist()))
            self._segment_rows = 0
            start = i
        if n > start:
            out.append(rows[start:n])
        self._segment_rows += n - start
        if n:
            self._last_position = int(positions[n - 1])
        # the row before a held one is the last passed on (a dropped row handed its predecessor on)
        self._last_time, self._last_counts = ((float(prev_t[n]), prev_c[n].copy()) if n < len(rows)
                                              else (float(times[-1]), counts[-1].copy()))
        return out

    def _check_tick(self, dt: np.ndarray, counts: np.ndarray, prev_c: np.ndarray, positions: np.ndarray) -> None:
        """Raise when `TICK_CHECK_STEPS` time steps in a row (adjacent rows, no dropped one between,
        encoder increments possible in the step) are one and the same step and not the profile's
        period: the stream ticks at another rate, and each of its rows would be a break (a slower
        stream), or none would and the observers would run on the wrong period (a faster one). Only
        steps off the period are looked at one by one: a good stream has none but at its breaks."""
        period = self.sample_period_s
        tolerance = HEADER_PERIOD_TOLERANCE_FRAC * period
        step, run = self._tick_run
        last = -1  # the index of the last step looked at; -1: the last row of earlier pushes
        for i in np.flatnonzero(np.abs(dt - period) > tolerance).tolist():  # a NaN step (the first row) is not off
            periods = float(dt[i]) / period
            countable = (positions[i] == (positions[i - 1] if i else self._last_position) + 1
                         and 0 < periods <= self._max_counted_periods
                         and not increment_exceeds(counts[i], prev_c[i],
                                                   self.max_counts_per_sample * max(1, round(periods))).any())
            if not countable:
                run = 0
            elif run and i == last + 1 and abs(dt[i] - step) <= tolerance:
                run += 1
            else:
                step, run = float(dt[i]), 1
            last = i
            if run >= TICK_CHECK_STEPS:
                raise LogFormatError(f"{self.source}: {self._unit} {positions[i]}: time step {step:.6g} s in "
                                     f"{run} rows in a row, not the profile's sample_period_s {period!r} s: the "
                                     "stream ticks at another rate than the profile's")
        self._tick_run = (step, run if last == len(dt) - 1 else 0)

    def _lost_continuity(self, at: str, what: str) -> LogFormatError:
        """The error of a stream whose rows no longer follow on from each other (`MAX_BREAKS_IN_A_ROW`)."""
        if self._format == "rmlog":
            return LogFormatError(
                f"{self.source}: {at}: stream lost alignment: {what}. A .rmlog row is a fixed {ROW_DTYPE.itemsize}-"
                "byte slice, so a byte lost or added on the link shifts every row after it: .rmlog needs a "
                "byte-exact transport (CSV resynchronises at the next line)")
        return LogFormatError(f"{self.source}: {at}: stream lost continuity: {what}, never two rows one period apart "
                              "with an encoder increment a wheel can make: its times or counts are not a robot log's")

    def _discontinuity(self, at: str, before_s: float, after_s: float, before_counts: list[int],
                       after_counts: list[int]) -> Discontinuity:
        """Python floats and ints throughout: a step of 1e306 s is an infinite number of periods,
        and a counter that wrapped has a travel no int64 holds. The travel is known across a
        ``samples_lost`` gap only: a count of periods bounds what the wheels can have turned, a
        step that is no whole number of periods or too many to count (a garbled time) bounds nothing."""
        period = self.sample_period_s
        tolerance = PERIOD_TOLERANCE_FRAC * period
        dt_s = after_s - before_s
        periods = dt_s / period
        steps = round(periods) if 0 < periods <= self._max_counted_periods else 0
        travel = [a - b for a, b in zip(after_counts, before_counts)]
        if not dt_s > 0:
            reason = "time_not_increasing"
        elif steps >= 2 and abs(dt_s - steps * period) <= tolerance:
            reason = "samples_lost"
        elif abs(dt_s - period) > tolerance:
            reason = "time_step"
        else:
            reason = "encoder_jump"
        known = reason == "samples_lost" and max(map(abs, travel)) <= self.max_counts_per_sample * steps
        return Discontinuity(
            reason=reason, at=at, before_s=before_s, after_s=after_s,
            lost_samples=steps - 1 if reason == "samples_lost" else 0,
            travel_counts=(travel[0], travel[1]) if known else None,
        )


def _no_rows() -> tuple[np.ndarray, np.ndarray]:
    return np.empty(0, ROW_DTYPE), np.empty(0, np.int64)


def reported(n: int) -> bool:
    """Whether the ``n``-th (from 1) dropped row or break of a run is logged, and a break's status
    sent: the first `REPORTED_FIRST`, then every `REPORTED_EVERY`-th, so a noisy link at 2 kHz cannot
    flood the log or the status key (the metrics count them all)."""
    return n <= REPORTED_FIRST or n % REPORTED_EVERY == 0


def reject_counter(robot_id: str) -> RejectHandler:
    """An ``on_reject`` that counts every dropped row in ``ROWS_REJECTED`` and logs a sample."""
    seen = 0

    def on_reject(reason: str, message: str) -> None:
        nonlocal seen
        seen += 1
        ROWS_REJECTED.inc(reason=reason, robot_id=robot_id)
        if reported(seen):
            log.warning("live input row dropped (%d so far): %s", seen, message)

    return on_reject


class LiveInput:
    """An open live input: a readable file descriptor and the name error messages use."""

    def __init__(self, spec: str) -> None:
        """Open ``spec``; an input that cannot be opened is an OSError naming it."""
        self._close: Callable[[], None] = lambda: None
        try:
            self._open(spec)
        except OSError as exc:
            raise OSError(f"--live-input {spec}: {exc.strerror or exc}") from exc

    def _open(self, spec: str) -> None:
        if spec == "-":
            self.name, self.fd = "stdin", sys.stdin.fileno()
        elif spec.startswith("tcp:"):
            host, _, port = spec[4:].rpartition(":")
            if not host or not port.isdigit():
                raise ValueError(f"--live-input {spec!r}: expected tcp:HOST:PORT")
            sock = socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S)
            self.name, self.fd, self._close = spec, sock.fileno(), sock.close
        else:
            fd = os.open(spec, os.O_RDONLY)  # a FIFO waits here for its writer
            self.name, self.fd, self._close = spec, fd, lambda: os.close(fd)

    def read(self, timeout_s: float) -> bytes | None:
        """What has arrived within ``timeout_s``: bytes, b"" at the end of the stream (also when
        the link is lost, ``LINK_LOST_ERRNOS``), or None."""
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return None
        try:
            return os.read(self.fd, READ_BYTES)
        except BlockingIOError:  # a socket with a timeout is non-blocking underneath
            return None
        except OSError as exc:
            if exc.errno not in LINK_LOST_ERRNOS:
                raise
            log.warning("live input %s: the link was reset (%s); ending the stream there", self.name,
                        exc.strerror or exc)
            return b""

    def close(self) -> None:
        self._close()


def live_chunks(
    live_input: LiveInput,
    decoder: LiveLogDecoder,
    chunk_samples: int,
    stop: threading.Event,
    *,
    flush_s: float = FLUSH_S,
) -> Iterator[Chunk | Discontinuity]:
    """Chunks of at most ``chunk_samples`` rows and the `Discontinuity` markers between them, as
    the stream delivers them, until it ends or ``stop`` is set; closes ``live_input`` at the end."""
    pending: list[np.ndarray] = []
    waiting_since = 0.0

    def flush() -> Iterator[Chunk]:
        rows = np.concatenate(pending) if len(pending) > 1 else pending[0]
        pending.clear()
        for start in range(0, len(rows), chunk_samples):
            part = rows_to_log(rows[start:start + chunk_samples], decoder.source)
            yield part.time_s, part.current_ref_a, part.encoder_counts

    try:
        while not stop.is_set():
            timeout = POLL_S if not pending else max(0.0, waiting_since + flush_s - time.monotonic())
            data = live_input.read(timeout)
            pieces = decoder.finish() if data == b"" else decoder.push(data) if data else []
            for piece in pieces:
                if isinstance(piece, Discontinuity):
                    if pending:
                        yield from flush()
                    yield piece
                elif len(piece):
                    if not pending:
                        waiting_since = time.monotonic()
                    pending.append(piece)
            if pending and (data == b"" or sum(len(p) for p in pending) >= chunk_samples
                            or time.monotonic() >= waiting_since + flush_s):
                yield from flush()
            if data == b"":
                return
    finally:
        live_input.close()
