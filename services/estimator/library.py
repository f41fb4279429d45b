"""Terrain library: the fleet-shared signatures the classifier compares windows against.

One TOML file, kept as reviewable text, holds per terrain:

- the robot-independent signature: C_r (eq. (6)) mean/std and the 3 dB cutoff of the
  rolling-torque spectrum (Table 1) mean/std, the numbers the paper's method uses;
- the rich classifier's training statistics: mean vector and covariance matrix of the
  robot-independent feature vector named by ``feature_names`` (see ``classify.RICH_FEATURES``);
- per robot profile name, the mean rolling torque against speed with its line fit (Fig. 12),
  because raw torque depends on the robot's weight and wheel size while C_r does not.

Loading is strict (unknown keys rejected, shapes checked) and every problem names the file and
the field, so a hand-edited library fails loudly instead of classifying against garbage. Terrain
names are checked against the wire's ``Label`` type and counted against ``MAX_LABELS`` here, because
every window's ``TerrainObservation`` carries one probability per terrain (and ``unknown``): a name
the wire refuses would make the robot publish no observation at all.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import tomli_w
from pydantic import Field, TypeAdapter, ValidationError, model_validator

from schemas.base import MAX_LABELS, Label
from services.estimator.tomlfile import DataFileError, Strict, read_toml
from services.textfile import make_directory, replace_text_atomically

LIBRARY_DIR = Path(__file__).with_name("libraries")
DEFAULT_LIBRARY = LIBRARY_DIR / "twin_default.toml"
SCHEMA_VERSION = 1
UNKNOWN = "unknown"
"""The classifier's state for a surface no signature fits; no terrain may be called so."""
MAX_TERRAINS = MAX_LABELS - 1
"""A terrain observation's probabilities are the library's terrains plus ``unknown``, at most ``MAX_LABELS``."""
_WIRE_LABEL = TypeAdapter(Label)


def terrain_name_problem(name: str) -> str:
    """Why ``name`` cannot name a library terrain ('' when it can), said after the name: it must be a
    wire ``Label`` (the observation messages refuse anything else) and not the reserved ``unknown``."""
    if name == UNKNOWN:
        return f"is reserved: {UNKNOWN!r} is the state of surfaces no signature fits"
    try:
        _WIRE_LABEL.validate_python(name)
    except ValidationError as exc:
        return f"is not a terrain label the robots can send ({exc.errors()[0]['msg']})"
    return ""


def terrain_count_problem(count: int) -> str:
    """Why a library of ``count`` terrains is too large for the wire ('' when it is not)."""
    if count <= MAX_TERRAINS:
        return ""
    return (f"{count} terrains, at most {MAX_TERRAINS}: every observation carries a probability per terrain "
            f"plus {UNKNOWN!r}, and the wire takes {MAX_LABELS}")


class TorqueLine(Strict):
    """Fig. 12 for one robot on one terrain: mean rolling torque = intercept + slope * speed, with
    the speed's magnitude (m/s) and the torque opposing the motion (N m), so that windows driven
    forward and in reverse fall on one line."""

    slope_nm_per_mps: float
    intercept_nm: float
    r_squared: float
    residual_std_nm: float = Field(ge=0)
    rtob_bandwidth_radps: float = Field(gt=0)
    speeds_mps: list[float]
    mean_torque_nm: list[float]

    @model_validator(mode="after")
    def _same_length(self) -> "TorqueLine":
        if len(self.speeds_mps) != len(self.mean_torque_nm):
            raise ValueError("speeds_mps and mean_torque_nm must have the same length")
        return self


class TerrainSignature(Strict):
    cr_mean: float = Field(gt=0)
    cr_std: float = Field(gt=0)
    cutoff_hz_mean: float = Field(gt=0)
    cutoff_hz_std: float = Field(gt=0)
    n_windows: int = Field(ge=2)
    # Mean duration of those windows: a shorter window's features spread more (in proportion).
    window_s_mean: float | None = Field(default=None, gt=0)
    speeds_mps: list[float]
    feature_mean: list[float]
    feature_cov: list[list[float]]
    robots: dict[str, TorqueLine] = {}


