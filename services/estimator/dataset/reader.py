"""Reader for wheel-service logs: per-side motor current and wheel speed on a uniform time grid.

Real robots rarely log what the paper's observer wants (current reference and encoder counts at
kHz); many log what their motor driver reports, a few times a second. A column mapping (TOML,
``borealtc.toml`` is the shipped one) says which columns hold time, left/right current and
left/right wheel speed, in which units, whether the current is signed or an unsigned magnitude,
the driver's bias and the gear efficiency, so any dataset of this kind loads the same way.

Every problem in a file is a ``DatasetFormatError`` naming the file, the line and the column.
``load_dataset`` keeps going past a bad file and counts it in ``Dataset.rejected``.
"""

from __future__ import annotations

import codecs
import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from services.estimator.profile import PROFILE_DIR, RobotProfile, load_profile
from services.estimator.twin.tomlfile import Strict as _Strict
from services.estimator.twin.tomlfile import TwinFileError, read_toml

MAPPING_DIR = Path(__file__).parent
DEFAULT_MAPPING = MAPPING_DIR / "borealtc.toml"

_TIME_SCALE_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_CURRENT_SCALE_A = {"A": 1.0, "mA": 1e-3}
GZIP_MAGIC = b"\x1f\x8b"


class DatasetFormatError(ValueError):
    """A dataset file or mapping that cannot be used; the message names file, line and column."""


class Columns(_Strict):
    """Header names of the columns the reader needs (``label`` only in row-labelled runs)."""

    time: str
    current_left: str
    current_right: str
    speed_left: str
    speed_right: str
    label: str | None = None


class Units(_Strict):
    time: Literal["s", "ms", "us", "ns"] = "s"
    current: Literal["A", "mA"] = "A"
    speed: Literal["m/s", "rad/s"] = "m/s"


class CurrentModel(_Strict):
    """How the logged current becomes wheel torque: K_t * n * eta * (|I| - bias)."""

    signed: bool
    bias_a: float = Field(ge=0)
    gear_efficiency: float = Field(gt=0, le=1)


class Timing(_Strict):
    sample_period_s: float = Field(gt=0)
    period_tolerance_frac: float = Field(default=0.05, gt=0, le=0.5)


class DatasetMapping(_Strict):
    name: str
    description: str = ""
    profile: str
    file_glob: str = "*.csv"
    mixed_dirs: list[str] = []
    columns: Columns
    units: Units = Units()
    current: CurrentModel
    timing: Timing

    def profile_path(self, mapping_file: Path) -> Path:
        """The profile named by the mapping: next to the mapping file, else in the profile dir."""
        named = Path(self.profile)
        if named.is_absolute():
            return named
        beside = mapping_file.parent / named
        return beside if beside.exists() else PROFILE_DIR / named


def load_mapping(path: str | Path | None = None) -> DatasetMapping:
    """Read and validate a column-mapping TOML; ``None`` gives the shipped BorealTC mapping."""
    try:
        return read_toml(path if path is not None else DEFAULT_MAPPING, DatasetMapping)
    except TwinFileError as exc:
        raise DatasetFormatError(str(exc)) from exc


def load_mapping_and_profile(path: str | Path | None = None) -> tuple[DatasetMapping, RobotProfile]:
    """The mapping and the robot profile it names."""
    path = Path(path) if path is not None else DEFAULT_MAPPING
    mapping = load_mapping(path)
    return mapping, load_profile(mapping.profile_path(path))


@dataclass(frozen=True)
class WheelRun:
    """One run of a wheel-service log, converted to SI, columns [left, right].

    ``current_a`` is as logged (an unsigned magnitude when the mapping says so, bias included);
    ``row_labels`` holds the per-row terrain of row-labelled runs ("" = unlabelled), else None.
    """

    time_s: np.ndarray
    current_a: np.ndarray
    speed_mps: np.ndarray
    terrain: str | None
    run_id: str
    source: str
    row_labels: np.ndarray | None = None

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])


