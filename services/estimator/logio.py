"""The robot log: what the on-board microcontroller records at every tick.

One row per sample: the time, the current reference sent to each motor driver
(the paper's ``I_a^ref``, eq. (7)) and the cumulative signed encoder count of each
wheel. Nothing else is needed to run the DOB/RTOB, so a real robot's log and the
twin's log are read by the same code and replayed unchanged.

Two encodings of the same table:

CSV (human readable), header exactly ``CSV_HEADER``::

    time_s,current_ref_left_a,current_ref_right_a,encoder_left_counts,encoder_right_counts
    0.0,0.0012,0.0013,0,0

Binary ``.rmlog`` (long logs), little-endian, a fixed header then packed rows::

    offset size  field
    0      7     magic b"RMLOG\\x00\\x01"
    7      1     uint8   format version (1)
    8      8     float64 sample period [s]
    16     2     uint16  wheel count (2: left, right)
    18     2     uint16  field count F (5)
    20     4     uint32  header size H [bytes] = 32 + 32 F
    24     8     uint64  row count (0xFFFFFFFFFFFFFFFF: unknown, rows run to end of file)
    32     32 F  field layout: per field a 28-byte NUL-padded ASCII name (the CSV column
                 name) and a 4-byte NUL-padded numpy dtype code ("<f8" or "<i8")
    H      40 n  rows: float64 time_s, float64 x2 current refs [A], int64 x2 counts

Every validation failure raises ``LogFormatError`` whose message names the file,
the line (1-based as in the CSV file; for binary the 1-based row and its byte
offset) and the column.
"""

from __future__ import annotations

import io
import math
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.estimator.odometry import increment_exceeds

CSV_COLUMNS = (
    "time_s",
    "current_ref_left_a",
    "current_ref_right_a",
    "encoder_left_counts",
    "encoder_right_counts",
)
CSV_HEADER = ",".join(CSV_COLUMNS)

RMLOG_MAGIC = b"RMLOG\x00\x01"
RMLOG_VERSION = 1
RMLOG_UNKNOWN_ROWS = 0xFFFF_FFFF_FFFF_FFFF
_FIXED_HEADER = struct.Struct("<7sBdHHIQ")
_FIELD_ENTRY = struct.Struct("<28s4s")
ROW_DTYPE = np.dtype(
    [
        ("time_s", "<f8"),
        ("current_ref_left_a", "<f8"),
        ("current_ref_right_a", "<f8"),
        ("encoder_left_counts", "<i8"),
        ("encoder_right_counts", "<i8"),
    ]
)
RMLOG_HEADER_SIZE = _FIXED_HEADER.size + _FIELD_ENTRY.size * len(ROW_DTYPE.names)
_COUNT_MIN, _COUNT_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)
_UNDECODABLE = re.compile("[\udc80-\udcff]")
"""A byte that is not UTF-8, as ``errors="surrogateescape"`` decodes it (U+DC80 + the byte)."""

# Sample-to-sample time step tolerance against the profile's period (clock jitter).
PERIOD_TOLERANCE_FRAC = 0.01


class LogFormatError(ValueError):
    """A log that cannot be used; the message names file, line and column."""


@dataclass(frozen=True)
class RobotLog:
    """A robot log in memory. Columns are [left, right]."""

    time_s: np.ndarray  # float64 (n,)
    current_ref_a: np.ndarray  # float64 (n, 2)
    encoder_counts: np.ndarray  # int64 (n, 2)
    source: str = ""

    def __post_init__(self) -> None:
        n = self.time_s.shape[0]
        if self.time_s.shape != (n,) or self.current_ref_a.shape != (n, 2) or self.encoder_counts.shape != (n, 2):
            raise ValueError(
                f"RobotLog shapes disagree: time_s {self.time_s.shape}, current_ref_a "
                f"{self.current_ref_a.shape}, encoder_counts {self.encoder_counts.shape}"
            )
        if self.time_s.dtype != np.float64 or self.current_ref_a.dtype != np.float64:
            raise ValueError("RobotLog time_s and current_ref_a must be float64")
        if self.encoder_counts.dtype != np.int64:
            raise ValueError("RobotLog encoder_counts must be int64")

    def __len__(self) -> int:
        return int(self.time_s.shape[0])

    @classmethod
    def concatenate(cls, logs: list[RobotLog], source: str | None = None) -> RobotLog:
        """Join consecutive chunks of one log (e.g. from ``Twin.step`` or ``iter_log_chunks``)."""
        if not logs:
            raise ValueError("no log chunks to concatenate")
        return cls(
            time_s=np.concatenate([c.time_s for c in logs]),
            current_ref_a=np.concatenate([c.current_ref_a for c in logs]),
            encoder_counts=np.concatenate([c.encoder_counts for c in logs]),
            source=logs[0].source if source is None else source,
        )


