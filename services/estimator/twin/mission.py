"""Missions: what the robot is told to drive, as a sequence of segments.

Mission file (TOML), segments run in order::

    settle_s = 1.0                       # standing still after the last segment
    [[segment]]
    kind = "straight"                    # trapezoid speed profile, rest to rest
    distance_m = 10.0
    speed_mps = 0.1                      # cruise speed; negative drives backwards
    accel_mps2 = 0.3
    [[segment]]
    kind = "arc"                         # constant curvature, trapezoid speed, rest to rest
    radius_m = 2.0
    angle_deg = 90.0                     # positive turns left (counter-clockwise)
    speed_mps = 0.2
    accel_mps2 = 0.3
    [[segment]]
    kind = "turn"                        # in place, trapezoid yaw rate
    angle_deg = -90.0
    yaw_rate_radps = 0.8
    yaw_accel_radps2 = 1.5
    [[segment]]
    kind = "pause"
    duration_s = 2.0
    [[segment]]
    kind = "hold"                        # ramp from the previous speed, then hold it
    speed_mps = -0.3                     # (freewheel friction identification, Fig. 8)
    accel_mps2 = 0.5
    duration_s = 4.0

A mission compiles to a table of constant-acceleration pieces for the body speed v
and yaw rate; the controller turns them into wheel speeds by inverse kinematics,
eq. (12)-(15).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numba import njit
from pydantic import Field, model_validator

from services.estimator.twin.tomlfile import Strict, read_toml

MISSION_DIR = Path(__file__).with_name("missions")

_REQUIRED = {
    "straight": ("distance_m", "speed_mps"),
    "arc": ("radius_m", "angle_deg", "speed_mps"),
    "turn": ("angle_deg", "yaw_rate_radps"),
    "pause": ("duration_s",),
    "hold": ("speed_mps", "duration_s"),
}
_ALLOWED = {
    "straight": {"distance_m", "speed_mps", "accel_mps2"},
    "arc": {"radius_m", "angle_deg", "speed_mps", "accel_mps2"},
    "turn": {"angle_deg", "yaw_rate_radps", "yaw_accel_radps2"},
    "pause": {"duration_s"},
    "hold": {"speed_mps", "duration_s", "accel_mps2"},
}


class Segment(Strict):
    kind: Literal["straight", "arc", "turn", "pause", "hold"]
    distance_m: float | None = Field(default=None, gt=0)
    speed_mps: float | None = None
    accel_mps2: float = Field(default=0.3, gt=0)
    radius_m: float | None = Field(default=None, gt=0)
    angle_deg: float | None = None
    yaw_rate_radps: float | None = Field(default=None, gt=0)
    yaw_accel_radps2: float = Field(default=1.5, gt=0)
    duration_s: float | None = Field(default=None, ge=0)

    @model_validator(mode="after")
    def _fields_fit_kind(self) -> Segment:
        for name in _REQUIRED[self.kind]:
            if getattr(self, name) is None:
                raise ValueError(f"a '{self.kind}' segment needs '{name}'")
        given = {k for k in self.model_fields_set if k != "kind"}
        extra = sorted(given - _ALLOWED[self.kind])
        if extra:
            raise ValueError(f"'{extra[0]}' does not apply to a '{self.kind}' segment")
        if self.kind in ("straight", "arc") and self.speed_mps == 0:
            raise ValueError(f"a '{self.kind}' segment needs a non-zero 'speed_mps'")
        if self.kind == "arc" and self.speed_mps < 0:
            raise ValueError("an 'arc' segment drives forwards: 'speed_mps' must be > 0")
        return self


class MissionFile(Strict):
    settle_s: float = Field(default=1.0, ge=0)
    segment: list[Segment] = Field(min_length=1)


@dataclass(frozen=True)
class Pieces:
    """Constant-acceleration pieces: on [t_start_s[k], t_start_s[k+1]) v = v0 + a (t - t0)."""

    t_start_s: np.ndarray
    speed0_mps: np.ndarray
    accel_mps2: np.ndarray
    yaw_rate0_radps: np.ndarray
    yaw_accel_radps2: np.ndarray
    end_s: float  # after this everything is zero


def _trapezoid(distance: float, vmax: float, accel: float) -> list[tuple[float, float, float]]:
    """(duration, v0, a) pieces covering ``distance`` from rest to rest at most ``vmax``."""
    if distance >= vmax * vmax / accel:
        t_acc = vmax / accel
        t_cruise = (distance - vmax * vmax / accel) / vmax
        return [(t_acc, 0.0, accel), (t_cruise, vmax, 0.0), (t_acc, vmax, -accel)]
    peak = math.sqrt(distance * accel)
    return [(peak / accel, 0.0, accel), (peak / accel, peak, -accel)]


@dataclass(frozen=True)
class Mission:
    segments: tuple[Segment, ...]
    settle_s: float = 1.0
    source: str = ""

    def pieces(self) -> Pieces:
        """The mission as constant-acceleration pieces (see ``reference_at``)."""
        rows: list[tuple[float, float, float, float, float]] = []  # duration, v0, av, w0, aw
        speed = 0.0
        hold_accel = 0.5

        def stop() -> None:
            """Ramp down from a hold's speed to rest at that hold's rate: every other segment (and
            the end of the mission) starts from rest, and a step in the speed reference would ask
            the motors for a deceleration the current limit cannot give."""
            if speed:
                rows.append((abs(speed) / hold_accel, speed, -math.copysign(hold_accel, speed), 0.0, 0.0))

        for s in self.segments:
            if s.kind != "hold":
                stop()
            if s.kind in ("straight", "arc"):
                sign = 1.0 if s.speed_mps > 0 else -1.0
                if s.kind == "straight":
                    distance, curvature = s.distance_m, 0.0
                else:
                    distance = s.radius_m * math.radians(abs(s.angle_deg))
                    curvature = math.copysign(1.0 / s.radius_m, s.angle_deg)
                for d, v0, a in _trapezoid(distance, abs(s.speed_mps), s.accel_mps2):
                    rows.append((d, sign * v0, sign * a, curvature * v0, curvature * a))
                speed = 0.0
            elif s.kind == "turn":
                sign = 1.0 if s.angle_deg >= 0 else -1.0
                for d, w0, a in _trapezoid(math.radians(abs(s.angle_deg)), s.yaw_rate_radps, s.yaw_accel_radps2):
                    rows.append((d, 0.0, 0.0, sign * w0, sign * a))
                speed = 0.0
            elif s.kind == "pause":
                rows.append((s.duration_s, 0.0, 0.0, 0.0, 0.0))
                speed = 0.0
            else:  # hold
                change = s.speed_mps - speed
                if change:
                    rows.append((abs(change) / s.accel_mps2, speed, math.copysign(s.accel_mps2, change), 0.0, 0.0))
                rows.append((s.duration_s, s.speed_mps, 0.0, 0.0, 0.0))
                speed, hold_accel = s.speed_mps, s.accel_mps2
        stop()
        table = np.array(rows, dtype=np.float64).reshape(-1, 5)
        starts = np.concatenate([[0.0], np.cumsum(table[:, 0])])
        return Pieces(
            t_start_s=starts[:-1],
            speed0_mps=table[:, 1],
            accel_mps2=table[:, 2],
            yaw_rate0_radps=table[:, 3],
            yaw_accel_radps2=table[:, 4],
            end_s=float(starts[-1]),
        )

    @property
    def duration_s(self) -> float:
        """Time to the end of the last segment plus the settle time."""
        return self.pieces().end_s + self.settle_s


@njit(cache=True)
def reference_at(time_s, t_start_s, speed0_mps, accel_mps2, yaw_rate0_radps, yaw_accel_radps2, end_s, out):
    """Body references at ``time_s`` into ``out``: speed [m/s], acceleration [m/s^2],
    yaw rate [rad/s], yaw acceleration [rad/s^2]; all zero outside the mission."""
    if time_s < 0.0 or time_s >= end_s or t_start_s.shape[0] == 0:
        out[:] = 0.0
        return
    k = np.searchsorted(t_start_s, time_s, side="right") - 1
    dt = time_s - t_start_s[k]
    out[0] = speed0_mps[k] + accel_mps2[k] * dt
    out[1] = accel_mps2[k]
    out[2] = yaw_rate0_radps[k] + yaw_accel_radps2[k] * dt
    out[3] = yaw_accel_radps2[k]


def load_mission(path: str | Path) -> Mission:
    """Read a mission file (a bare name is looked up among the shipped ``missions/*.toml``)."""
    path = Path(path)
    if not path.exists() and (MISSION_DIR / path.with_suffix(".toml").name).exists():
        path = MISSION_DIR / path.with_suffix(".toml").name
    spec = read_toml(path, MissionFile)
    return Mission(segments=tuple(spec.segment), settle_s=spec.settle_s, source=str(path))


def straight_mission(speed_mps: float, distance_m: float = 10.0, accel_mps2: float = 0.3) -> Mission:
    """The paper's test run: a straight line at constant speed (trapezoid profile), Fig. 9-10."""
    seg = Segment(kind="straight", distance_m=distance_m, speed_mps=speed_mps, accel_mps2=accel_mps2)
    return Mission(segments=(seg,), source=f"straight {distance_m} m at {speed_mps} m/s")


def square_mission(side_m: float, speed_mps: float, accel_mps2: float = 0.3, yaw_rate_radps: float = 0.8) -> Mission:
    """Four sides and four left turns in place, back to the start pose."""
    segs = []
    for _ in range(4):
        segs.append(Segment(kind="straight", distance_m=side_m, speed_mps=speed_mps, accel_mps2=accel_mps2))
        segs.append(Segment(kind="turn", angle_deg=90.0, yaw_rate_radps=yaw_rate_radps))
    return Mission(segments=tuple(segs), source=f"square {side_m} m at {speed_mps} m/s")


def freewheel_mission(speeds_mps: list[float], hold_s: float = 4.0, accel_mps2: float = 0.5) -> Mission:
    """Friction identification with the wheels lifted (Fig. 8): hold each wheel rim speed in turn.

    Speeds are rim speeds ``R * w_w`` [m/s]; include negative ones for both directions.
    """
    segs = [Segment(kind="hold", speed_mps=v, duration_s=hold_s, accel_mps2=accel_mps2) for v in speeds_mps]
    return Mission(segments=tuple(segs), source=f"freewheel holds at {list(speeds_mps)} m/s")
