"""Messages a robot publishes: torque batches, poses, terrain observations, status.

Frames follow REP-103/105: SI units, body x forward, y left, yaw counter-clockwise. Off the robot the
frames are prefixed with the robot id (``r7/odom``, ``r7/base_link``); ``map`` is the fleet frame.
The robot's dead-reckoned ``odom`` frame drifts with distance, so poses and observations carry the
distance driven since the last absolute fix (``distance_since_fix_m``): the mapper weights an
observation down as that grows.
"""

from __future__ import annotations

import math
import struct
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, PlainSerializer, PlainValidator, ValidationError, WithJsonSchema, model_validator

from schemas.base import (
    MAX_LABELS,
    MAX_PATH_POINTS,
    MAX_SPECTRUM_BINS,
    Label,
    NonNegative,
    Probability,
    RobotId,
    RunId,
    Seq,
    WireError,
    WireModel,
    check_payload_size,
    validation_error,
)
from schemas.keys import KeyExprError, parse_robot_key, valid_robot_id, valid_run_id

MAX_TORQUE_SAMPLES = 65_536
MAX_OUTLIERS = 512
PROBABILITY_SUM_TOLERANCE = 1e-3

MAX_WHEEL_TORQUE_NM = 1e4
"""Bound on every wheel torque figure of an observation, N*m: a hundred times what a 100 kg robot's
wheel motors deliver (the Husky's ~70 N*m). Unbounded finite torques overflowed the mapper's sums of
squares (``1e200 ** 2``), so the schema refuses them before they reach any sum."""
MAX_CUTOFF_HZ = 1e5
"""Bound on a 3 dB cutoff, Hz: fifty times the estimator's 2 kHz sampling rate, so any real spectrum's
cutoff passes and a sum of cutoffs stays finite."""
WheelTorque = Annotated[float, Field(ge=-MAX_WHEEL_TORQUE_NM, le=MAX_WHEEL_TORQUE_NM)]
"""A wheel torque figure, N*m, within +-`MAX_WHEEL_TORQUE_NM`."""
TorqueSpread = Annotated[float, Field(ge=0, le=MAX_WHEEL_TORQUE_NM)]
"""A non-negative torque figure (spread, amplitude), N*m, at most `MAX_WHEEL_TORQUE_NM`."""
Cutoff = Annotated[float, Field(ge=0, le=MAX_CUTOFF_HZ)]
"""A 3 dB cutoff, Hz, within [0, `MAX_CUTOFF_HZ`]."""

Coordinate = Annotated[float, Field(ge=-1e7, le=1e7)]
"""A path coordinate, metres: bounded so a path placed in ``map`` stays far inside float precision."""
Point = tuple[Coordinate, Coordinate]


def _odom_frame(robot_id: str) -> str:
    return f"{robot_id}/odom"


def _base_frame(robot_id: str) -> str:
    return f"{robot_id}/base_link"


class MapToOdom(WireModel):
    """The ``map -> {robot}/odom`` transform: where the robot's odom origin sits in the fleet map.

    A point ``p_odom`` is ``R(yaw_rad) p_odom + (x_m, y_m)`` in ``map``. For a robot started at a known
    pose this is its start pose; a localisation fix replaces it (and resets ``distance_since_fix_m``).
    """

    frame_id: Literal["map"] = "map"
    child_frame_id: str = Field(pattern=r"^[a-z0-9][a-z0-9_-]{0,31}/odom$")
    x_m: float = Field(ge=-1e7, le=1e7)
    y_m: float = Field(ge=-1e7, le=1e7)
    yaw_rad: float = Field(ge=-4 * math.pi, le=4 * math.pi)

    def apply(self, points_odom_m: np.ndarray) -> np.ndarray:
        """Points (n, 2) in the odom frame -> the same points (n, 2) in the map frame."""
        pts = np.asarray(points_odom_m, dtype=np.float64).reshape(-1, 2)
        return odom_to_map(pts, math.cos(self.yaw_rad), math.sin(self.yaw_rad), self.x_m, self.y_m)


def odom_to_map(points_odom_m: np.ndarray, cos_yaw, sin_yaw, x_m, y_m) -> np.ndarray:
    """``R(yaw) p + (x, y)`` for points (n, 2); the transform's terms are scalars or per-point (n,) arrays,
    so the mapper moves a whole batch of paths, each by its own `MapToOdom`, in one call."""
    px, py = points_odom_m[:, 0], points_odom_m[:, 1]
    return np.stack([cos_yaw * px - sin_yaw * py + x_m, sin_yaw * px + cos_yaw * py + y_m], axis=1)