Chunk = tuple[np.ndarray, np.ndarray, np.ndarray]
"""A piece of a log as the estimator takes it: (time_s (n,), current_ref_a (n, 2), encoder_counts (n, 2))."""


def rows_to_log(rows: np.ndarray, source: str) -> RobotLog:
    """Rows of ``ROW_DTYPE`` (as CSV lines parse and ``.rmlog`` stores them) as a `RobotLog`."""
    return RobotLog(
        time_s=np.ascontiguousarray(rows["time_s"], dtype=np.float64),
        current_ref_a=np.column_stack([rows["current_ref_left_a"], rows["current_ref_right_a"]]).astype(np.float64),
        encoder_counts=np.column_stack([rows["encoder_left_counts"], rows["encoder_right_counts"]]).astype(np.int64),
        source=source,
    )


def negative_time_detail(time_s: float) -> str:
    """Why a negative robot time is refused: every message the robot publishes carries ``time_s >= 0``
    (``schemas.robot``), so such a row could only end the run later, when its first message is built."""
    return f"time {time_s!r} s is negative: robot time starts at 0 s"


def current_detail(current_a: float, limit_a: float) -> str:
    """Why a current reference is refused: beyond ``limit_a`` it is a corrupt value, not a command
    (``pipeline.current_ref_limit_a``)."""
    return f"current reference {current_a!r} A is beyond the plausible magnitude of {limit_a:g} A"


class _Checker:
    """Semantic checks over consecutive chunks, carrying the last row across chunk edges."""

    def __init__(self, path: Path, sample_period_s: float | None, max_counts_per_sample: int | None,
                 max_current_a: float | None):
        self.path = path
        self.sample_period_s = sample_period_s
        self.max_counts = max_counts_per_sample
        self.max_current_a = max_current_a
        self.last_time: float | None = None
        self.last_counts: np.ndarray | None = None

    def check(self, log: RobotLog, locate) -> None:
        """``locate(i)`` turns a row index within this chunk into "line N" text."""
        currents = (("current_ref_left_a", log.current_ref_a[:, 0]), ("current_ref_right_a", log.current_ref_a[:, 1]))
        for name, column in (("time_s", log.time_s), *currents):
            bad = ~np.isfinite(column)
            if bad.any():
                i = int(np.argmax(bad))
                raise LogFormatError(f"{self.path}: {locate(i)}, column '{name}': value {column[i]} is not finite")
        negative = log.time_s < 0
        if negative.any():
            i = int(np.argmax(negative))
            raise LogFormatError(f"{self.path}: {locate(i)}, column 'time_s': {negative_time_detail(float(log.time_s[i]))}")
        if self.max_current_a is not None:
            for name, column in currents:
                bad = np.abs(column) > self.max_current_a
                if bad.any():
                    i = int(np.argmax(bad))
                    raise LogFormatError(f"{self.path}: {locate(i)}, column '{name}': "
                                         f"{current_detail(float(column[i]), self.max_current_a)}")
        if len(log) == 0:
            return
        times = log.time_s if self.last_time is None else np.concatenate([[self.last_time], log.time_s])
        offset = 0 if self.last_time is None else 1
        dt = np.diff(times)
        bad = dt <= 0
        if bad.any():
            i = int(np.argmax(bad)) + 1 - offset
            raise LogFormatError(
                f"{self.path}: {locate(i)}, column 'time_s': time {float(times[i + offset])!r} s is not after "
                f"the previous sample's {float(times[i + offset - 1])!r} s (time must strictly increase)"
            )
        if self.sample_period_s is not None and dt.size:
            bad = np.abs(dt - self.sample_period_s) > PERIOD_TOLERANCE_FRAC * self.sample_period_s
            if bad.any():
                j = int(np.argmax(bad))
                raise LogFormatError(
                    f"{self.path}: {locate(j + 1 - offset)}, column 'time_s': time step {float(dt[j])!r} s differs "
                    f"from the profile's sample period {self.sample_period_s!r} s"
                )
        if self.max_counts is not None:
            counts = log.encoder_counts
            if self.last_counts is not None:
                counts = np.vstack([self.last_counts[None, :], counts])
            too_far = increment_exceeds(counts[1:], counts[:-1], self.max_counts)
            for w, name in enumerate(("encoder_left_counts", "encoder_right_counts")):
                bad = too_far[:, w]
                if bad.any():
                    j = int(np.argmax(bad))
                    jump = abs(int(counts[j + 1, w]) - int(counts[j, w]))
                    raise LogFormatError(
                        f"{self.path}: {locate(j + 1 - offset)}, column '{name}': encoder jumped by "
                        f"{jump} counts in one sample, more than the possible {self.max_counts}"
                    )
        self.last_time = float(log.time_s[-1])
        self.last_counts = log.encoder_counts[-1].copy()


