"""Reading rollmap's TOML files (profiles, terrains, worlds, missions, libraries) strictly.

A typo in a data file must be an error naming the file and the field, never a
silently ignored key, so every file is checked against a pydantic model. Every number in these
files is a physical constant or a statistic, so NaN and infinity are refused at the key that
holds them: accepted, they would only fail later, far from the file, or give wrong numbers.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ConfigDict, ValidationError

M = TypeVar("M", bound=BaseModel)


class DataFileError(ValueError):
    """A TOML file that cannot be used; the message names the file and the field."""


class Strict(BaseModel):
    """Base of every file model: unknown keys are errors, numbers are finite, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def read_toml(path: str | Path, model: type[M], error: type[DataFileError] = DataFileError) -> M:
    """Parse ``path`` and validate it as ``model``; problems raise ``error`` naming file and field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise error(f"{path}: no such file") from exc
    except OSError as exc:  # a directory, no permission, an I/O error
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a text file (TOML is UTF-8): byte {exc.start} is not UTF-8") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from exc
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise error(f"{path}: " + "; ".join(_problem(err) for err in exc.errors())) from exc


def _problem(err: dict) -> str:
    """One validation error as "field 'a.b': message"; a check of the whole file has no field."""
    where = ".".join(str(p) for p in err["loc"])
    return f"field '{where}': {err['msg']}" if where else err["msg"]