class Pose(WireModel):
    """``{robot}/odom -> {robot}/base_link`` at ``time_s`` (nav_msgs/Odometry, planar)."""

    robot_id: RobotId
    run_id: RunId
    seq: Seq
    time_s: float = Field(ge=0)
    frame_id: str
    child_frame_id: str
    x_m: float
    y_m: float
    yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float
    distance_since_fix_m: NonNegative
    covariance: tuple[float, ...] | None = Field(
        default=None,
        min_length=36,
        max_length=36,
        description="Row-major 6x6 (x, y, z, roll, pitch, yaw) pose covariance, REP-103 order",
    )
    map_to_odom: MapToOdom | None = None

    @model_validator(mode="after")
    def _frames(self) -> "Pose":
        if self.frame_id != _odom_frame(self.robot_id):
            raise ValueError(f"frame_id must be '{_odom_frame(self.robot_id)}'")
        if self.child_frame_id != _base_frame(self.robot_id):
            raise ValueError(f"child_frame_id must be '{_base_frame(self.robot_id)}'")
        if self.map_to_odom is not None and self.map_to_odom.child_frame_id != self.frame_id:
            raise ValueError("map_to_odom.child_frame_id must equal frame_id")
        return self


class WheelStats(WireModel):
    """One wheel's statistics over one window: the estimator's `WheelWindowStats`, field for field.

    Torques are wheel side, N*m, friction compensated and inertia removed; ``cr`` is eq. (6)'s
    ``tau_roll / (R N_w)``. ``outliers_nm`` is truncated to `MAX_OUTLIERS` values by the sender.
    """

    mean_torque_nm: WheelTorque
    std_torque_nm: TorqueSpread
    q1_nm: WheelTorque
    median_nm: WheelTorque
    q3_nm: WheelTorque
    whisker_low_nm: WheelTorque
    whisker_high_nm: WheelTorque
    outliers_nm: tuple[WheelTorque, ...] = Field(default=(), max_length=MAX_OUTLIERS)
    cr: float = Field(ge=-1.0, le=2.0)
    cutoff_hz: Cutoff | None
    eccentricity_nm: TorqueSpread


class ObserverSettings(WireModel):
    """The observer bandwidths the torque came through: a cutoff feature is a terrain property only
    when it sits far below these."""

    sample_period_s: float = Field(gt=0, le=0.1)
    velocity_bandwidth_radps: float = Field(gt=0)
    dob_bandwidth_radps: float = Field(gt=0)
    rtob_bandwidth_radps: float = Field(gt=0)
    acceleration_bandwidth_radps: float = Field(gt=0)


class RobotGeometry(WireModel):
    """The constants that turn torque into C_r, so robots of different sizes share one map."""

    wheel_radius_m: float = Field(gt=0)
    track_width_m: float = Field(gt=0)
    normal_load_left_n: float = Field(gt=0)
    normal_load_right_n: float = Field(gt=0)


