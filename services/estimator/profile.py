"""Robot profiles: the physical constants of one robot, read from a TOML file.

A profile is what the estimator needs to turn current references and encoder
counts into torques (eq. (7), Fig. 4), poses (eq. (16)-(18)) and C_r (eq. (6)).
The optional ``[twin]`` section describes how the digital twin's plant differs
from the nominal values; the estimator never reads it.

Validation is strict (unknown keys are rejected, every number must be finite) so a typo
in a profile is an error that names the field, not a silently ignored constant.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import Field

from services.estimator.tomlfile import DataFileError, read_toml
from services.estimator.tomlfile import Strict as _Strict

PROFILE_DIR = Path(__file__).with_name("profiles")
DEFAULT_PROFILE = PROFILE_DIR / "paper_ddr.toml"
WHEELS: tuple[Literal["left"], Literal["right"]] = ("left", "right")


class Body(_Strict):
    mass_kg: float = Field(gt=0)
    yaw_inertia_kgm2: float = Field(gt=0)
    wheel_radius_m: float = Field(gt=0)
    track_width_m: float = Field(gt=0)
    wheel_inertia_kgm2: float = Field(ge=0)
    normal_load_left_n: float = Field(gt=0)
    normal_load_right_n: float = Field(gt=0)


class Timing(_Strict):
    sample_period_s: float = Field(gt=0, le=0.1)


class Encoder(_Strict):
    pulses_per_rev: int = Field(gt=0)
    quadrature_factor: int = Field(default=4, ge=1, le=4)


class Observer(_Strict):
    velocity_bandwidth_radps: float = Field(gt=0)
    dob_bandwidth_radps: float = Field(gt=0)
    rtob_bandwidth_radps: float = Field(gt=0)
    acceleration_bandwidth_radps: float = Field(gt=0)


class Motor(_Strict):
    torque_constant_nm_per_a: float = Field(gt=0)
    rotor_inertia_kgm2: float = Field(gt=0)
    gear_ratio: float = Field(gt=0)
    current_limit_a: float = Field(gt=0)


class Friction(_Strict):
    """Motor-side friction tau_f(w) = coulomb(sign w) * sign(w) + viscous * w (Fig. 2's f + B w)."""

    coulomb_pos_nm: float = Field(default=0.0, ge=0)
    coulomb_neg_nm: float = Field(default=0.0, ge=0)
    viscous_nms_per_rad: float = Field(default=0.0, ge=0)


class Twin(_Strict):
    """The digital twin's plant: where the real robot departs from the nominal profile.

    An error fraction of -1 or less would make the plant's torque constant or rotor inertia zero
    or negative (the twin would then drive nowhere, or backwards), so it is refused here.
    A friction key left out means the plant's friction is the nominal ``[friction]`` (the section
    lists departures from nominal; see ``RobotProfile.plant_friction``), not a frictionless motor.
    """

    friction_left: Friction | None = None
    friction_right: Friction | None = None
    torque_constant_error_frac: float = Field(default=0.0, gt=-1)
    rotor_inertia_error_frac: float = Field(default=0.0, gt=-1)
    current_lag_time_constant_s: float = Field(default=0.0004, ge=0)
    current_noise_a_rms: float = Field(default=0.0, ge=0)
    eccentricity_torque_left_nm: float = Field(default=0.0, ge=0)
    eccentricity_torque_right_nm: float = Field(default=0.0, ge=0)


class MotorPair(_Strict):
    left: Motor
    right: Motor


class FrictionPair(_Strict):
    left: Friction = Friction()
    right: Friction = Friction()


class RobotProfile(_Strict):
    name: str
    description: str = ""
    body: Body
    timing: Timing
    encoder: Encoder
    observer: Observer
    motor: MotorPair
    friction: FrictionPair = FrictionPair()
    twin: Twin | None = None

    def counts_per_wheel_rev(self, wheel: str) -> float:
        """Encoder counts for one wheel revolution (encoder on the motor shaft)."""
        m: Motor = getattr(self.motor, wheel)
        return self.encoder.pulses_per_rev * self.encoder.quadrature_factor * m.gear_ratio

    def wheel_rad_per_count(self, wheel: str) -> float:
        return 2.0 * math.pi / self.counts_per_wheel_rev(wheel)

    def normal_load_n(self, wheel: str) -> float:
        return getattr(self.body, f"normal_load_{wheel}_n")

    def plant_friction(self, wheel: str) -> Friction:
        """The twin plant's true friction of ``wheel``: ``[twin] friction_<wheel>`` if given, else
        the nominal ``[friction]`` (a robot without a ``[twin]`` section is its nominal self)."""
        given = getattr(self.twin, f"friction_{wheel}") if self.twin is not None else None
        return given if given is not None else getattr(self.friction, wheel)


class ProfileError(DataFileError):
    """A profile file that cannot be used; the message names the file and the field."""


def load_profile(path: str | Path | None = None) -> RobotProfile:
    """Read and validate a profile; ``None`` gives the shipped default."""
    return read_toml(path if path is not None else DEFAULT_PROFILE, RobotProfile, ProfileError)