def _is_binary(path: Path) -> bool:
    with path.open("rb") as fh:
        return fh.read(len(RMLOG_MAGIC)) == RMLOG_MAGIC


class CsvRowError(ValueError):
    """One CSV row that does not parse: ``reason`` names the kind (``field_count``,
    ``not_a_number``), ``detail`` what is wrong, to follow "line N" in a message."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail


def parse_csv_row(line: str) -> tuple[float, float, float, int, int]:
    """One CSV data row as values in ``CSV_COLUMNS`` order; `CsvRowError` says what is wrong.

    The definition of a valid row, for replay and live input alike. Python's ``int``/``float``
    also take digit-group underscores (``1_0``) and non-ASCII digits (``\u0662``), which a
    microcontroller never prints and ``numpy.loadtxt`` (the replay's fast path) refuses, so they
    are refused here too; a count must fit the int64 every reader stores it in."""
    fields = line.split(",")
    if len(fields) != len(CSV_COLUMNS):
        raise CsvRowError("field_count", f": expected {len(CSV_COLUMNS)} comma-separated fields "
                          f"({CSV_HEADER}), found {len(fields)}")
    return tuple(_csv_value(name, text.strip()) for name, text in zip(CSV_COLUMNS, fields))  # type: ignore[return-value]


def _csv_value(name: str, text: str) -> float | int:
    is_count = name.endswith("_counts")
    kind = "an integer count" if is_count else "a number"
    if text.isascii() and "_" not in text:
        try:
            value = int(text) if is_count else float(text)
        except ValueError:
            pass
        else:
            if not is_count or _COUNT_MIN <= value <= _COUNT_MAX:
                return value
            raise CsvRowError("not_a_number", f", column '{name}': {text!r} is not {kind} (count out of int64 range)")
    raise CsvRowError("not_a_number", f", column '{name}': {text!r} is not {kind}")


def _check_utf8(path: Path, line_no: int, line: str) -> None:
    """A line read with ``errors="surrogateescape"`` must hold no byte that is not UTF-8."""
    bad = _UNDECODABLE.search(line)
    if bad is not None:
        field = line.count(",", 0, bad.start())
        column = f", column '{CSV_COLUMNS[field]}'" if field < len(CSV_COLUMNS) else ""
        raise LogFormatError(f"{path}: line {line_no}{column}: byte 0x{ord(bad.group()) - 0xDC00:02x} "
                             "is not UTF-8 text")


def _parse_csv_line(path: Path, line_no: int, line: str) -> tuple[float, float, float, int, int]:
    """Slow path: one CSV line parsed by the row parser, or the error naming what is wrong."""
    _check_utf8(path, line_no, line)
    try:
        return parse_csv_row(line)
    except CsvRowError as exc:
        raise LogFormatError(f"{path}: line {line_no}{exc.detail}") from None


def _parse_csv_block(path: Path, lines: list[str], first_line_no: int) -> np.ndarray:
    for k, line in enumerate(lines):
        if not line.strip():
            raise LogFormatError(f"{path}: line {first_line_no + k}: empty line inside the log")
    try:
        return np.loadtxt(lines, delimiter=",", dtype=ROW_DTYPE, comments=None, ndmin=1)
    except ValueError:  # its message has a chunk-relative row: the row parser names the line, or decides
        return np.array([_parse_csv_line(path, first_line_no + k, line) for k, line in enumerate(lines)],
                        dtype=ROW_DTYPE)


def check_csv_header(path: Path, header: str) -> None:
    """The CSV header line must name exactly ``CSV_COLUMNS``; else a `LogFormatError` on line 1."""
    if header.startswith("\ufeff"):
        header = header[1:]
    names = [h.strip() for h in header.strip().split(",")]
    if names == list(CSV_COLUMNS):
        return
    missing = [c for c in CSV_COLUMNS if c not in names]
    unknown = [c for c in names if c not in CSV_COLUMNS]
    if missing:
        detail = f"missing column '{missing[0]}'" + (f" (also {missing[1:]})" if len(missing) > 1 else "")
    elif unknown:
        detail = f"unknown column '{unknown[0]}'"
    else:
        detail = "columns out of order"
    raise LogFormatError(f"{path}: line 1: {detail}; the header must be exactly '{CSV_HEADER}'")


def _iter_csv(path: Path, chunk_samples: int, checker: _Checker) -> Iterator[RobotLog]:
    # surrogateescape: a byte that is not UTF-8 reaches the line checks, which name its line and column
    with path.open("r", encoding="utf-8", errors="surrogateescape", newline="") as fh:
        header = fh.readline()
        if not header:
            raise LogFormatError(f"{path}: line 1: empty file, expected the header '{CSV_HEADER}'")
        _check_utf8(path, 1, header)
        check_csv_header(path, header)
        line_no = 2
        pending_blank: int | None = None
        while True:
            lines = []
            for line in fh:
                line = line.rstrip("\r\n")
                if not line.strip():
                    if pending_blank is None:
                        pending_blank = line_no + len(lines)
                    lines.append(line)
                    continue
                if pending_blank is not None:
                    raise LogFormatError(f"{path}: line {pending_blank}: empty line inside the log")
                lines.append(line)
                if len(lines) >= chunk_samples:
                    break
            while lines and not lines[-1].strip():
                lines.pop()
            if not lines:
                return
            rows = _parse_csv_block(path, lines, line_no)
            log = rows_to_log(rows, str(path))
            first = line_no
            checker.check(log, lambda i, first=first: f"line {first + i}")
            line_no += len(lines)
            yield log


def read_rmlog_header(path: Path, fh: io.BufferedIOBase) -> tuple[float, int | None]:
    """(sample period s, row count or None if unknown) from a binary header read off ``fh``."""
    raw = fh.read(_FIXED_HEADER.size)
    if len(raw) < _FIXED_HEADER.size:
        raise LogFormatError(f"{path}: truncated binary header ({len(raw)} of {_FIXED_HEADER.size} bytes)")
    magic, version, period, wheels, n_fields, header_size, rows = _FIXED_HEADER.unpack(raw)
    if magic != RMLOG_MAGIC:
        raise LogFormatError(f"{path}: byte 0: not an .rmlog file (bad magic {magic!r})")
    if version != RMLOG_VERSION:
        raise LogFormatError(
            f"{path}: byte 7: unsupported .rmlog version {version} (this reader knows {RMLOG_VERSION})"
        )
    if wheels != 2:
        raise LogFormatError(f"{path}: byte 16: wheel count {wheels}, only 2 (left, right) is supported")
    if not (math.isfinite(period) and period > 0):
        raise LogFormatError(f"{path}: byte 8: sample period {period!r} s is not a positive number")
    if n_fields != len(ROW_DTYPE.names) or header_size != RMLOG_HEADER_SIZE:
        raise LogFormatError(
            f"{path}: byte 18: field layout of {n_fields} fields / {header_size} header bytes, "
            f"expected {len(ROW_DTYPE.names)} / {RMLOG_HEADER_SIZE}"
        )
    layout = fh.read(_FIELD_ENTRY.size * n_fields)
    if len(layout) < _FIELD_ENTRY.size * n_fields:
        raise LogFormatError(f"{path}: truncated binary header (field layout cut short)")
    for k, name in enumerate(ROW_DTYPE.names):
        fname, fcode = _FIELD_ENTRY.unpack_from(layout, k * _FIELD_ENTRY.size)
        fname = fname.rstrip(b"\x00").decode("ascii", "replace")
        fcode = fcode.rstrip(b"\x00").decode("ascii", "replace")
        expected = ROW_DTYPE.fields[name][0].str
        if fname != name or fcode != expected:
            raise LogFormatError(
                f"{path}: byte {_FIXED_HEADER.size + k * _FIELD_ENTRY.size}: field {k + 1} is "
                f"'{fname}' {fcode}, expected '{name}' {expected}"
            )
    return period, None if rows == RMLOG_UNKNOWN_ROWS else int(rows)


def _binary_row(index: int) -> str:
    """Where row ``index`` (0-based) sits in an .rmlog file, as error messages name it."""
    return f"row {index + 1} (byte {RMLOG_HEADER_SIZE + index * ROW_DTYPE.itemsize})"


def _iter_rmlog(path: Path, chunk_samples: int, checker: _Checker) -> Iterator[RobotLog]:
    size = path.stat().st_size
    with path.open("rb") as fh:
        period, rows = read_rmlog_header(path, fh)
        if checker.sample_period_s is not None and abs(period - checker.sample_period_s) > (
            PERIOD_TOLERANCE_FRAC * checker.sample_period_s
        ):
            raise LogFormatError(
                f"{path}: byte 8: header sample period {period!r} s differs from the profile's "
                f"{checker.sample_period_s!r} s"
            )
        available, extra = divmod(size - RMLOG_HEADER_SIZE, ROW_DTYPE.itemsize)
        if rows is None and extra:
            raise LogFormatError(
                f"{path}: {_binary_row(available)}: truncated binary row ({extra} of {ROW_DTYPE.itemsize} bytes)"
            )
        if rows is not None and available < rows:
            raise LogFormatError(
                f"{path}: {_binary_row(available)}: "
                f"truncated binary log, header says {rows} rows but the file holds {available}"
                + (f" and {extra} stray bytes" if extra else "")
            )
        if rows is not None and size > RMLOG_HEADER_SIZE + rows * ROW_DTYPE.itemsize:
            end = RMLOG_HEADER_SIZE + rows * ROW_DTYPE.itemsize
            raise LogFormatError(f"{path}: byte {end}: header says {rows} rows, file holds more "
                                 f"({size - end} bytes after row {rows})")
        total = available if rows is None else rows
        done = 0
        while done < total:
            take = min(chunk_samples, total - done)
            buf = fh.read(take * ROW_DTYPE.itemsize)
            log = rows_to_log(np.frombuffer(buf, dtype=ROW_DTYPE), str(path))
            first = done
            checker.check(log, lambda i, first=first: _binary_row(first + i))
            done += take
            yield log


def iter_log_chunks(
    path: str | Path,
    chunk_samples: int,
    *,
    sample_period_s: float | None = None,
    max_counts_per_sample: int | None = None,
    max_current_a: float | None = None,
) -> Iterator[RobotLog]:
    """Read a long log chunk by chunk (validation continues across chunk edges). Each limit given
    is checked: the time step (``sample_period_s``), the encoder increment per sample
    (``max_counts_per_sample``, ``pipeline.encoder_jump_limit``), the magnitude of a current
    reference (``max_current_a``, ``pipeline.current_ref_limit_a``)."""
    path = Path(path)
    if chunk_samples < 1:
        raise ValueError(f"chunk_samples must be >= 1, got {chunk_samples}")
    if not path.is_file():
        raise LogFormatError(f"{path}: no such log file")
    checker = _Checker(path, sample_period_s, max_counts_per_sample, max_current_a)
    if _is_binary(path):
        yield from _iter_rmlog(path, chunk_samples, checker)
    else:
        yield from _iter_csv(path, chunk_samples, checker)


def read_log(
    path: str | Path,
    *,
    sample_period_s: float | None = None,
    max_counts_per_sample: int | None = None,
    max_current_a: float | None = None,
) -> RobotLog:
    """Read a whole CSV or ``.rmlog`` log (format chosen by content), validated as
    ``iter_log_chunks`` does."""
    chunks = list(
        iter_log_chunks(
            path, 1 << 20, sample_period_s=sample_period_s, max_counts_per_sample=max_counts_per_sample,
            max_current_a=max_current_a,
        )
    )
    if not chunks:
        raise LogFormatError(f"{path}: line 2: the log has a header but no samples")
    return RobotLog.concatenate(chunks, source=str(path))


def _log_rows(log: RobotLog) -> np.ndarray:
    rows = np.empty(len(log), dtype=ROW_DTYPE)
    rows["time_s"] = log.time_s
    rows["current_ref_left_a"] = log.current_ref_a[:, 0]
    rows["current_ref_right_a"] = log.current_ref_a[:, 1]
    rows["encoder_left_counts"] = log.encoder_counts[:, 0]
    rows["encoder_right_counts"] = log.encoder_counts[:, 1]
    return rows


def rmlog_header(sample_period_s: float, rows: int | None) -> bytes:
    """The binary header (``rows=None``: unknown count, for writers that stream)."""
    head = _FIXED_HEADER.pack(
        RMLOG_MAGIC,
        RMLOG_VERSION,
        float(sample_period_s),
        2,
        len(ROW_DTYPE.names),
        RMLOG_HEADER_SIZE,
        RMLOG_UNKNOWN_ROWS if rows is None else rows,
    )
    layout = b"".join(
        _FIELD_ENTRY.pack(name.encode("ascii"), ROW_DTYPE.fields[name][0].str.encode("ascii"))
        for name in ROW_DTYPE.names
    )
    return head + layout


def write_log(path: str | Path, log: RobotLog, *, sample_period_s: float | None = None) -> Path:
    """Write ``log`` as ``.rmlog`` when the suffix says so, else as CSV.

    CSV numbers use Python's shortest round-trip repr, so reading back is exact.
    The binary header's period is ``sample_period_s`` or the log's median time step.
    """
    path = Path(path)
    if path.suffix == ".rmlog":
        if sample_period_s is None:
            sample_period_s = float(np.median(np.diff(log.time_s))) if len(log) > 1 else 0.0
        if not sample_period_s > 0:
            raise ValueError("write_log: a one-sample .rmlog needs sample_period_s")
        with path.open("wb") as fh:
            fh.write(rmlog_header(sample_period_s, len(log)))
            fh.write(_log_rows(log).tobytes())
        return path
    t = log.time_s.tolist()
    cur = log.current_ref_a.tolist()
    cnt = log.encoder_counts.tolist()
    with path.open("w", encoding="utf-8", newline="\n") as fh:
        fh.write(CSV_HEADER + "\n")
        fh.writelines(f"{t[k]!r},{cur[k][0]!r},{cur[k][1]!r},{cnt[k][0]},{cnt[k][1]}\n" for k in range(len(t)))
    return path