class TerrainLibrary(Strict):
    schema_version: int = SCHEMA_VERSION
    description: str = ""
    feature_names: list[str]
    terrains: dict[str, TerrainSignature] = {}

    @model_validator(mode="after")
    def _shapes(self) -> "TerrainLibrary":
        if self.schema_version != SCHEMA_VERSION:
            raise ValueError(f"schema_version {self.schema_version} is not {SCHEMA_VERSION}")
        k = len(self.feature_names)
        if k == 0:
            raise ValueError("feature_names is empty: the rich classifier needs its features named")
        if problem := terrain_count_problem(len(self.terrains)):
            raise ValueError(f"terrains: {problem}")
        for name, sig in self.terrains.items():
            if problem := terrain_name_problem(name):
                raise ValueError(f"terrains.{name} {problem}")
            if len(sig.feature_mean) != k:
                raise ValueError(f"terrains.{name}.feature_mean has {len(sig.feature_mean)} values, "
                                 f"feature_names has {k}")
            if len(sig.feature_cov) != k or any(len(row) != k for row in sig.feature_cov):
                raise ValueError(f"terrains.{name}.feature_cov must be {k}x{k}")
            problem = _not_a_covariance(np.array(sig.feature_cov, dtype=float))
            if problem:
                raise ValueError(f"terrains.{name}.feature_cov is not a covariance matrix: {problem}")
        return self

    def with_terrain(self, name: str, signature: TerrainSignature, *,
                     profile_name: str | None = None) -> "TerrainLibrary":
        """Add or replace one terrain; torque lines of other robots already stored are kept.

        ``profile_name``: the robot the new signature was measured with. Its stored line is then the
        signature's or, when the new data gave none (one speed), dropped: a line kept from an older
        calibration would no longer describe the C_r and spectrum stored beside it.
        """
        old = self.terrains.get(name)
        kept = {k: v for k, v in (old.robots if old else {}).items() if k != profile_name}
        robots = {**kept, **signature.robots}
        terrains = {**self.terrains, name: signature.model_copy(update={"robots": robots})}
        return TerrainLibrary.model_validate({**self.model_dump(), "terrains": dict(sorted(terrains.items()))})

    def without(self, name: str) -> "TerrainLibrary":
        """The library with one terrain left out (to test that it is then called unknown)."""
        return self.model_copy(update={"terrains": {k: v for k, v in self.terrains.items() if k != name}})


def _not_a_covariance(cov: np.ndarray) -> str:
    """Why ``cov`` cannot be a sample covariance ('' when it can), so the classifier never takes the
    log of a negative density. Positive semi-definite suffices: a terrain calibrated from fewer
    windows than features has a singular covariance, which the classifier shrinks toward the pooled one
    (or, while that is singular too, toward its diagonal: ``classify.shrinkage_target``).
    """
    scale = float(np.abs(cov).max(initial=0.0))
    if np.any(np.diag(cov) <= 0):
        return "a variance on the diagonal is not > 0"
    if np.any(np.abs(cov - cov.T) > 1e-9 * scale):
        return "it is not symmetric"
    lowest = float(np.linalg.eigvalsh(cov).min())
    if lowest < -1e-9 * scale:
        return f"it is not positive semi-definite (eigenvalue {lowest:.3g})"
    return ""


class LibraryError(DataFileError):
    """A library file that cannot be used; the message names the file and the field."""


def load_library(path: str | Path | None = None) -> TerrainLibrary:
    """Read and validate a terrain library; ``None`` gives the shipped twin library."""
    return read_toml(path if path is not None else DEFAULT_LIBRARY, TerrainLibrary, LibraryError)


def save_library(path: str | Path, library: TerrainLibrary) -> None:
    """Write the library as TOML (atomically: a crash never leaves half a library behind)."""
    path = Path(path)
    make_directory(path.parent)
    text = (
        "# rollmap terrain library (fleet-shared). C_r and the 3 dB cutoff are robot-independent;\n"
        "# [terrains.NAME.robots.PROFILE] holds one robot's raw torque-vs-speed line (Fig. 12).\n"
        + tomli_w.dumps(library.model_dump(mode="json", exclude_none=True))
    )
    replace_text_atomically(path, text)


@contextmanager
def library_lock(path: str | Path) -> Iterator[Path]:
    """Hold an exclusive lock for the library at ``path`` (its directory is created if missing);
    yields the library's path with symlinks resolved.

    A fleet shares one library file, so two ``calibrate terrain`` runs may end at the same time: each
    must load, merge and save under this lock, or the later save drops the other's terrain. The lock
    is ``flock`` on a sibling ``NAME.lock`` file, not on the library itself, because saving renames a
    new file over the library and a lock on the old one would no longer exclude anyone. The path is
    resolved first, so runs reaching one library through different symlinks share the lock, and the
    lock file is opened read-only, so every robot account that can read it can lock it.
    """
    target = Path(os.path.realpath(path))
    make_directory(target.parent)
    fd = os.open(target.with_name(target.name + ".lock"), os.O_RDONLY | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield target
    finally:
        os.close(fd)  # releases the lock