def _parse_number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DatasetFormatError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(value):
        raise DatasetFormatError(f"{where}: {text.strip()!r} is not a finite number")
    return value


def _read_text(path: Path) -> str:
    """The file as text: UTF-8, a leading byte-order mark dropped (spreadsheet exports write one).

    Anything else (a gzip, Latin-1) is one error naming the line of the first undecodable byte, so
    that ``load_dataset`` rejects that file and goes on with the others.
    """
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DatasetFormatError(f"{path}: cannot open: {exc.strerror}") from exc
    body = raw.removeprefix(codecs.BOM_UTF8)
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = body.count(b"\n", 0, exc.start) + 1
        what = "gzip-compressed: decompress it first" if body.startswith(GZIP_MAGIC) else exc.reason
        raise DatasetFormatError(
            f"{path}: line {line}: not UTF-8 text (byte 0x{body[exc.start]:02x} at offset {exc.start}, {what})"
        ) from None


def read_wheel_csv(
    path: str | Path,
    mapping: DatasetMapping,
    *,
    wheel_radius_m: float | None = None,
    terrain: str | None = None,
    run_id: str | None = None,
    row_labelled: bool = False,
) -> WheelRun:
    """Read one wheel-service CSV through ``mapping``; errors name file, line and column.

    ``wheel_radius_m`` is needed only when the mapping's speed unit is rad/s. A ``row_labelled``
    run (a ``mixed_dirs`` file) must have the mapping's label column: without it the run has no
    truth to score, which would otherwise drop it from the evaluation without a word.
    """
    path = Path(path)
    cols = mapping.columns
    if mapping.units.speed == "rad/s" and wheel_radius_m is None:
        raise DatasetFormatError(f"{path}: speeds in rad/s need the wheel radius (from the profile)")
    speed_scale = wheel_radius_m if mapping.units.speed == "rad/s" else 1.0
    text = _read_text(path)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
        if header is None:
            raise DatasetFormatError(f"{path}: line 1: empty file, expected a header row")
        header = [name.strip() for name in header]
        numeric = [cols.time, cols.current_left, cols.current_right, cols.speed_left, cols.speed_right]
        if row_labelled and not cols.label:
            raise DatasetFormatError(f"{path}: a row-labelled run, but the mapping names no columns.label")
        missing = [name for name in numeric + ([cols.label] if row_labelled else []) if name not in header]
        if missing:
            raise DatasetFormatError(
                f"{path}: line 1: missing column(s) {', '.join(repr(m) for m in missing)}"
                f" (header has {', '.join(header)})"
            )
        index = [header.index(name) for name in numeric]
        label_index = header.index(cols.label) if cols.label and cols.label in header else None
        values: list[list[float]] = []
        labels: list[str] = []
        for line_no, row in enumerate(reader, start=2):
            if not row:
                continue
            if len(row) != len(header):
                raise DatasetFormatError(
                    f"{path}: line {line_no}: {len(row)} fields, the header has {len(header)}"
                )
            parsed = []
            for name, col in zip(numeric, index):
                parsed.append(
                    _parse_number(row[col], f"{path}: line {line_no}, column {col + 1} ({name!r})")
                )
            values.append(parsed)
            if label_index is not None:
                labels.append(row[label_index].strip())
    except csv.Error as exc:  # e.g. a field over csv.field_size_limit(), an unclosed quote
        raise DatasetFormatError(f"{path}: line {reader.line_num}: not a CSV row ({exc})") from None
    if len(values) < 2:
        raise DatasetFormatError(f"{path}: line {len(values) + 2}: fewer than two data rows")
    data = np.asarray(values, dtype=np.float64)
    time_s = data[:, 0] * _TIME_SCALE_S[mapping.units.time]
    _check_uniform_time(path, time_s, mapping.timing, index[0] + 1, cols.time)
    current_a = data[:, 1:3] * _CURRENT_SCALE_A[mapping.units.current]
    if not mapping.current.signed:
        negative = np.argwhere(current_a < 0)
        if negative.size:
            row, side = negative[0]
            raise DatasetFormatError(
                f"{path}: line {row + 2}, column {index[1 + side] + 1} ({numeric[1 + side]!r}):"
                f" negative current {data[row, 1 + side]} but the mapping says currents are unsigned"
            )
    return WheelRun(
        time_s=time_s,
        current_a=current_a,
        speed_mps=data[:, 3:5] * speed_scale,
        terrain=terrain,
        run_id=run_id if run_id is not None else path.stem,
        source=str(path),
        row_labels=np.asarray(labels, dtype=object) if label_index is not None else None,
    )


