"""What every wire message shares: strict validation, ``schema_version``, bounded sizes, and decoding
that turns any bad payload into one `WireError` naming the field, never a crash.

Strictness is the point: the mapper fuses what robots send into a persistent map, so a NaN, an
unknown field or an oversized array must be refused at the door and counted, not stored.
"""

from __future__ import annotations

from typing import Annotated, Any, TypeVar

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, ValidationError

from schemas.keys import ROBOT_ID_PATTERN, RUN_ID_PATTERN

SCHEMA_VERSION = 1
"""Bumped on any incompatible change of a message; receivers refuse other versions."""

MAX_PAYLOAD_BYTES = 1_048_576
"""No single message may exceed 1 MiB (JSON or binary)."""
MAX_PATH_POINTS = 4096
MAX_LABELS = 64
MAX_SPECTRUM_BINS = 1024

RobotId = Annotated[str, StringConstraints(pattern=ROBOT_ID_PATTERN)]
RunId = Annotated[str, StringConstraints(pattern=RUN_ID_PATTERN)]
Label = Annotated[str, StringConstraints(pattern=r"^[a-z0-9][a-z0-9_]{0,47}$")]
"""Terrain labels (``tar_road``, ``unknown``): one lower-case word with underscores."""
SEQ_MAX = 2**63 - 1
"""The largest seq: what SQLite's INTEGER (int64) stores."""
Seq = Annotated[int, Field(ge=0, le=SEQ_MAX)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
SchemaVersion = Annotated[int, Field(ge=SCHEMA_VERSION, le=SCHEMA_VERSION, json_schema_extra={"const": SCHEMA_VERSION})]
"""An integer equal to `SCHEMA_VERSION`. Not ``Literal[1]``: pydantic compares a literal with ``==``,
so it took ``true`` and ``1.0`` (``True == 1`` in Python), which the JSON Schema refuses; a strict
integer refuses both, as the schema does."""


class WireModel(BaseModel):
    """Base of every message: unknown fields, NaN and infinity are errors; instances are frozen."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)

    schema_version: SchemaVersion = SCHEMA_VERSION

    def to_json_bytes(self) -> bytes:
        return self.model_dump_json().encode()


class WireError(ValueError):
    """A payload that is not a valid message.

    ``reason`` is a short counter label (``too_large``, ``bad_json``, ``schema``, ``robot_mismatch``,
    ``bad_key``, ``bad_binary``); ``field`` names the first offending field (dotted path) or ``""``.
    """

    def __init__(self, reason: str, message: str, field: str = "") -> None:
        super().__init__(message)
        self.reason = reason
        self.field = field


M = TypeVar("M", bound=WireModel)


def _field_path(loc: tuple[Any, ...]) -> str:
    return ".".join(str(part) for part in loc)


def validation_error(exc: ValidationError, what: str) -> WireError:
    """One `WireError` from pydantic's error list, naming the first field that failed."""
    first = exc.errors()[0]
    field = _field_path(first["loc"])
    return WireError("schema", f"{what}: field '{field}': {first['msg']}", field)


def check_payload_size(what: str, payload: bytes | bytearray | memoryview | str) -> None:
    """Refuse a payload over `MAX_PAYLOAD_BYTES` (reason ``too_large``) before any parsing."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{what}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")


def decode_json(model: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Parse and validate a JSON payload as ``model``; every failure is a `WireError`.

    Validation is pydantic's strict JSON mode: no numeric strings for numbers, no extra fields.
    """
    check_payload_size(model.__name__, payload)
    try:
        return model.model_validate_json(bytes(payload) if isinstance(payload, memoryview) else payload)
    except ValidationError as exc:
        first = exc.errors()[0]
        if first["type"] == "json_invalid" or (first["type"] == "model_type" and not first["loc"]):
            raise WireError("bad_json", f"{model.__name__}: not a JSON object: {first['msg']}") from exc
        raise validation_error(exc, model.__name__) from exc
