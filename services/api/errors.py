"""One error body for every 4xx/5xx the API sends: ``{"error": "...", "field": "..."}``.

It is the same shape as the mapper's error replies (``schemas`` ``ErrorReply``), so a client
sees which parameter was wrong whether the API or the mapper caught it.
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from services.api.mapper_client import MapperContractError, MapperFailed, MapperRejected, MapperUnavailable


class ApiError(Exception):
    """An error the API detects itself, with the HTTP status and the offending parameter."""

    def __init__(self, status_code: int, error: str, field: str | None = None):
        super().__init__(error)
        self.status_code = status_code
        self.error = error
        self.field = field


def error_response(status_code: int, error: str, field: str | None) -> JSONResponse:
    return JSONResponse(status_code=status_code, content={"error": error, "field": field})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status_code, exc.error, exc.field)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0]
        loc = [str(p) for p in first.get("loc", ()) if p not in ("query", "path", "body")]
        name = ".".join(loc) or None
        return error_response(422, f"parameter '{name}': {first.get('msg')}", name)

    @app.exception_handler(MapperRejected)
    async def _rejected(_: Request, exc: MapperRejected) -> JSONResponse:
        return error_response(400, exc.error, exc.field)

    @app.exception_handler(MapperUnavailable)
    async def _unavailable(_: Request, exc: MapperUnavailable) -> JSONResponse:
        return error_response(503, str(exc), None)

    @app.exception_handler(MapperContractError)
    @app.exception_handler(MapperFailed)
    async def _upstream(_: Request, exc: MapperContractError | MapperFailed) -> JSONResponse:
        return error_response(502, str(exc), None)