def _check_uniform_time(path: Path, time_s: np.ndarray, timing: Timing, column: int, name: str) -> None:
    """Features assume a uniform grid: every step must be the period within the tolerance."""
    steps = np.diff(time_s)
    bad = np.flatnonzero(np.abs(steps - timing.sample_period_s) > timing.period_tolerance_frac * timing.sample_period_s)
    if bad.size:
        k = int(bad[0])
        raise DatasetFormatError(
            f"{path}: line {k + 3}, column {column} ({name!r}): time step {steps[k]:.6g} s from the"
            f" previous row, expected a uniform {timing.sample_period_s:.6g} s"
            f" (+/- {100 * timing.period_tolerance_frac:g} %)"
        )


@dataclass(frozen=True)
class Dataset:
    """Runs of a dataset directory: ``runs`` labelled by their terrain directory, ``mixed`` labelled
    row by row, ``rejected`` one error message per file that could not be read."""

    root: Path
    runs: list[WheelRun]
    mixed: list[WheelRun]
    rejected: list[str] = field(default_factory=list)

    @property
    def terrains(self) -> list[str]:
        return sorted({run.terrain for run in self.runs if run.terrain is not None})


def load_dataset(
    root: str | Path,
    mapping: DatasetMapping,
    *,
    wheel_radius_m: float | None = None,
    max_runs_per_terrain: int | None = None,
) -> Dataset:
    """Every ``<TERRAIN>/<file_glob>`` run under ``root``; bad files are counted, not fatal.

    ``max_runs_per_terrain`` must be >= 1: sliced with 0 or a negative count, each terrain's list
    would silently lose its last files instead of keeping its first ones.
    """
    if max_runs_per_terrain is not None and max_runs_per_terrain < 1:
        raise ValueError(f"max_runs_per_terrain must be >= 1, got {max_runs_per_terrain}")
    root = Path(root)
    if not root.is_dir():
        raise DatasetFormatError(f"{root}: not a directory")
    runs: list[WheelRun] = []
    mixed: list[WheelRun] = []
    rejected: list[str] = []
    for terrain_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        is_mixed = terrain_dir.name in mapping.mixed_dirs
        files = sorted(terrain_dir.glob(mapping.file_glob))
        if max_runs_per_terrain is not None and not is_mixed:
            files = files[:max_runs_per_terrain]
        for file in files:
            try:
                run = read_wheel_csv(
                    file,
                    mapping,
                    wheel_radius_m=wheel_radius_m,
                    terrain=None if is_mixed else terrain_dir.name,
                    run_id=f"{terrain_dir.name}/{file.stem}",
                    row_labelled=is_mixed,
                )
            except DatasetFormatError as exc:
                rejected.append(str(exc))
                continue
            (mixed if is_mixed else runs).append(run)
    if not runs and not mixed:
        raise DatasetFormatError(
            f"{root}: no readable '{mapping.file_glob}' files in terrain subdirectories"
            + (f" ({len(rejected)} rejected: {rejected[0]})" if rejected else "")
        )
    return Dataset(root=root, runs=runs, mixed=mixed, rejected=rejected)