class TerrainObservation(WireModel):
    """One steady window of one robot: where it drove, what the wheels felt, what it was classified as.

    ``path_odom_m`` is the base_link path over the window in ``frame_id`` (``{robot}/odom``), at least
    one point; the mapper places it with ``map_to_odom`` and rasterises it. ``distance_since_fix_m``
    is the odometry distance since the last absolute fix at the window's end.
    """

    robot_id: RobotId
    run_id: RunId
    seq: Seq
    t_start_s: float = Field(ge=0)
    t_end_s: float = Field(ge=0)
    frame_id: str
    path_odom_m: tuple[Point, ...] = Field(min_length=1, max_length=MAX_PATH_POINTS)
    map_to_odom: MapToOdom
    distance_since_fix_m: NonNegative
    distance_m: NonNegative
    speed_mps: float
    left: WheelStats
    right: WheelStats
    cr: float = Field(ge=-1.0, le=2.0)
    cutoff_hz: Cutoff | None
    label: Label
    probabilities: dict[Label, Probability] = Field(min_length=1, max_length=MAX_LABELS)
    classifier_method: str = Field(min_length=1, max_length=32)
    observer: ObserverSettings
    geometry: RobotGeometry
    spectrum_freq_hz: tuple[NonNegative, ...] = Field(default=(), max_length=MAX_SPECTRUM_BINS)
    spectrum_psd: tuple[NonNegative, ...] = Field(default=(), max_length=MAX_SPECTRUM_BINS)

    @model_validator(mode="after")
    def _consistent(self) -> "TerrainObservation":
        if self.t_end_s < self.t_start_s:
            raise ValueError("t_end_s must not be before t_start_s")
        if self.frame_id != _odom_frame(self.robot_id):
            raise ValueError(f"frame_id must be '{_odom_frame(self.robot_id)}'")
        if self.map_to_odom.child_frame_id != self.frame_id:
            raise ValueError("map_to_odom.child_frame_id must equal frame_id")
        if self.label not in self.probabilities:
            raise ValueError("label must be one of the probabilities' keys")
        total = sum(self.probabilities.values())
        if abs(total - 1.0) > PROBABILITY_SUM_TOLERANCE:
            raise ValueError(f"probabilities must sum to 1 (got {total:.6f})")
        if len(self.spectrum_freq_hz) != len(self.spectrum_psd):
            raise ValueError("spectrum_freq_hz and spectrum_psd must have the same length")
        return self

    def path_map_m(self) -> np.ndarray:
        """The window's path (n, 2) in the fleet ``map`` frame."""
        return self.map_to_odom.apply(self.path_odom_m)


class RobotStatus(WireModel):
    """A robot's own report of what it is doing (published on change and every few seconds)."""

    robot_id: RobotId
    run_id: RunId
    seq: Seq
    time_s: float = Field(ge=0)
    state: Literal["starting", "driving", "idle", "finished", "error"]
    mission: str = Field(default="", max_length=200)
    profile_name: str = Field(default="", max_length=100)
    samples_processed: int = Field(default=0, ge=0)
    observations_published: int = Field(default=0, ge=0)
    detail: str = Field(default="", max_length=500)


