"""``/v1/terrain-library``: the fleet's terrain library, read openly, replaced only with the API token.

``PUT`` takes the library as the TOML text `services.estimator.library` reads and writes (the
reviewable file format), validates it strictly (422 naming the field) and makes it current. When
``ROLLMAP_API_LIBRARY_FILE`` names a file the library is stored there atomically and loaded from it
when the API starts, so it survives restarts; otherwise it lives in this API process only.
The token check runs before the body is read, so an unauthenticated client learns nothing from
the validation.
"""

from __future__ import annotations

import math
import threading
import tomllib
from pathlib import Path

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.api.auth import require_write
from services.api.errors import ApiError, error_responses
from services.estimator.library import TerrainLibrary, library_lock, load_library, save_library

router = APIRouter(prefix="/v1/terrain-library", tags=["terrain library"])

MAX_LIBRARY_BYTES = 1 << 20
"""Largest accepted upload (a library of dozens of terrains and robots is a few tens of KiB)."""


class LibrarySettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ROLLMAP_API_", extra="ignore", frozen=True)

    library_file: Path | None = None


class LibraryUploaded(BaseModel):
    terrains: list[str] = Field(description="Terrain names of the library now in use")
    feature_names: list[str]
    stored: bool = Field(description="Written to ROLLMAP_API_LIBRARY_FILE (else kept in this process only)")


class LibraryHolder:
    """The current library of this API process, and its file if one is configured."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.lock = threading.Lock()
        self.library: TerrainLibrary | None = load_library(path) if path is not None and path.exists() else None

    def replace(self, library: TerrainLibrary) -> bool:
        with self.lock:
            if self.path is not None:
                with library_lock(self.path):  # the lock `rollmap calibrate terrain` merges under
                    save_library(self.path, library)
            self.library = library
        return self.path is not None


_holder_lock = threading.Lock()


def holder_of(request: Request) -> LibraryHolder:
    with _holder_lock:
        holder = getattr(request.app.state, "terrain_library", None)
        if holder is None:
            holder = request.app.state.terrain_library = LibraryHolder(LibrarySettings().library_file)
    return holder


def _first_non_finite(value, path: str = "") -> str | None:
    if isinstance(value, float) and not math.isfinite(value):
        return path
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        found = _first_non_finite(item, f"{path}.{key}" if path else str(key))
        if found is not None:
            return found
    return None


@router.get("", response_model=TerrainLibrary, summary="The terrain library in use (404 until one is uploaded)",
            responses=error_responses(404))
def get_library(request: Request) -> TerrainLibrary:
    library = holder_of(request).library
    if library is None:
        raise ApiError(404, "no terrain library has been uploaded to this API", None)
    return library


@router.put(
    "",
    response_model=LibraryUploaded,
    summary="Replace the terrain library (TOML body; needs the API token)",
    dependencies=[Depends(require_write)],
    openapi_extra={"requestBody": {"required": True, "content": {
        "application/toml": {"schema": {"type": "string", "maxLength": MAX_LIBRARY_BYTES}}}}},
    responses=error_responses(401, 403, 413, 422),
)
async def put_library(request: Request) -> LibraryUploaded:
    body = await request.body()
    if len(body) > MAX_LIBRARY_BYTES:
        raise ApiError(413, f"terrain library of {len(body)} bytes exceeds {MAX_LIBRARY_BYTES}", "body")
    try:
        data = tomllib.loads(body.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ApiError(422, f"terrain library is not UTF-8 text: {exc.reason} at byte {exc.start}", "body") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ApiError(422, f"terrain library is not valid TOML: {exc}", "body") from exc
    bad = _first_non_finite(data)
    if bad is not None:
        raise ApiError(422, f"field '{bad}': NaN and infinity are not allowed", bad)
    try:
        library = TerrainLibrary.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "body"
        raise ApiError(422, f"terrain library field '{where}': {first['msg']} ({exc.error_count()} problem(s))",
                       where) from exc
    stored = holder_of(request).replace(library)
    return LibraryUploaded(terrains=sorted(library.terrains), feature_names=library.feature_names, stored=stored)