def _to_torque_array(value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype not in (np.float32, np.float64):
        if arr.dtype.kind not in "iuf":
            raise ValueError("torque_nm must be numbers")
        arr = arr.astype(np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"torque_nm must have shape (n, 2) [left, right], got {arr.shape}")
    if not 1 <= arr.shape[0] <= MAX_TORQUE_SAMPLES:
        raise ValueError(f"torque_nm must have 1..{MAX_TORQUE_SAMPLES} rows, got {arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ValueError("torque_nm must be finite")
    arr = np.array(arr, copy=True)
    arr.flags.writeable = False
    return arr


TorqueArray = Annotated[
    np.ndarray,
    PlainValidator(_to_torque_array),
    PlainSerializer(lambda a: a.tolist(), return_type=list),
    WithJsonSchema(
        {
            "type": "array",
            "minItems": 1,
            "maxItems": MAX_TORQUE_SAMPLES,
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
            "description": "Per sample [left, right] wheel torque, N*m, wheel side",
        }
    ),
]

TORQUE_MAGIC = b"RMTQ"
TORQUE_HEADER = struct.Struct("<4sBBBBQddIB3x")
"""Little-endian 40-byte header of a binary torque batch (see `TorqueBatch.to_bytes`)."""
_DTYPE_CODES = {1: np.dtype("<f4"), 2: np.dtype("<f8")}
_SIGNAL_CODES = {0: "rolling", 1: "rtob", 2: "dob"}


class TorqueBatch(WireModel):
    """A contiguous run of per-sample wheel torques from one robot, for live plots and recording.

    On the wire it is the compact binary of `to_bytes` (the JSON form exists for the schema file and
    debugging). Sample ``k`` is at ``start_time_s + k * sample_period_s`` on the robot's clock.
    """

    robot_id: RobotId
    run_id: RunId
    seq: Seq
    start_time_s: float = Field(ge=0)
    sample_period_s: float = Field(gt=0, le=1.0)
    signal: Literal["rolling", "rtob", "dob"] = "rolling"
    torque_nm: TorqueArray

    def to_bytes(self) -> bytes:
        """Binary layout, little-endian:

        ====== ==== ==========================================================
        offset size field
        ====== ==== ==========================================================
        0      4    magic ``b"RMTQ"``
        4      1    schema_version (u8, 1)
        5      1    dtype of the array: 1 = float32, 2 = float64
        6      1    robot_id length L_r (u8), ASCII
        7      1    run_id length L_u (u8), ASCII
        8      8    seq (u64)
        16     8    start_time_s (f64)
        24     8    sample_period_s (f64)
        32     4    n_samples (u32)
        36     1    signal: 0 = rolling, 1 = rtob, 2 = dob (u8)
        37     3    zero padding
        40     L_r  robot_id, then L_u bytes run_id
        40+L   8n/16n torque_nm row-major (n, 2): left, right per sample
        ====== ==== ==========================================================
        """
        arr = self.torque_nm
        code = 1 if arr.dtype == np.float32 else 2
        robot = self.robot_id.encode("ascii")
        run = self.run_id.encode("ascii")
        signal = next(k for k, v in _SIGNAL_CODES.items() if v == self.signal)
        header = TORQUE_HEADER.pack(
            TORQUE_MAGIC, self.schema_version, code, len(robot), len(run), self.seq,
            self.start_time_s, self.sample_period_s, arr.shape[0], signal,
        )
        return header + robot + run + np.ascontiguousarray(arr, dtype=_DTYPE_CODES[code]).tobytes()

    @classmethod
    def from_bytes(cls, payload: bytes | bytearray | memoryview) -> "TorqueBatch":
        """Decode `to_bytes`; a malformed payload raises `WireError` (reason ``bad_binary``/``schema``)."""
        data = bytes(payload)
        check_payload_size("TorqueBatch", data)
        if len(data) < TORQUE_HEADER.size:
            raise WireError("bad_binary", f"TorqueBatch: {len(data)} bytes is shorter than the {TORQUE_HEADER.size}-byte header")
        magic, version, code, n_robot, n_run, seq, t0, dt, n, signal = TORQUE_HEADER.unpack_from(data)
        if magic != TORQUE_MAGIC:
            raise WireError("bad_binary", f"TorqueBatch: magic {magic!r} is not {TORQUE_MAGIC!r}", "magic")
        if version != 1:
            raise WireError("schema", f"TorqueBatch: schema_version {version} is not 1", "schema_version")
        if code not in _DTYPE_CODES:
            raise WireError("bad_binary", f"TorqueBatch: dtype code {code} is not 1 or 2", "dtype")
        if signal not in _SIGNAL_CODES:
            raise WireError("bad_binary", f"TorqueBatch: signal code {signal} is not 0, 1 or 2", "signal")
        dtype = _DTYPE_CODES[code]
        offset = TORQUE_HEADER.size
        expected = offset + n_robot + n_run + n * 2 * dtype.itemsize
        if len(data) != expected:
            raise WireError("bad_binary", f"TorqueBatch: {len(data)} bytes, header says {expected}", "n_samples")
        try:
            robot_id = data[offset : offset + n_robot].decode("ascii")
            run_id = data[offset + n_robot : offset + n_robot + n_run].decode("ascii")
        except UnicodeDecodeError as exc:
            raise WireError("bad_binary", "TorqueBatch: robot_id/run_id are not ASCII", "robot_id") from exc
        if not valid_robot_id(robot_id):
            raise WireError("schema", f"TorqueBatch: robot_id {robot_id!r} is not a valid id", "robot_id")
        if not valid_run_id(run_id):
            raise WireError("schema", f"TorqueBatch: run_id {run_id!r} is not a valid id", "run_id")
        arr = np.frombuffer(data, dtype=dtype, offset=offset + n_robot + n_run).reshape(n, 2)
        try:
            return cls(robot_id=robot_id, run_id=run_id, seq=seq, start_time_s=t0, sample_period_s=dt,
                       signal=_SIGNAL_CODES[signal], torque_nm=arr)
        except ValidationError as exc:
            raise validation_error(exc, "TorqueBatch") from exc


def check_key_robot(key: str, kind: str, message: WireModel) -> None:
    """Refuse a message whose body names another robot than its key (``robot_mismatch``)."""
    try:
        key_robot, key_kind = parse_robot_key(key)
    except KeyExprError as exc:
        raise WireError("bad_key", str(exc), "key") from exc
    if key_kind != kind:
        raise WireError("bad_key", f"key {key!r} is not a {kind} key", "key")
    body_robot = getattr(message, "robot_id", None)
    if body_robot != key_robot:
        raise WireError("robot_mismatch", f"key names robot {key_robot!r}, body names {body_robot!r}", "robot_id")
